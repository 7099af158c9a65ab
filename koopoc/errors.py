"""koopoc's error types and the input checks every module shares.

Each check names the field, what was expected and what was seen, so a user can fix the call
without reading koopoc's source.
"""
from __future__ import annotations

import numpy as np


class KoopocError(ValueError):
    """The base of every error koopoc raises: bad input, a damaged file, a failed solve or training.

    Catch it to handle anything koopoc refuses (the command line does, printing the one-line
    message); catch one of its subclasses to handle only what you mean. It stays a ``ValueError``
    so that code written before the subclasses existed keeps catching what it caught.
    """


class ArgumentError(KoopocError):
    """A bad argument: the wrong type, shape or range, NaN or inf, or an option koopoc does not know.

    The message names the field, what was expected and what was seen. Also a ``ValueError``, as
    Python's own bad-argument errors are.
    """


class FileError(KoopocError):
    """A damaged, changed or incompatible file or folder.

    A model or controller folder whose files fail their SHA-256 check, miss a member or hold a
    format this koopoc does not read; a data file (a historian export, a saved data set) whose
    content cannot be read; a folder koopoc will not write into. The message starts with the path.
    """


class SolverError(KoopocError):
    """A solver failed in a way that cannot be recovered from by a fallback.

    Controllers record a failed solve's status, apply a safe input and count it; this is raised
    only where there is no safe input to give (no OCP of a data set solved, an advice with no QP
    solution, a compiled controller that refuses its input).
    """


class TrainingError(KoopocError):
    """Training failed: the loss became NaN or inf and could not be recovered, or a trial diverged."""


class MissingExtra(KoopocError, ImportError):
    """A feature needs an optional dependency that is not installed (the message says which)."""



def as_array(value, field: str, shape: tuple | None = None, *, finite: bool = True) -> np.ndarray:
    """Return ``value`` as a float64 array, checking its shape and that it is finite.

    ``shape`` entries of ``None`` match any length.
    """
    if np.iscomplexobj(value) and np.any(np.imag(value)):   # float() would drop the imaginary part
        raise ArgumentError(f"{field}: expected real numbers, got complex values")
    try:
        arr = np.asarray(np.real(value) if np.iscomplexobj(value) else value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ArgumentError(f"{field}: expected numbers, got {type(value).__name__} ({exc})") from None
    if shape is not None:
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
            want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
            raise ArgumentError(f"{field}: expected shape {want}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ArgumentError(
            f"{field}: expected finite values, got {arr[tuple(bad)]} at index {tuple(int(i) for i in bad)}"
        )
    return arr


def as_bounds(lower, upper, n: int, field: str) -> tuple[np.ndarray, np.ndarray]:
    """Return (lower, upper) as length-n arrays; None means unbounded. Checks lower <= upper."""
    def side(value, name):
        if value is None:
            return np.full(n, -np.inf if name == "lower" else np.inf)
        arr = np.asarray(value, dtype=float)
        if arr.ndim == 0:
            arr = np.full(n, float(arr))
        return as_array(arr, f"{field} {name} bound", (n,), finite=False).copy()

    lo, hi = side(lower, "lower"), side(upper, "upper")
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
        raise ArgumentError(f"{field} bounds: expected numbers or +-inf, got NaN (lower={lo}, upper={hi})")
    bad = np.flatnonzero(lo > hi)
    if bad.size:
        i = int(bad[0])
        raise ArgumentError(f"{field} bounds: expected lower <= upper, got lower[{i}]={lo[i]} > upper[{i}]={hi[i]}")
    return lo, hi


def check_choice(value, field: str, choices) -> None:
    """Raise unless ``value`` is one of ``choices``."""
    try:
        known = value in choices
    except TypeError:     # an unhashable value is none of the choices
        known = False
    if not known:
        raise ArgumentError(f"{field}: expected one of {sorted(choices, key=repr)}, got {value!r}")


def check_positive(value, field: str, *, integer: bool = False) -> None:
    ok = isinstance(value, (int, np.integer)) if integer else isinstance(value, (int, float, np.number))
    ok = ok and not isinstance(value, (bool, np.bool_))
    if not ok or not np.isfinite(value) or value <= 0:
        kind = "a positive integer" if integer else "a positive number"
        raise ArgumentError(f"{field}: expected {kind}, got {value!r}")


def check_optional_number(value, field: str, minimum: float, noun: str = "number") -> None:
    """Raise unless ``value`` is None or a finite number >= ``minimum`` (the message names the
    quantity as ``noun``: "expected None or a finite distance >= 0")."""
    ok = value is None or (isinstance(value, (int, float, np.number)) and not isinstance(value, (bool, np.bool_))
                           and bool(np.isfinite(value)) and value >= minimum)
    if not ok:
        raise ArgumentError(f"{field}: expected None or a finite {noun} >= {minimum:g}, got {value!r}")


def as_names(given, n: int, prefix: str | None, field: str) -> tuple[str, ...]:
    """``n`` names (distinct unless ``prefix`` is None, as for units); None gives defaults."""
    if given is None:
        return tuple(f"{prefix}{i}" for i in range(n)) if prefix is not None else ("",) * n
    if isinstance(given, str):
        raise ArgumentError(f"{field}: expected a sequence of {n} strings, got the string {given!r}")
    given = tuple(str(g) for g in given)
    if len(given) != n:
        raise ArgumentError(f"{field}: expected {n} names, got {len(given)}: {given}")
    if prefix is not None and len(set(given)) != n:
        raise ArgumentError(f"{field}: expected distinct names, got {given}")
    return given


def as_angle_indices(angles, state_names: tuple[str, ...], field: str = "angles") -> tuple[int, ...]:
    """Sorted unique indices of the angle states, given by index or by name."""
    nx, out = len(state_names), set()
    for a in angles:
        if isinstance(a, str) and a in state_names:
            a = state_names.index(a)
        if isinstance(a, (bool, np.bool_)) or not isinstance(a, (int, np.integer)) or not 0 <= a < nx:
            raise ArgumentError(f"{field}: expected state indices in [0, {nx}) or names in {state_names}, "
                                f"got {a!r}")
        out.add(int(a))
    return tuple(sorted(out))
