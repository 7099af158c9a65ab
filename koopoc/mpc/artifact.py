"""A Koopman controller as one folder: the lifted model it plans on and every setting it was built
with, loaded in one call, without torch and without the data it was learned from.

    folder/
      controller.json   format, the KoopmanMPC settings (weights, bounds, horizon, solver,
                        prediction, iterations, terminal weight, ...), a description, and the
                        SHA-256 of model/model.json
      model/            a LiftedModel folder (see koopoc.koopman.folder): the model, its own
                        files hashed in its model.json

Like a model folder, a controller folder is data: JSON numbers and arrays only, every file
checked against its hash before it is read.

Examples
--------
>>> import casadi as ca, numpy as np, tempfile, koopoc as kp
>>> x = ca.SX.sym("x", 1)
>>> f = ca.Function("lift", [x], [x])
>>> model = kp.LiftedModel(f, f, A=[[1.0]], B=[[0.1]], C=[[1.0]], dt=0.1)
>>> folder = kp.save_controller(tempfile.mkdtemp() + "/c", model, horizon=10, Q=1.0, R=1e-3, u_min=-1, u_max=1)
>>> mpc = kp.load_controller(folder)
>>> round(float(mpc([0.0], np.ones((11, 1)))[0]), 6)
1.0
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import ArgumentError, FileError, KoopocError
from ..files import replaced_folder, sha256, write_text
from .koopman import KoopmanMPC

FORMAT, FORMAT_VERSION = "koopoc.Controller", 1
CONTROLLER_FILE, MODEL_FOLDER = "controller.json", "model"


def _jsonable(name: str, value):
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, float, np.integer, np.floating)):
        value = float(value) if isinstance(value, (float, np.floating)) else int(value)
        if isinstance(value, float) and not np.isfinite(value):
            return {"float": repr(value)}          # +-inf bounds survive JSON, which has no inf
        return value
    if isinstance(value, (list, tuple, np.ndarray)):
        arr = np.asarray(value)
        if arr.dtype.kind in "iuf":
            return {"array": [_jsonable(name, v) for v in arr.ravel().tolist()], "shape": list(arr.shape)}
        return [_jsonable(name, v) for v in value]
    if isinstance(value, dict):
        return {"dict": {str(k): _jsonable(f"{name}[{k!r}]", v) for k, v in value.items()}}
    raise ArgumentError(f"{name}: expected numbers, arrays, strings or dicts of them to save, got {type(value).__name__}")


def _restored(name: str, value):
    if isinstance(value, dict):
        if set(value) == {"float"} and value["float"] in ("inf", "-inf", "nan"):
            return float(value["float"])
        if set(value) == {"array", "shape"}:
            flat = [_restored(name, v) for v in value["array"]]
            shape = value["shape"]
            if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape) \
                    or int(np.prod(shape)) != len(flat):
                raise FileError(f"{name}: expected an array of shape {shape} holding {len(flat)} values")
            return np.array(flat, dtype=float).reshape(shape)
        if set(value) == {"dict"} and isinstance(value["dict"], dict):
            return {k: _restored(f"{name}[{k!r}]", v) for k, v in value["dict"].items()}
        raise FileError(f"{name}: an object koopoc does not write ({sorted(value)})")
    if isinstance(value, list):
        return [_restored(name, v) for v in value]
    return value


def save_controller(folder, model, *, description: str = "", **settings) -> Path:
    """Build ``KoopmanMPC(model, **settings)`` once (so only a controller that works is saved)
    and write it as a controller folder, replacing an earlier one whole.

    Parameters
    ----------
    folder : str or Path
        The controller folder: new, empty, or holding a koopoc controller.
    model : LiftedModel or a learner with ``to_lifted()``
        The model the controller plans on.
    description : str
        What this controller is for; kept in controller.json.
    **settings
        Everything ``KoopmanMPC`` takes after the model: ``horizon``, ``Q``, ``R``, bounds,
        ``solver``, ``prediction``, ``sqp_iterations``, ``Q_terminal``, ...
    """
    if hasattr(model, "to_lifted"):
        model = model.to_lifted()
    KoopmanMPC(model, **settings)          # refuses bad settings before anything is written
    record = {name: _jsonable(name, value) for name, value in settings.items()}
    folder = Path(folder)
    with replaced_folder(folder, replaceable=lambda f: (f / CONTROLLER_FILE).is_file()) as tmp:
        model.save(tmp / MODEL_FOLDER)
        header = {"format": FORMAT, "format_version": FORMAT_VERSION, "class": "KoopmanMPC",
                  "description": str(description), "settings": record,
                  "model": {"folder": MODEL_FOLDER, "sha256": sha256(tmp / MODEL_FOLDER / "model.json")}}
        write_text(tmp / CONTROLLER_FILE, json.dumps(header, indent=2, allow_nan=False))
    return folder


def controller_settings(folder) -> dict:
    """The settings saved in a controller folder (checked, not yet built)."""
    path = Path(folder) / CONTROLLER_FILE
    try:
        header = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileError(f"{path}: no controller here (expected a folder written by save_controller)") from None
    except (OSError, ValueError) as exc:
        raise FileError(f"{path}: corrupt controller header ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT or header.get("class") != "KoopmanMPC":
        raise FileError(f"{path}: not a koopoc controller (format "
                        f"{header.get('format') if isinstance(header, dict) else None!r})")
    if header.get("format_version") != FORMAT_VERSION:
        raise FileError(f"{path}: format version {header.get('format_version')!r}, this koopoc reads {FORMAT_VERSION}")
    settings, model = header.get("settings"), header.get("model")
    if not isinstance(settings, dict) or not isinstance(model, dict) or model.get("folder") != MODEL_FOLDER \
            or not isinstance(model.get("sha256"), str):
        raise FileError(f"{path}: expected 'settings' and 'model' ({{'folder': 'model', 'sha256': ...}}) fields")
    return header


def load_controller(folder) -> KoopmanMPC:
    """The Koopman MPC saved in ``folder`` by :func:`save_controller`, ready to call.

    Runs nothing from the folder; refuses one whose files changed since it was saved.

    Parameters
    ----------
    folder : str or Path
        A folder written by :func:`save_controller`.

    Returns
    -------
    KoopmanMPC
    """
    from ..koopman import load

    if not isinstance(folder, (str, Path)):
        raise ArgumentError(f"folder: expected a controller folder's path, got {type(folder).__name__}")
    folder = Path(folder)
    header = controller_settings(folder)
    model_json = folder / MODEL_FOLDER / "model.json"
    if not model_json.is_file() or sha256(model_json) != header["model"]["sha256"]:
        raise FileError(f"{model_json}: missing or changed since the controller was saved")
    model = load(folder / MODEL_FOLDER)
    settings = {name: _restored(name, value) for name, value in header["settings"].items()}
    try:
        return KoopmanMPC(model, **settings)
    except FileError:
        raise
    except KoopocError as exc:    # checks it passed when saved: the file's values changed since
        raise FileError(str(exc)) from None
    except TypeError as exc:      # a setting this KoopmanMPC does not take
        raise FileError(f"{folder / CONTROLLER_FILE}: settings this koopoc cannot build ({exc})") from None
