"""The linear engine: the condensed QP, compiled once into one CasADi Function a step.

On a linear model predicted in the lifted space the lifted states are eliminated
(y_{k+1} = A y_k + B u_k are expressions, not variables): the QP's Hessian and constraint matrix do
not depend on the parameters, and its gradient and bounds are affine in them. ``koopoc.mpc.condensed``
computes those matrices with numpy in O(N^2) blocks (differentiating the ``Opti`` graph of
:class:`~koopoc.mpc.engines.opti.OptiProblem` took 1.2 s at N = 40 and about 60 s at N = 200 on the
Dubins model); each step then lifts x, forms the gradient and bounds and solves the QP inside a
single compiled Function, evaluated in place (CasADi's buffer API).
"""
from __future__ import annotations

import logging
import time

import casadi as ca
import numpy as np

from ...blas import one_blas_thread
from ..base import in_place, quiet_c_stdout, shift_one_step, tracked_reference
from ..condensed import condense, to_dm
from ..options import SLOW_BUILD_VARIABLES
from ..structured import hessian_condition
from .common import Engine

log = logging.getLogger(__name__)


def condensed_qp(model, options) -> tuple[tuple, float]:
    """The condensed QP of :class:`~koopoc.mpc.engines.opti.OptiProblem`, computed with numpy
    (``koopoc.mpc.condensed``), and its Hessian's condition number: what ``qp_form="auto"``
    decides on before anything is compiled.

    Parameters
    ----------
    model : LiftedModel
        Linear (no N), predicted in the lifted space.
    options : MPCOptions
        The checked settings.

    Returns
    -------
    matrices : tuple of casadi.DM
        H, G, the affine maps J, c of the parameters to [gradient; constraint offset], lbg, ubg.
    condition : float
        The condition number of H.
    """
    o = options
    if o.cost == "state":
        output, stage, terminal = model.C, o.Q, o.Q_terminal
    else:
        output, stage, terminal = np.eye(model.k), o.Q_lifted, o.Q_lifted
    # small dense products and an eigendecomposition: a second BLAS thread gains nothing on
    # them and, on a busy 2-core machine, stalls (eigvalsh of the N = 200 Dubins Hessian:
    # 4.2 s on two threads at load 6, 0.03 s on one)
    with one_blas_thread():
        qp = condense(model.A, model.B, model.C, o.horizon, o.block_of, nx=model.nx, output=output, W=stage,
                      W_terminal=terminal, R=o.R, R_delta=o.R_delta, u_min=o.u_min, u_max=o.u_max,
                      du_max=o.du_max, constrained=o.constrained, x_min=o.x_min, x_max=o.x_max,
                      soft=o.soft, per_step=o.slack == "per_step", slack_weight=o.slack_weight,
                      state_cost=o.cost == "state")
        matrices = to_dm(qp.H), to_dm(qp.G), to_dm(qp.J), ca.DM(qp.c), ca.DM(qp.lbg), ca.DM(qp.ubg)
        return matrices, hessian_condition(matrices[0])


class CondensedMPC(Engine):
    """The condensed QP of a linear lifted model, compiled once, solved by ``options.solver``.

    Parameters
    ----------
    model : LiftedModel
        Linear (no N), predicted in the lifted space.
    options : MPCOptions
        The checked settings.
    matrices : tuple of casadi.DM, optional
        The QP (H, G, J, c, lbg, ubg: min 1/2 z'H z + g'z s.t. lbg <= G z + o <= ubg with
        [g; o] = J p + c) to compile instead of :func:`condensed_qp`'s (a test passes those of the
        symbolic build).
    condition : float, optional
        Their Hessian's condition number, where the caller has it (else computed).

    Attributes
    ----------
    hessian_condition : float
        The condensed Hessian's condition number (``qp_form="auto"`` compares it).
    z : ndarray
        The next call's starting point: the last solution shifted by one step.
    """

    def __init__(self, model, options, matrices: tuple | None = None, condition: float | None = None):
        super().__init__(model, options)
        N, nu = self.horizon, self.nu
        if N * nu > SLOW_BUILD_VARIABLES:
            log.warning("KoopmanMPC: the condensed QP has %d input variables; each step solves it dense, in time "
                        "growing with the cube of its size (Dubins, 2 inputs, daqp: 1.3 ms a step at N = 80, 31 ms at "
                        "200, 0.5 s at 400 on a busy 2-core machine); qp_form='structured' grows linearly with N",
                        N * nu)
        n_con = options.constrained.size if options.soft else 0
        self._slack_shape = (n_con, N if options.slack == "per_step" else 1) if n_con else (0, 0)
        with quiet_c_stdout():     # solver instances (and qpOASES's banner) are made here
            self._compile(matrices, condition)
        self.z = np.zeros(self.n_z)

    def qp_matrices(self) -> tuple:
        """The QP this engine compiles, as :func:`condensed_qp` gives it for its model and options.

        Returns
        -------
        tuple of casadi.DM
            H, G, J, c, lbg, ubg.
        """
        return condensed_qp(self.model, self.options)[0]

    def _compile(self, matrices, condition) -> None:
        """The compiled step on ``matrices`` (default :func:`condensed_qp`'s)."""
        o = self.options
        if matrices is None:
            matrices, condition = condensed_qp(self.model, o)
        elif condition is None:
            with one_blas_thread():
                condition = hessian_condition(matrices[0])
        H_num, G_num, J_num, c_num, lbg, ubg = matrices
        self.hessian_condition = condition
        n_z = H_num.shape[0]
        qp = ca.conic("koopman_qp", o.solver, {"h": H_num.sparsity(), "a": G_num.sparsity()},
                      dict(error_on_fail=False, **o.solver_options))
        nx, nu, N = self.nx, self.nu, self.horizon
        x = ca.MX.sym("x", nx)
        ref, u_ref, u_prev = ca.MX.sym("ref", nx, N + 1), ca.MX.sym("u_ref", nu, N), ca.MX.sym("u_prev", nu)
        offset = ca.MX.sym("offset", nx)
        z_guess = ca.MX.sym("z_guess", n_z)
        ref_near = tracked_reference(x, ref, self.angles, o.x_min, o.x_max)
        y0 = self.model.lift_function(x)
        ref_lifted = self.model.lift_function.map(N + 1)(ref_near) if o.cost == "lifted" \
            else ca.MX.zeros(self.model.k, N + 1)
        p_value = ca.vertcat(*[ca.vec(v) for v in (y0, ref_near, ref_lifted, u_ref, u_prev, offset)])
        # gradient and constraint offset are affine in the parameters: constant (sparse)
        # matrices, so a step costs O(N nu (k + N nx)), not N products with a dense A
        affine_value = ca.mtimes(J_num, p_value) + c_num
        g_val, off_val = affine_value[:n_z], affine_value[n_z:]
        sol = qp(h=H_num, g=g_val, a=G_num, lba=lbg - off_val, uba=ubg - off_val, x0=z_guess)
        # the same QP's data apart from its solve: what the C export hands to daqp set up once
        self._qp_data = ca.Function("koopman_qp_data", [x, ref, u_ref, u_prev, offset],
                                    [g_val, lbg - off_val, ubg - off_val], ["x", "ref", "u_ref", "u_prev", "offset"],
                                    ["g", "lba", "uba"])
        self._qp_matrices = (H_num, G_num)
        self._step = ca.Function("koopman_mpc_step", [x, ref, u_ref, u_prev, z_guess, offset], [sol["x"], sol["cost"]],
                                 ["x", "ref", "u_ref", "u_prev", "z_guess", "offset"], ["z", "cost"])
        self.n_z = n_z
        self._shift = self._shifted(np.arange(n_z))    # the warm start's permutation, once
        self.qp_size = {"variables": n_z, "constraints": G_num.shape[0]}
        self._buffer, self._evaluate, self._args, self._res = in_place(self._step)
        try:    # the solver allocates its memory on the first evaluation; do it here, quietly
            self._evaluate()
        except RuntimeError:
            pass

    def _shifted(self, z: np.ndarray) -> np.ndarray:
        """The solution moved one step ahead (last step repeated): the next call's starting point.
        Blocked inputs and per-bound slacks have no steps to move and stay as they are."""
        parts = [(self.nu, self.options.n_blocks), self._slack_shape]
        out, start = [], 0
        for rows, count in parts:
            block = z[start: start + rows * count].reshape(count, rows)
            out.append((shift_one_step(block) if count == self.horizon else block).ravel())
            start += rows * count
        return np.concatenate(out + [z[start:]])

    def reset(self, u_previous: np.ndarray) -> None:
        # Forget the plan and the warm start; ``u_previous`` becomes the input in force
        super().reset(u_previous)
        self.z = np.zeros(self.n_z)

    def step(self, x, ref, u_ref, offset) -> np.ndarray:
        # the input to apply (the arguments checked by the caller)
        start = time.perf_counter()
        # column-major (nx, N+1) is the row-major (N+1, nx) reference: r_0, r_1, ...
        for arg, value in zip(self._args, (x, ref.ravel(), u_ref.ravel(), self.u_prev, self.z, offset)):
            arg[:] = value
        try:
            self._evaluate()
            st = self._buffer.stats()
        except RuntimeError as exc:    # an ill-posed QP (e.g. crossed bounds) is a failed solve
            st = {"success": False, "return_status": str(exc).strip().splitlines()[-1]}
        z = self._res[0].copy()
        elapsed = time.perf_counter() - start
        plan = None
        if st.get("success", False) and np.all(np.isfinite(z)):
            n_blocks = self.options.n_blocks
            plan = z[: self.nu * n_blocks].reshape(n_blocks, self.nu)[self.options.block_of]
            self.z = z[self._shift]
        return self.applied(plan, elapsed, int(st.get("iter_count", -1)), str(st.get("return_status", "unknown")), "QP")

    def condensed_step(self) -> dict:
        """The compiled step (see :meth:`koopoc.KoopmanMPC.condensed_step`).

        Returns
        -------
        dict
        """
        return {"function": self._step, "warm_start_shift": self._shift.copy(),
                "block_of": np.array(self.options.block_of), "qp_data": self._qp_data, "H": self._qp_matrices[0],
                "G": self._qp_matrices[1]}
