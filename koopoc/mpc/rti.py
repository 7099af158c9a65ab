"""The real-time iteration on a re-lifted model without constraints: one Gauss-Newton step a
control step, solved by a Riccati recursion, compiled into one CasADi Function.

On x+ = F(x, u) = decode(A lift(x) + B u + sum_i u_i N_i lift(x)) (``prediction="relifted"``),
with the cost of :class:`koopoc.KoopmanMPC`,

    sum_{t=1..N} ||wrap(x_t - r_t)||^2_{W_t} + sum_{t=0..N-1} ||u_t - u_ref,t||^2_R,

each call starts from the previous plan shifted by one step (the input reference at the first
call), rolls F out from the measured state, linearises it along the rollout
(A_t = dF/dx, B_t = dF/du), and takes the full Gauss-Newton step: the linear-quadratic problem in
(dx, du) solved backwards by the Riccati recursion and forwards by its gains. That is the same
step the sequence of QPs (``sqp.py``) takes with one QP a step when nothing bounds it, at the cost
of one compiled call instead of a condensed QP built in numpy: about 0.1 ms a step on the Dubins
car's car-feature lift (N = 20) against 8-13 ms. It applies only where there are no input, rate
or state bounds and no input-rate weight; :class:`koopoc.KoopmanMPC` chooses it then (``gauss_newton``,
the engine :class:`~koopoc.mpc.engines.RiccatiMPC`).
"""
from __future__ import annotations

import logging
import os
import shutil
import tempfile

import casadi as ca
import numpy as np

from .base import in_place, wrap_angle

log = logging.getLogger(__name__)


def _compiled(fn: ca.Function, directory: str) -> tuple[ca.Function, bool, str]:
    """``fn`` compiled to C (CasADi's JIT through the system compiler), or ``fn`` itself with the
    reason it could not be; the build's files go to ``directory``, which the caller owns and removes."""
    compiler = shutil.which("gcc") or shutil.which("cc")
    if compiler is None:
        note = "no C compiler (gcc or cc) on PATH"
    else:
        try:
            # The shell compiler writes its C source, object and library into the working directory
            # unless told where ("directory" must end with a separator). CasADi's own cleanup is off:
            # it runs when the Function is freed, which at exit can be after the folder is gone, and
            # then warns "Failed to remove"; the folder takes the files with it instead.
            out = ca.Function(fn.name(), fn.sx_in(), fn.call(fn.sx_in()), fn.name_in(), fn.name_out(),
                              {"jit": True, "compiler": "shell", "jit_cleanup": False,
                               "jit_options": {"compiler": compiler, "flags": ["-O1"], "verbose": False,
                                               "directory": os.path.join(directory, ""), "cleanup": False}})
            out.buffer()       # the library is built and loaded here, so a failure shows now
            return out, True, f"compiled with {compiler} -O1"
        except RuntimeError as exc:
            note = f"compiling failed ({str(exc).splitlines()[0][:200]})"
    log.warning("Riccati step not compiled: %s; it runs in CasADi's virtual machine", note)
    return fn, False, note


class ReliftedRiccati:
    """One compiled Gauss-Newton step of the unconstrained re-lifted problem (module docstring).

    Parameters
    ----------
    model : LiftedModel
        Linear or bilinear, with ``lift_function`` and ``decode_function``.
    horizon : int
    weights : array_like (N, nx, nx)
        W_t on x_{t+1} - r_{t+1}, t = 0..N-1 (the last one the terminal weight).
    R : array_like (nu, nu)
    angles : sequence of int
        States whose errors are wrapped to (-pi, pi].
    jit : bool
        Compile the step to C with the system's compiler (``gcc -O1``, about 10 s at build, then
        6-9x faster: 0.03 against 0.2 ms on the Dubins car-feature model, N = 20), in a temporary
        folder of its own removed with this object, so nothing lands in the working directory.
        Without a compiler, or when compiling fails, the step stays CasADi's SX virtual machine, logged and
        said by ``compiled`` and ``compile_note``.

    Examples
    --------
    >>> import casadi as ca, numpy as np, koopoc as kp
    >>> x = ca.SX.sym("x", 1)
    >>> f = ca.Function("f", [x], [x])
    >>> model = kp.LiftedModel(f, f, A=[[1.0]], B=[[0.1]], C=[[1.0]], dt=0.1)
    >>> rti = ReliftedRiccati(model, 5, np.ones((5, 1, 1)), np.eye(1) * 1e-3, ())
    >>> U, X = rti.step(np.zeros(1), np.zeros((5, 1)), np.ones((5, 1)), np.zeros((5, 1)))
    >>> (0.1 * np.cumsum(U)).round(3)         # the new plan's states: x_{t+1} = x_t + 0.1 u_t
    array([0.916, 0.993, 0.999, 1.   , 1.   ])
    """

    def __init__(self, model, horizon: int, weights, R, angles, *, jit: bool = False):
        nx, nu, N = model.nx, model.nu, int(horizon)
        self.nx, self.nu, self.N = nx, nu, N
        xs, us = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        y = model.lift_function(xs)
        y_next = ca.mtimes(ca.DM(model.A), y) + ca.mtimes(ca.DM(model.B), us)
        for i in range(nu if model.N is not None else 0):
            y_next = y_next + us[i] * ca.mtimes(ca.DM(model.N[i]), y)
        x_next = model.decode_function(y_next)
        F = ca.Function("F", [xs, us], [x_next, ca.jacobian(x_next, xs), ca.jacobian(x_next, us)])

        x0, U = ca.SX.sym("x0", nx), ca.SX.sym("U", nu, N)
        Rt, Ur = ca.SX.sym("ref", nx, N), ca.SX.sym("u_ref", nu, N)
        W = [ca.DM(np.asarray(w, dtype=float)) for w in weights]
        Rm = ca.DM(np.asarray(R, dtype=float))
        X, A, B, E = [x0], [], [], []
        for t in range(N):        # rollout and its Jacobians
            xn, a, b = F(X[-1], U[:, t])
            X.append(xn)
            A.append(a)
            B.append(b)
            e = xn - Rt[:, t]
            if angles:
                e = ca.vertcat(*[wrap_angle(e[i]) if i in angles else e[i] for i in range(nx)])
            E.append(e)
        P, p = W[N - 1], ca.mtimes(W[N - 1], E[N - 1])       # value at x_N
        gains = [None] * N
        for t in range(N - 1, -1, -1):
            a, b = A[t], B[t]
            Quu = Rm + ca.mtimes([b.T, P, b])
            Qux = ca.mtimes([b.T, P, a])
            qu = ca.mtimes(Rm, U[:, t] - Ur[:, t]) + ca.mtimes(b.T, p)
            K, k = -ca.solve(Quu, Qux), -ca.solve(Quu, qu)
            gains[t] = (K, k)
            if t > 0:                                         # value at x_t (its own stage cost W_{t-1})
                P = ca.mtimes([a.T, P, a]) + ca.mtimes(Qux.T, K) + W[t - 1]
                P = 0.5 * (P + P.T)
                p = ca.mtimes(a.T, p) + ca.mtimes(Qux.T, k) + ca.mtimes(W[t - 1], E[t - 1])
        dx, steps = ca.SX.zeros(nx), []
        for t in range(N):
            K, k = gains[t]
            du = ca.mtimes(K, dx) + k
            steps.append(du)
            dx = ca.mtimes(A[t], dx) + ca.mtimes(B[t], du)
        U_new = U + ca.horzcat(*steps)
        self._step = ca.Function("relifted_riccati", [x0, U, Rt, Ur], [U_new, ca.horzcat(*X)])
        self.compiled, self.compile_note = False, "not asked (jit=False)"
        if jit:
            # removed with this object (or at exit); the loaded library keeps working once unlinked
            self._build = tempfile.TemporaryDirectory(prefix="koopoc-jit-")
            self._step, self.compiled, self.compile_note = _compiled(self._step, self._build.name)
        # a column-major (n, N) argument is the row-major (N, n) array's memory, so plans pass as they are
        self._buffer, self._evaluate, self._args, self._res = in_place(self._step)

    def step(self, x0, U, reference, u_reference) -> tuple[np.ndarray, np.ndarray]:
        """(new plan (N, nu), the rollout it was linearised along (N + 1, nx)) from the state x0, the
        plan U (N, nu), the targets r_1..r_N (N, nx) and the input reference (N, nu)."""
        for arg, value in zip(self._args, (x0, U, reference, u_reference)):
            arg[:] = np.asarray(value, dtype=float).ravel()
        self._evaluate()
        return self._res[0].reshape(self.N, self.nu).copy(), self._res[1].reshape(self.N + 1, self.nx).copy()
