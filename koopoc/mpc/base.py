"""What every controller shares: the call protocol, solve statistics, weights, wrapped errors,
the lifted-model check and a quiet stdout for C solvers.

The protocol, followed by every koopoc controller and expected by :func:`koopoc.simulate`::

    u = controller(x, reference, u_reference=None)   # reference: (horizon + 1, nx) rows r_0..r_N
    controller.reset()                               # forget warm starts before a new run
    controller.stats                                 # SolveStats of the last call
    controller.horizon                               # N: how many reference rows ahead it reads

Row r_0 of the reference belongs to the current time (the time of x); ``u_reference`` rows
(horizon, nu) are the inputs known to produce the reference, when there are any.
"""
from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..errors import ArgumentError, as_array


@dataclass(frozen=True)
class SolveStats:
    """One controller call: wall time in seconds, solver iterations, solver status, and whether the
    solution was used (``success``) or a fallback was applied instead.

    Parameters
    ----------
    time : float
        Wall time of the call in seconds.
    iterations : int
        Solver iterations (QPs for a sequence of QPs).
    status : str
        The solver's status.
    success : bool
        Whether the solution was used (False: a fallback was applied).
    """

    time: float
    iterations: int
    status: str
    success: bool


@contextlib.contextmanager
def quiet_c_stdout():
    """qpOASES prints its licence banner from C when a solver is created; send it to /dev/null."""
    sys.stdout.flush()
    saved, devnull = os.dup(1), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def as_lifted(model):
    """``model`` as a LiftedModel: a learner that exports one (``to_lifted()``) gives it.

    Parameters
    ----------
    model : LiftedModel or a learner with ``to_lifted()``
        What a Koopman controller is given.

    Returns
    -------
    LiftedModel
    """
    if hasattr(model, "to_lifted"):
        model = model.to_lifted()
    for attr in ("lift_function", "A", "B", "nx", "nu", "k"):
        if not hasattr(model, attr):
            raise ArgumentError(f"model: expected a koopoc LiftedModel (lift, A, B, C), got {type(model).__name__}")
    return model


def weight_matrix(W, n: int, field: str) -> np.ndarray:
    """A symmetric positive semidefinite n x n weight from a scalar, a diagonal (n,) or a matrix."""
    W = as_array(W, field)
    if W.ndim == 0:
        W = W * np.eye(n)
    elif W.ndim == 1:
        if W.shape != (n,):
            raise ArgumentError(f"{field}: expected a scalar, a diagonal of length {n} or a {n}x{n} matrix, got shape {W.shape}")
        W = np.diag(W)
    if W.shape != (n, n):
        raise ArgumentError(f"{field}: expected a {n}x{n} matrix, got shape {W.shape}")
    if not np.allclose(W, W.T, atol=1e-12):
        raise ArgumentError(f"{field}: expected a symmetric matrix")
    if n and np.linalg.eigvalsh(W).min() < -1e-10:
        raise ArgumentError(f"{field}: expected a positive semidefinite matrix, smallest eigenvalue "
                            f"{np.linalg.eigvalsh(W).min():.3g}")
    return W


def exact_shape(value, field: str, shape: tuple) -> np.ndarray:
    """``value`` as floats of exactly ``shape``, else an ArgumentError naming ``field``: the
    re-lifted kernel's arguments and its numpy fallback's, where numpy would broadcast a wrong
    shape into a buffer (or a scalar bound over the inputs)."""
    value = np.asarray(value, dtype=float)
    if value.shape != shape:
        raise ArgumentError(f"{field}: expected shape {shape}, got {value.shape}")
    return value


def in_place(function: ca.Function):
    """``function`` evaluated in place through CasADi's buffer API (numpy <-> DM conversion costs
    about 20 us an argument): (the buffer, its ``evaluate``, the numpy arrays bound to the
    arguments, those bound to the results), each array the non-zeros of its argument or result,
    column-major.

    Parameters
    ----------
    function : casadi.Function

    Returns
    -------
    tuple
        (buffer, evaluate, args, res); ``buffer.stats()`` gives the last evaluation's statistics.
    """
    args = [np.zeros(function.nnz_in(i)) for i in range(function.n_in())]
    res = [np.zeros(function.nnz_out(i)) for i in range(function.n_out())]
    buffer, evaluate = function.buffer()
    for i, a in enumerate(args):
        buffer.set_arg(i, memoryview(a))
    for i, r in enumerate(res):
        buffer.set_res(i, memoryview(r))
    return buffer, evaluate, args, res


def wrap_angle(e):
    """Map an angle difference into (-pi, pi]; works on numpy arrays and CasADi expressions."""
    if isinstance(e, (ca.SX, ca.MX, ca.DM)):
        return ca.atan2(ca.sin(e), ca.cos(e))
    return np.arctan2(np.sin(e), np.cos(e))


def angle_window_near(x_angle, window_angles):
    """An angle reference window (r_0..r_N) made continuous along time and moved, as a whole, to
    the branch whose r_0 is nearest the state's angle: x + wrap(r_0 - x), then the wrapped steps
    r_k - r_{k-1}. Row by row wrapping would put 2 pi jumps inside a window that turns more than
    pi. Works on numpy rows and CasADi row expressions."""
    first = x_angle + wrap_angle(window_angles[0] - x_angle)
    steps = wrap_angle(window_angles[1:] - window_angles[:-1])
    if isinstance(window_angles, (ca.SX, ca.MX, ca.DM)):
        return ca.horzcat(first, first + ca.cumsum(steps)) if window_angles.numel() > 1 else first
    return np.concatenate([[first], first + np.cumsum(steps)])


def tracked_reference(x, ref, angles, x_min, x_max):
    """The reference window a controller tracks: each angle's moved to the branch nearest the
    state (:func:`angle_window_near`), then every bounded state's projected onto its bounds
    [x_min_i, x_max_i], entry by entry (a box: a ramp that leaves the bounds keeps the speed
    reference beside the frozen position). A reference outside the controller's own state bounds
    cannot be held; tracked as given it pulls the plan against the constraint for good, and a
    model that predicts the constrained state imprecisely then hunts along it (the learned
    cart-pole controller with its cart bound tightened to 0.98 m and x* = 1: a limit cycle of
    +-0.12 m/s with the input saturating, against a rest at 0.98 m when it tracks the projection).

    Parameters
    ----------
    x : array_like or casadi expression, shape (nx,)
        The state now.
    ref : ndarray, shape (N + 1, nx), or casadi expression, shape (nx, N + 1)
        The reference window r_0 .. r_N: rows in time (numpy) or columns in time (CasADi).
    angles : sequence of int
        Indices of the angle states.
    x_min, x_max : ndarray, shape (nx,)
        The controller's state bounds (-inf, inf for none).

    Returns
    -------
    ndarray or casadi expression, like ``ref``
    """
    low, high = np.asarray(x_min, dtype=float), np.asarray(x_max, dtype=float)
    bounded = np.isfinite(low) | np.isfinite(high)
    if isinstance(ref, (ca.SX, ca.MX, ca.DM)):
        rows = []
        for i in range(ref.shape[0]):
            row = angle_window_near(x[i], ref[i, :]) if i in angles else ref[i, :]
            rows.append(ca.fmin(ca.fmax(row, low[i]), high[i]) if bounded[i] else row)
        return ca.vertcat(*rows)
    tracked = np.array(ref, dtype=float)
    for i in angles:
        tracked[:, i] = angle_window_near(x[i], tracked[:, i])
    if bounded.any():
        np.clip(tracked, low, high, out=tracked)
    return tracked


def tracking_error(x, r, angles=()):
    """x - r with the angle components wrapped; numpy or CasADi, column or row layout alike."""
    e = x - r
    if not angles:
        return e
    if isinstance(e, (ca.SX, ca.MX, ca.DM)):
        rows = [wrap_angle(e[i, :]) if i in angles else e[i, :] for i in range(e.shape[0])]
        return ca.vertcat(*rows)
    e = np.array(e, dtype=float)
    e[..., list(angles)] = wrap_angle(e[..., list(angles)])
    return e


def pad_rows(a: np.ndarray, rows: int) -> np.ndarray:
    """``a`` with its last row repeated until it has at least ``rows`` rows."""
    if a.shape[0] >= rows:
        return a
    return np.vstack([a, np.repeat(a[-1:], rows - a.shape[0], axis=0)])


def shift_one_step(a: np.ndarray, axis: int = 0) -> np.ndarray:
    """A plan moved one step ahead along ``axis``: the first step dropped, the last repeated."""
    rest, last = [slice(None)] * a.ndim, [slice(None)] * a.ndim
    rest[axis], last[axis] = slice(1, None), slice(-1, None)
    return np.concatenate([a[tuple(rest)], a[tuple(last)]], axis=axis)


def check_call(x, reference, u_reference, nx: int, nu: int, horizon: int):
    """The checked arguments of a controller call: x (nx,), the reference window (horizon + 1, nx)
    and the input reference (horizon, nu), zeros when none is given."""
    x = as_array(x, "x", (nx,))
    ref = check_reference(reference, horizon, nx)
    u_ref = np.zeros((horizon, nu)) if u_reference is None else \
        check_reference(u_reference, horizon - 1, nu, "u_reference")
    return x, ref, u_ref


def check_reference(reference, horizon: int, nx: int, field: str = "reference") -> np.ndarray:
    """A (horizon + 1, nx) reference window; shorter windows are padded with their last row."""
    ref = as_array(reference, field)
    if ref.ndim == 1 and ref.shape == (nx,):
        ref = ref[None, :]
    if ref.ndim != 2 or ref.shape[1] != nx or ref.shape[0] == 0:
        raise ArgumentError(f"{field}: expected shape (rows, {nx}) with rows <= {horizon + 1}, got {ref.shape}")
    return pad_rows(ref, horizon + 1)[: horizon + 1]
