"""Writing a model folder (the format :mod:`koopoc.koopman.folder` describes and reads).

``LiftedModel.save`` and ``DeepKoopman.save`` write through :func:`write_into` inside
:func:`replacing`, which swaps the finished folder in whole. This module knows the model only by
the attributes it writes (sizes, names, matrices, lift and decode), so that the model's own
module can use it without the reader's (which builds models) being imported back.
"""
from __future__ import annotations

import json
from pathlib import Path

import casadi as ca
import numpy as np

from ..errors import ArgumentError
from ..files import replaced_folder, sha256, write_text
from . import tape

FORMAT, FORMAT_VERSION = "koopoc.LiftedModel", 2
MODEL_FILE, MATRICES_FILE = "model.json", "matrices.npz"


def _linear_readout(model) -> bool:
    """Is decode(y) = C y (to rounding) at a spread of points? Then C alone rebuilds it."""
    if model.C is None:
        return False
    Y = np.random.default_rng(0).normal(size=(8, model.k)) * 10.0 ** np.arange(-2, 2, 0.5)[:, None]
    exact = Y @ model.C.T
    return bool(np.allclose(model.decode(Y), exact, rtol=1e-12, atol=1e-12 * np.abs(exact).max()))


def write_into(model, folder) -> Path:
    """Write ``model``'s files into the existing ``folder``, then model.json last, with the hash
    of every file already there (so write a learner's own files first).

    Parameters
    ----------
    model : LiftedModel
        The model (read through its attributes: sizes, names, dt, A, B, C, N, scaling, lift,
        decode, ``lift_network``, kind, info).
    folder : Path
        An existing folder, usually the temporary one of :func:`replacing`.

    Returns
    -------
    Path
    """
    folder = Path(folder)
    arrays = {"A": model.A, "B": model.B, "x_mean": model.x_mean, "x_std": model.x_std}
    arrays.update({name: value for name, value in (("C", model.C), ("N", model.N)) if value is not None})
    if model.lift_network is not None:
        lift = {"form": "network", **model.lift_network.header()}
        arrays.update(model.lift_network.arrays())
    else:
        lift = {"form": "expression", **_tape(model.lift_function, "lift", arrays)}
    decode = {"form": "linear"} if _linear_readout(model) else \
        {"form": "expression", **_tape(model.decode_function, "decode", arrays)}
    np.savez(folder / MATRICES_FILE, **arrays)
    from .. import __version__

    header = {"format": FORMAT, "format_version": FORMAT_VERSION, "koopoc_version": __version__,
              "kind": model.kind, "dt": model.dt, "nx": model.nx, "nu": model.nu, "k": model.k,
              "state_names": list(model.state_names), "input_names": list(model.input_names),
              "angles": list(model.angles), "lift": lift, "decode": decode, "info": model.info,
              "files": {p.name: sha256(p) for p in sorted(folder.iterdir()) if p.name != MODEL_FILE}}
    try:
        text = json.dumps(header, indent=2, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ArgumentError(f"info: expected JSON-serialisable, finite values ({exc})") from None
    write_text(folder / MODEL_FILE, text)
    return folder


def _tape(fn: ca.Function, key: str, arrays: dict) -> dict:
    header, rows, constants = tape.to_arrays(fn)
    arrays[f"{key}_tape_rows"], arrays[f"{key}_tape_constants"] = rows, constants
    return header


def is_model_folder(folder: Path) -> bool:
    """A folder koopoc may replace: it holds a koopoc model header and plain files only.

    Parameters
    ----------
    folder : Path
        The folder to look at.

    Returns
    -------
    bool
    """
    try:
        header = json.loads((folder / MODEL_FILE).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(header, dict) and header.get("format") == FORMAT and \
        all(p.is_file() and not p.is_symlink() for p in folder.iterdir())


def replacing(folder):
    """A context manager yielding a temporary folder that replaces ``folder`` whole on success;
    ``folder`` must be absent, empty or a koopoc model folder (nothing else is overwritten).

    Parameters
    ----------
    folder : str or Path
        The model folder to write.
    """
    return replaced_folder(folder, replaceable=is_model_folder)
