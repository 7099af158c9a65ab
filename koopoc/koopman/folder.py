"""The model folder: data only, every file hashed, written whole.

A folder holds ``model.json`` (the header: sizes, names, dt, how the lift and read-out are
built, and the SHA-256 of every other file) and ``matrices.npz`` (A, B, C, N, the scaling, and the
lift's arrays), plus whatever a learner adds (DeepKoopman: config.json, weights.pt, scaling.json,
history.json; a shipped model: its card). Loading runs nothing from the folder:

- a dense-network lift (Deep Koopman) is rebuilt from its weights (:class:`DenseLift`);
- any other lift or read-out (EDMD dictionaries, custom features, a user's CasADi Function) is
  kept as an expression tape (:mod:`koopoc.koopman.tape`), which can hold arithmetic only;
- a linear read-out x = C y is rebuilt from C.

This module reads, checks and converts folders and :func:`load` builds the model;
:mod:`koopoc.koopman.writer` writes them (``save``), knowing the model only by its attributes, so
that :mod:`koopoc.koopman.base` saves through it without importing this module back.
Every file listed in the header is checked against its hash before it is read, so an edited or
half-written folder is refused naming the file. Folders of format 1 kept their lift and read-out
as serialised CasADi Functions, which can carry compiled code that runs when they are read
(``jit_serialize="embed"``); they are refused, and :func:`convert_legacy` (``koopoc
convert-model FOLDER``) turns one into the current format once, from its data alone (the
network's weights or the EDMD dictionary's config, and C), never reading the CasADi files.
"""
from __future__ import annotations

import json
import re
import zipfile
from pathlib import Path

import casadi as ca
import numpy as np

from ..errors import ArgumentError, FileError, KoopocError
from ..files import replaced_folder, sha256, write_text
from . import tape
from .base import LiftedModel
from .network import DenseLift
from .writer import FORMAT, FORMAT_VERSION, MATRICES_FILE, MODEL_FILE, write_into
from .writer import is_model_folder  # noqa: F401 (part of the folder's API: callers import it from here)

LEGACY_FILES = ("lift.casadi", "decode.casadi")
_HEX = re.compile(r"^[0-9a-f]{64}$")
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


def record_files(folder, names) -> None:
    """Add the hashes of files written after the model (e.g. its card) to model.json.

    Parameters
    ----------
    folder : str or Path
        A model folder whose files are as saved.
    names : sequence of str
        The files in it to add.
    """
    folder = Path(folder)
    header = verified_header(folder)
    header["files"].update({name: sha256(folder / name) for name in names})
    write_text(folder / MODEL_FILE, json.dumps(header, indent=2, allow_nan=False))


def _read_header(folder: Path) -> dict:
    path = folder / MODEL_FILE
    try:
        header = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileError(f"{path}: no model here (expected a koopoc model folder)") from None
    except (OSError, ValueError) as exc:
        raise FileError(f"{path}: corrupt model header ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise FileError(f"{path}: not a koopoc model (format "
                        f"{header.get('format') if isinstance(header, dict) else None!r})")
    if header.get("format_version") == 1:
        raise FileError(f"{path}: a model folder of format 1, whose lift is a serialised CasADi Function "
                        f"(such files can carry compiled code that runs when read), so koopoc does not read "
                        f"it. If you trust this folder, convert it once: koopoc convert-model {folder}")
    if header.get("format_version") != FORMAT_VERSION:
        raise FileError(f"{path}: format version {header.get('format_version')!r}, this koopoc reads {FORMAT_VERSION}")
    return header


def _check_types(header: dict, path: Path) -> None:
    expect = {"kind": str, "dt": (int, float), "nx": int, "nu": int, "k": int, "state_names": list,
              "input_names": list, "angles": list, "lift": dict, "decode": dict, "info": dict, "files": dict}
    for field, kind in expect.items():
        value = header.get(field)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise FileError(f"{path}: field {field!r}: expected {getattr(kind, '__name__', 'a number')}, "
                            f"got {type(value).__name__}")
    for field in ("state_names", "input_names"):
        if not all(isinstance(n, str) for n in header[field]):
            raise FileError(f"{path}: field {field!r}: expected a list of strings, got {header[field]!r}")
    if not all(isinstance(i, int) and not isinstance(i, bool) for i in header["angles"]):
        raise FileError(f"{path}: field 'angles': expected a list of state indices, got {header['angles']!r}")
    files = header["files"]
    if MATRICES_FILE not in files or not all(isinstance(n, str) and _NAME.match(n) and isinstance(h, str)
                                              and _HEX.match(h) for n, h in files.items()):
        raise FileError(f"{path}: field 'files': expected plain file names (with {MATRICES_FILE}) mapped to "
                        f"SHA-256 hex digests, got {sorted(files)[:6]}")


def _as_folder(folder) -> Path:
    if not isinstance(folder, (str, Path)):
        raise ArgumentError(f"folder: expected a model folder's path, got {type(folder).__name__}")
    return Path(folder)


def verified_header(folder) -> dict:
    """model.json of ``folder``, its fields' types checked and every file it lists checked
    against its recorded SHA-256.

    Parameters
    ----------
    folder : str or Path
        A model folder.

    Returns
    -------
    dict
        The header.
    """
    folder = _as_folder(folder)
    header = _read_header(folder)
    _check_types(header, folder / MODEL_FILE)
    for name, digest in header["files"].items():
        path = folder / name
        try:
            seen = sha256(path) if path.is_file() and not path.is_symlink() else None
        except OSError:
            seen = None
        if seen is None:
            raise FileError(f"{path}: missing (model.json lists it)")
        if seen != digest:
            raise FileError(f"{path}: changed since the model was saved (its SHA-256 differs from the one in "
                            f"model.json); the folder is edited or half-written")
    return header


def _arrays(folder: Path) -> dict:
    path = folder / MATRICES_FILE
    try:
        with np.load(path, allow_pickle=False) as z:
            return {key: np.array(z[key]) for key in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise FileError(f"{path}: missing or corrupt ({exc})") from None


def _function(spec: dict, key: str, arrays: dict, model_arrays: dict, where: Path):
    form = spec.get("form")
    if key == "decode" and form == "linear":
        if "C" not in model_arrays:
            raise FileError(f"{where}: decode is linear but {MATRICES_FILE} holds no C")
        C = np.asarray(model_arrays["C"], dtype=float)
        y = ca.MX.sym("y", C.shape[1])
        return ca.Function("decode", [y], [ca.mtimes(ca.DM(C), y)], ["y"], ["x"]), None
    if key == "lift" and form == "network":
        network = DenseLift.from_saved(spec, arrays)
        return network.function(), network
    if form == "expression":
        rows, constants = arrays[f"{key}_tape_rows"], arrays[f"{key}_tape_constants"]
        return tape.from_arrays(spec, rows, constants, where=f"{where} ({key})"), None
    raise FileError(f"{where}: field {key!r}: expected form 'network', 'expression'"
                    f"{' or linear' if key == 'decode' else ''}, got {form!r}")


def load(folder) -> LiftedModel:
    """Load a saved model folder as a :class:`LiftedModel` (numpy and CasADi only, no torch).

    Nothing in the folder is run: the lift and read-out are rebuilt from arrays and declared
    structure, and every file is checked against the SHA-256 recorded at save. A missing,
    edited, truncated or incompatible folder raises KoopocError naming the file.

    Parameters
    ----------
    folder : str or Path
        A folder written by ``save``.

    Returns
    -------
    LiftedModel
    """
    folder = _as_folder(folder)
    header = verified_header(folder)
    path = folder / MODEL_FILE
    mats = _arrays(folder)
    try:
        lift, network = _function(header["lift"], "lift", mats, mats, path)
        decode, _ = _function(header["decode"], "decode", mats, mats, path)
        model = LiftedModel(lift, decode, mats["A"], mats["B"], mats.get("C"), dt=header["dt"], N=mats.get("N"),
                            state_names=header["state_names"], input_names=header["input_names"],
                            angles=header["angles"], x_mean=mats.get("x_mean"), x_std=mats.get("x_std"),
                            kind=header["kind"], info=header["info"], lift_network=network)
    except KeyError as exc:
        raise FileError(f"{folder / MATRICES_FILE}: missing array or field {exc}") from None
    except (TypeError, ValueError, RuntimeError) as exc:
        if isinstance(exc, KoopocError) and str(folder) in str(exc):
            # a check that already names the file (the tape's, the lift's): the same message, but
            # it is the folder's content that is wrong, not the caller's argument
            raise exc if isinstance(exc, FileError) else FileError(str(exc)) from None
        raise FileError(f"{folder}: the files do not make a model ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    if (model.nx, model.nu, model.k) != (header["nx"], header["nu"], header["k"]):
        raise FileError(f"{folder}: the files disagree on the sizes (header nx, nu, k = {header['nx']}, "
                        f"{header['nu']}, {header['k']}; files {model.nx}, {model.nu}, {model.k})")
    return model


def convert_legacy(folder) -> Path:
    """Rewrite a format-1 folder in the current format, in place, from its data alone.

    A format-1 folder kept its lift and read-out as serialised CasADi Functions, which can carry
    compiled code that runs when they are read; they are never read here. The lift is rebuilt
    from what the folder records as data: a Deep Koopman network's weights (``lift_network``) or
    an EDMD dictionary's config (``info["dictionary"]``, fitted centres included), and the
    read-out from C. A folder whose lift or read-out exists only in its CasADi files (a custom
    dictionary, a decoder network) is refused: save it again from the code that made it. The
    CasADi files are dropped and every other file is kept and hashed.

    Parameters
    ----------
    folder : path-like
        A format-1 model folder.

    Returns
    -------
    Path
        ``folder``, now in the current format.
    """
    from .dictionaries import from_config

    folder = Path(folder)
    path = folder / MODEL_FILE
    try:
        header = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise FileError(f"{path}: expected a model header ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT or header.get("format_version") != 1:
        raise FileError(f"{path}: expected a koopoc model of format 1, got format "
                        f"{header.get('format') if isinstance(header, dict) else None!r} version "
                        f"{header.get('format_version') if isinstance(header, dict) else None!r}")
    mats = _arrays(folder)
    only_in_casadi = (f"{folder}: its {{}} exists only in its CasADi files, which koopoc does not read (they can "
                      "carry compiled code); save the model again from the code that made it")
    info = header.get("info") if isinstance(header.get("info"), dict) else {}
    dictionary = info.get("dictionary")
    try:
        if "lift_network" in header:
            network = DenseLift.from_saved(header["lift_network"], mats)
            lift = network.function()
        elif isinstance(dictionary, dict) and dictionary.get("type") not in (None, "custom"):
            network, lift = None, from_config(dictionary).function(header["nx"], "lift")
        else:
            raise FileError(only_in_casadi.format("lift"))
        if "C" not in mats:
            raise FileError(only_in_casadi.format("read-out (a decoder, no C)"))
        decode, _ = _function({"form": "linear"}, "decode", mats, mats, path)
        model = LiftedModel(lift, decode, mats["A"], mats["B"], mats["C"], dt=header["dt"], N=mats.get("N"),
                            state_names=header["state_names"], input_names=header["input_names"],
                            angles=header["angles"], x_mean=mats.get("x_mean"), x_std=mats.get("x_std"),
                            kind=header["kind"], info=header.get("info"), lift_network=network)
    except KeyError as exc:
        raise FileError(f"{folder}: missing array or field {exc}") from None
    kept = [p for p in folder.iterdir() if p.is_file() and p.name not in (MODEL_FILE, MATRICES_FILE, *LEGACY_FILES)]
    with replaced_folder(folder, replaceable=lambda f: True) as tmp:
        for p in kept:
            (tmp / p.name).write_bytes(p.read_bytes())
        write_into(model, tmp)
    return folder

