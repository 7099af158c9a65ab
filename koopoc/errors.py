"""koopoc's error type and the input checks every module shares.

Each check names the field, what was expected and what was seen, so a user can fix the call
without reading koopoc's source.
"""
from __future__ import annotations

import numpy as np


class KoopocError(ValueError):
    """Bad input, a corrupt file, or an option koopoc does not know."""


class MissingExtra(KoopocError, ImportError):
    """A feature needs an optional dependency that is not installed (the message says which)."""



def as_array(value, field: str, shape: tuple | None = None, *, finite: bool = True) -> np.ndarray:
    """Return ``value`` as a float64 array, checking its shape and that it is finite.

    ``shape`` entries of ``None`` match any length.
    """
    if np.iscomplexobj(value) and np.any(np.imag(value)):   # float() would drop the imaginary part
        raise KoopocError(f"{field}: expected real numbers, got complex values")
    try:
        arr = np.asarray(np.real(value) if np.iscomplexobj(value) else value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise KoopocError(f"{field}: expected numbers, got {type(value).__name__} ({exc})") from None
    if shape is not None:
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
            want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
            raise KoopocError(f"{field}: expected shape {want}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise KoopocError(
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
        raise KoopocError(f"{field} bounds: expected numbers or +-inf, got NaN (lower={lo}, upper={hi})")
    bad = np.flatnonzero(lo > hi)
    if bad.size:
        i = int(bad[0])
        raise KoopocError(f"{field} bounds: expected lower <= upper, got lower[{i}]={lo[i]} > upper[{i}]={hi[i]}")
    return lo, hi


def check_choice(value, field: str, choices) -> None:
    """Raise unless ``value`` is one of ``choices``."""
    try:
        known = value in choices
    except TypeError:     # an unhashable value is none of the choices
        known = False
    if not known:
        raise KoopocError(f"{field}: expected one of {sorted(choices, key=repr)}, got {value!r}")


def check_positive(value, field: str, *, integer: bool = False) -> None:
    ok = isinstance(value, (int, np.integer)) if integer else isinstance(value, (int, float, np.number))
    ok = ok and not isinstance(value, (bool, np.bool_))
    if not ok or not np.isfinite(value) or value <= 0:
        kind = "a positive integer" if integer else "a positive number"
        raise KoopocError(f"{field}: expected {kind}, got {value!r}")


def as_names(given, n: int, prefix: str | None, field: str) -> tuple[str, ...]:
    """``n`` names (distinct unless ``prefix`` is None, as for units); None gives defaults."""
    if given is None:
        return tuple(f"{prefix}{i}" for i in range(n)) if prefix is not None else ("",) * n
    if isinstance(given, str):
        raise KoopocError(f"{field}: expected a sequence of {n} strings, got the string {given!r}")
    given = tuple(str(g) for g in given)
    if len(given) != n:
        raise KoopocError(f"{field}: expected {n} names, got {len(given)}: {given}")
    if prefix is not None and len(set(given)) != n:
        raise KoopocError(f"{field}: expected distinct names, got {given}")
    return given


def as_angle_indices(angles, state_names: tuple[str, ...], field: str = "angles") -> tuple[int, ...]:
    """Sorted unique indices of the angle states, given by index or by name."""
    nx, out = len(state_names), set()
    for a in angles:
        if isinstance(a, str) and a in state_names:
            a = state_names.index(a)
        if isinstance(a, (bool, np.bool_)) or not isinstance(a, (int, np.integer)) or not 0 <= a < nx:
            raise KoopocError(f"{field}: expected state indices in [0, {nx}) or names in {state_names}, "
                              f"got {a!r}")
        out.add(int(a))
    return tuple(sorted(out))
