"""The sequence of QPs' small algebra where the C kernel of :mod:`koopoc.mpc.kernel` is not
built (no C compiler, or ``KOOPOC_COMPILE=0``; :mod:`koopoc.mpc.fallback` runs the network then).

Condensing, the warm start's Riccati recursion and the nonlinear cost run in SX Functions
evaluated in place (CasADi's buffer API): for a few states each is a few thousand scalar
operations, which CasADi's virtual machine runs in tens of microseconds where numpy's dozens of
small calls took hundreds; numpy's code runs where it is the faster (``CONDENSE_MAX``,
``RICCATI_MAX_STATES``). The same numbers as numpy's to rounding (tests/test_relifted_speed.py).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .base import in_place


class _InPlace:
    """A CasADi Function evaluated in place (buffer API): ``inputs`` and ``outputs`` are numpy
    arrays bound to its arguments and results, ``evaluate()`` runs it."""

    def __init__(self, function: ca.Function):
        self.function = function
        self._buffer, self.evaluate, self.inputs, self.outputs = in_place(function)


def _rows(flat, t: int, rows: int, cols: int):
    """The t-th (rows, cols) matrix of a C-ordered stack of them, flattened in ``flat``."""
    n = rows * cols
    return ca.reshape(flat[t * n:(t + 1) * n], cols, rows).T


def _flat(M):
    """A matrix's entries in C order, as one dense column."""
    return ca.vec(ca.densify(M).T)


# one Function and one set of in-place buffers per shape, shared by every controller of the process:
# not reentrant (koopoc's controllers are called from one thread at a time)
_functions: dict = {}


def _cached(key, build):
    if key not in _functions:
        _functions[key] = _InPlace(build())
    return _functions[key]


def _condenser(N: int, k: int, nu: int) -> ca.Function:
    A, B = ca.SX.sym("A", N * k * k), ca.SX.sym("B", N * k * nu)
    blocks, M = [], ca.SX(k, 0)
    for t in range(N):
        At, Bt = _rows(A, t, k, k), _rows(B, t, k, nu)
        M = ca.horzcat(ca.mtimes(At, M) if t else M, Bt)        # d y_{t+1} / d (u_0 .. u_t)
        blocks.append(_flat(ca.horzcat(M, ca.SX(k, (N - t - 1) * nu))))
    return ca.Function("condense", [A, B], [ca.vertcat(*blocks)])


CONDENSE_MAX = 1600
"""Up to this N k^2 nu the condensing runs in CasADi, else in numpy: CasADi's virtual machine
takes about 5 ns an operation and the condensing N^2 k^2 nu / 2 multiply-adds, numpy's loop about
8 us a step (at N = 30, 80, 150 with k = 4, 2, 4 and N = 60 with k = 8: 0.05 against 0.3 ms at
N k^2 nu = 480, 2.0 against 1.3 ms at 2400)."""
RICCATI_MAX_STATES = 8
"""Up to this many states the Riccati recursion runs in CasADi, else in numpy: some 2 k^3
operations a step, at k = 8 a quarter of numpy's time, at k = 16 three times it."""


def prepare(N: int, k: int, nu: int) -> None:
    """Build the Functions :func:`condense` and :func:`riccati_gains` use for (N, k, nu) now (a
    few tenths of a second), not in a controller's first step.

    Parameters
    ----------
    N : int
        The horizon.
    k : int
        The states.
    nu : int
        The inputs.
    """
    if N * k * k * nu <= CONDENSE_MAX:
        _cached(("condense", N, k, nu), lambda: _condenser(N, k, nu))
    if k <= RICCATI_MAX_STATES:
        _cached(("riccati", N, k, nu), lambda: _riccati(N, k, nu))


def condense(A: np.ndarray, B: np.ndarray) -> np.ndarray | None:
    """M (N, k, N nu), M[t] = d y_{t+1} / d U, from A (N, k, k) and B (N, k, nu), in a CasADi
    Function built once for each (N, k, nu) (the C kernel's ``sqp_condense``); None above
    ``CONDENSE_MAX``, where numpy's loop is faster.

    Parameters
    ----------
    A : ndarray, shape (N, k, k)
        d y_{t+1} / d y_t.
    B : ndarray, shape (N, k, nu)
        d y_{t+1} / d u_t.

    Returns
    -------
    ndarray, shape (N, k, N nu), or None
    """
    N, k, nu = B.shape
    if N * k * k * nu > CONDENSE_MAX:
        return None
    f = _cached(("condense", N, k, nu), lambda: _condenser(N, k, nu))
    f.inputs[0][:], f.inputs[1][:] = A.ravel(), B.ravel()
    f.evaluate()
    return f.outputs[0].reshape(N, k, N * nu).copy()


def _riccati(N: int, k: int, nu: int) -> ca.Function:
    A, B, Q, R = ca.SX.sym("A", N * k * k), ca.SX.sym("B", N * k * nu), ca.SX.sym("Q", N * k * k), \
        ca.SX.sym("R", nu * nu)
    Rm = _rows(R, 0, nu, nu)
    P, gains, pivots = _rows(Q, N - 1, k, k), [None] * N, []
    for t in reversed(range(N)):
        At, Bt = _rows(A, t, k, k), _rows(B, t, k, nu)
        PB = ca.mtimes(P, Bt)
        S, b = Rm + ca.mtimes(Bt.T, PB), ca.mtimes(PB.T, At)
        L = [[None] * nu for _ in range(nu)]       # S = L L', as the C kernel factors it
        for i in range(nu):
            for q in range(i + 1):
                a = S[i, q] - sum((L[i][j] * L[q][j] for j in range(q)), ca.SX(0))
                if i == q:
                    pivots.append(a)
                    L[i][i] = ca.sqrt(a)
                else:
                    L[i][q] = a / L[q][q]
        K = ca.SX(nu, k)
        for c in range(k):      # K_t[:, c] = -S^{-1} b[:, c]
            y = [None] * nu
            for i in range(nu):
                y[i] = (b[i, c] - sum((L[i][j] * y[j] for j in range(i)), ca.SX(0))) / L[i][i]
            for i in reversed(range(nu)):
                y[i] = (y[i] - sum((L[j][i] * y[j] for j in range(i + 1, nu)), ca.SX(0))) / L[i][i]
            for i in range(nu):
                K[i, c] = -y[i]
        gains[t] = K
        P2 = ca.mtimes(At.T, ca.mtimes(P, At) + ca.mtimes(PB, K))
        if t:
            P = 0.5 * (P2 + P2.T) + _rows(Q, t - 1, k, k)
    return ca.Function("riccati", [A, B, Q, R], [ca.vertcat(*[_flat(K) for K in gains]), ca.vertcat(*pivots)])


def riccati_gains(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray | None:
    """The time-varying LQR gains K (N, nu, k) of (A_t, B_t) with stage weights Q (N, k, k) and
    R, in a CasADi Function built once for each (N, k, nu) (the C kernel's ``sqp_riccati``); None
    where some R + B'PB is not positive definite (the caller then takes its least-squares route)
    or k exceeds ``RICCATI_MAX_STATES`` (numpy's recursion is faster).

    Parameters
    ----------
    A : ndarray, shape (N, k, k)
    B : ndarray, shape (N, k, nu)
    Q : ndarray, shape (N, k, k)
        The weights on y_{t+1}.
    R : ndarray, shape (nu, nu)

    Returns
    -------
    ndarray, shape (N, nu, k), or None
    """
    N, k, nu = B.shape
    if k > RICCATI_MAX_STATES:
        return None
    f = _cached(("riccati", N, k, nu), lambda: _riccati(N, k, nu))
    for slot, a in zip(f.inputs, (A, B, Q, R)):
        slot[:] = np.ravel(a)
    f.evaluate()
    if not np.all(f.outputs[1] > 0):
        return None
    return f.outputs[0].reshape(N, nu, k).copy()


class CasadiCost:
    """The sequence of QPs' nonlinear cost in a CasADi Function, for fixed weights and bounds
    (:meth:`koopoc.mpc.sqp.SequentialQP.cost` is the reference; the C kernel's ``sqp_cost``).

    Parameters
    ----------
    N : int
        The horizon.
    output : ndarray, shape (nz, k)
        What the tracking term reads from y.
    weights : ndarray, shape (N, nz, nz)
    angles : sequence of int
        Output components whose errors are wrapped to (-pi, pi].
    R : ndarray, shape (nu, nu)
    R_delta : ndarray, shape (nu, nu), or None
    C_con : ndarray, shape (nc, k)
        The constrained rows.
    x_lo, x_hi : ndarray, shape (nc,)
    soft : bool
        Whether the constraints are soft (their violations penalised).
    slack_weight : float
    """

    def __init__(self, N, output, weights, angles, R, R_delta, C_con, x_lo, x_hi, soft, slack_weight):
        nz, k = output.shape
        nu = R.shape[0]
        C_con = np.asarray(C_con, dtype=float).reshape(-1, k)
        lo, hi = (np.broadcast_to(np.asarray(b, dtype=float), (len(C_con),)) for b in (x_lo, x_hi))
        Y, U = ca.SX.sym("Y", (N + 1) * k), ca.SX.sym("U", N * nu)
        ref, u_ref, u_prev = ca.SX.sym("ref", N * nz), ca.SX.sym("u_ref", N * nu), ca.SX.sym("u_prev", nu)
        identity = output.shape[0] == output.shape[1] and np.array_equal(output, np.eye(nz))
        J = ca.SX(0)
        for t in range(N):
            y = Y[(t + 1) * k:(t + 2) * k]
            e = (y if identity else ca.mtimes(ca.DM(output), y)) - ref[t * nz:(t + 1) * nz]
            for a in angles:
                e[a] = ca.atan2(ca.sin(e[a]), ca.cos(e[a]))
            J += ca.dot(e, ca.mtimes(ca.DM(weights[t]), e))
            du = U[t * nu:(t + 1) * nu] - u_ref[t * nu:(t + 1) * nu]
            J += ca.dot(du, ca.mtimes(ca.DM(R), du))
            if R_delta is not None:
                rate = U[t * nu:(t + 1) * nu] - (U[(t - 1) * nu:t * nu] if t else u_prev)
                J += ca.dot(rate, ca.mtimes(ca.DM(R_delta), rate))
            if soft and len(C_con):
                c = ca.mtimes(ca.DM(C_con), y)
                v = ca.fmax(c - ca.DM(hi), 0) + ca.fmax(ca.DM(lo) - c, 0)
                J += slack_weight * ca.sum1(v * v + v)
        self._f = _InPlace(ca.Function("sqp_cost", [Y, U, ref, u_ref, u_prev], [J]))
        self.N = N

    def __call__(self, Y, U, reference, u_reference, u_prev) -> float:
        """The cost of the plan U with states Y; inf where a state is not finite.

        Parameters
        ----------
        Y : ndarray, shape (N + 1, k)
        U : ndarray, shape (N, nu)
        reference : ndarray, shape (N, nz)
        u_reference : ndarray, shape (N, nu)
        u_prev : ndarray, shape (nu,)
        """
        if not np.all(np.isfinite(Y)):
            return np.inf
        f = self._f
        for slot, a in zip(f.inputs, (Y, U, reference, u_reference, u_prev)):
            slot[:] = np.ravel(a)
        f.evaluate()
        return float(f.outputs[0][0])
