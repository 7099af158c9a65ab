"""The Koopman MPC problem as it reads in the thesis (eq. 2.7), written with ``casadi.Opti``.

No engine solves this in its loop: it is the reference the engines are tested against (the
condensed QP's matrices are this problem's, row for row, tests/test_condensed_qp.py) and the
baseline their speed is measured against. On a linear model predicted in the lifted space it is a
QP (``Opti('conic')``, solved by the controller's QP solver); on a bilinear or re-lifted one an NLP
(plain ``Opti``, solved by IPOPT), the local solution the Gauss-Newton QPs converge to.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ...defaults import IPOPT_QUIET
from ...errors import SolverError


class OptiProblem:
    """The problem of a Koopman MPC as an ``Opti`` problem, with its parameters.

    Parameters
    ----------
    model : LiftedModel
        The model planned on.
    options : MPCOptions
        The controller's settings.
    nonlinear : bool
        Write the NLP (the bilinear terms and the re-lifting kept), solved by IPOPT, instead of the QP.

    Attributes
    ----------
    opti : casadi.Opti
        The problem.
    U : casadi.MX
        The inputs (nu, N), blocked inputs repeated.
    S : casadi.MX or None
        The slacks (None: hard state bounds).
    params : tuple of casadi.MX
        (y_0 (x itself when re-lifted), ref (nx, N+1), ref_lifted (k, N+1), u_ref (nu, N), u_prev,
        offset): the order of the condensed QP's parameter vector.
    """

    def __init__(self, model, options, *, nonlinear: bool = False):
        self.model, self.options, self.nonlinear = model, options, nonlinear
        o, m, N, nx, nu = options, model, options.horizon, model.nx, model.nu
        A, B = ca.DM(m.A), ca.DM(m.B)
        Ns = [ca.DM(n) for n in m.N] if nonlinear and m.N is not None else []
        relifted = o.prediction == "relifted"
        C = None if m.C is None else ca.DM(m.C)
        constrained = o.constrained
        opti = ca.Opti() if nonlinear else ca.Opti("conic")
        blocks = opti.variable(nu, o.n_blocks)
        U = blocks if blocks.shape[1] == N else ca.horzcat(*[blocks[:, b] for b in o.block_of])
        y0, ref = opti.parameter(nx if relifted else m.k), opti.parameter(nx, N + 1)
        ref_lifted, u_ref, u_prev = opti.parameter(m.k, N + 1), opti.parameter(nu, N), opti.parameter(nu)
        offset = opti.parameter(nx)  # an output disturbance: the states predicted are C y_k + offset
        S = None if o.state_constraints == "hard" else \
            opti.variable(constrained.size, N if o.slack == "per_step" else 1)
        cost, y = 0, y0
        for k in range(N):
            y_now = m.lift_function(y) if relifted else y       # relifted: y holds x itself
            y = A @ y_now + B @ U[:, k] + sum(U[i, k] * (Ns[i] @ y_now) for i in range(len(Ns)))
            if relifted:
                y = m.decode_function(y)
            x_k = y if relifted else C @ y if C is not None else None
            if o.cost == "state":
                e = x_k + offset - ref[:, k + 1]
                cost += ca.bilin(o.Q_terminal if k == N - 1 else o.Q, e, e)
            else:
                e = y - ref_lifted[:, k + 1]
                cost += ca.bilin(o.Q_lifted, e, e)
            du = U[:, k] - u_ref[:, k]
            cost += ca.bilin(o.R, du, du)
            rate = U[:, k] - (u_prev if k == 0 else U[:, k - 1])
            moves = k == 0 or o.block_of[k] != o.block_of[k - 1]  # inside a block u holds
            if o.R_delta is not None and moves:
                cost += ca.bilin(o.R_delta, rate, rate)
            if o.du_max is not None and moves:
                opti.subject_to(opti.bounded(-o.du_max, rate, o.du_max))
            for j, i in enumerate(constrained):
                xi = x_k[i] + offset[i]
                if S is None:
                    opti.subject_to(opti.bounded(o.x_min[i], xi, o.x_max[i]))
                    continue
                s_jk = S[j, k if o.slack == "per_step" else 0]
                if np.isfinite(o.x_max[i]):
                    opti.subject_to(xi - s_jk <= o.x_max[i])
                if np.isfinite(o.x_min[i]):
                    opti.subject_to(xi + s_jk >= o.x_min[i])
        if S is not None and S.numel():
            opti.subject_to(ca.vec(S) >= 0)
            cost += o.slack_weight * (ca.sumsqr(S) + ca.sum1(ca.vec(S)))
        for i in range(nu):
            if np.isfinite(o.u_min[i]) or np.isfinite(o.u_max[i]):
                opti.subject_to(opti.bounded(o.u_min[i], blocks[i, :], o.u_max[i]))
        opti.minimize(cost)
        self.opti, self.U, self.S = opti, U, S
        self.params = (y0, ref, ref_lifted, u_ref, u_prev, offset)
        self._solver_set = False

    def solve(self, x, ref_near, u_ref, u_prev, offset, start=None) -> np.ndarray:
        """The first input of the problem's solution at state ``x``.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            The state.
        ref_near : ndarray, shape (N + 1, nx)
            The reference rows, angles already moved near x.
        u_ref : ndarray, shape (N, nu)
            The input reference.
        u_prev : ndarray, shape (nu,)
            The input in force.
        offset : ndarray, shape (nx,)
            The output offset.
        start : ndarray (N, nu), optional
            The plan the solver starts from (the NLP's initial guess).

        Returns
        -------
        ndarray, shape (nu,)

        Raises
        ------
        SolverError
            Where the solver fails (the reference has no fallback).
        """
        o, opti = self.options, self.opti
        if not self._solver_set:
            if self.nonlinear:
                opti.solver("ipopt", {"print_time": False}, {**IPOPT_QUIET, "tol": 1e-12})
            else:
                opti.solver(o.solver, dict(o.solver_options, error_on_fail=True))
            self._solver_set = True
        y0, ref_p, ref_lifted_p, u_ref_p, u_prev_p, offset_p = self.params
        opti.set_value(y0, self.model.lift(x) if o.prediction == "lifted" else x)
        opti.set_value(ref_p, ref_near.T)
        opti.set_value(ref_lifted_p, self.model.lift(ref_near).T if o.cost == "lifted" else 0)
        opti.set_value(u_ref_p, u_ref.T)
        opti.set_value(u_prev_p, u_prev)
        opti.set_value(offset_p, offset)
        if start is not None:
            opti.set_initial(self.U, start.T)
        try:
            solution = opti.solve()
        except RuntimeError as exc:      # CasADi's message is many lines; the status says what failed
            try:
                status = opti.stats().get("return_status")
            except RuntimeError:
                status = None
            status = status or str(exc).strip().splitlines()[-1].strip()
            solver = "ipopt" if self.nonlinear else o.solver
            raise SolverError(f"solve_with_opti: {solver} did not solve the reference problem ({status})") from None
        return np.asarray(solution.value(self.U)).reshape(self.model.nu, o.horizon)[:, 0]
