"""Koopman MPC: a convex QP on a lifted linear model (thesis algorithm 4), compiled to one call;
on a bilinear model, a short sequence of such QPs (``sqp.py``).

The problem reads as thesis eq. 2.7 in ``casadi.Opti('conic')`` (:meth:`KoopmanMPC._build_opti`,
which :meth:`KoopmanMPC.solve_with_opti` solves as the reference), with the lifted states
eliminated (y_{k+1} = A y_k + B u_k are expressions, not variables: the QP is condensed). Its
Hessian and constraint matrix do not depend on the parameters, and its gradient and bounds are
affine in them; the compiled step takes all of them from ``condensed.py``, which computes the same
matrices with numpy in O(N^2) blocks (differentiating the Opti graph took 1.2 s at N = 40 and
about 60 s at N = 200 on the Dubins model). Each step then lifts x, forms the gradient and bounds
and solves the QP inside a single compiled CasADi Function.
"""
from __future__ import annotations

import contextlib
import logging
import os
import sys
import time

import casadi as ca
import numpy as np

from ..errors import KoopocError, as_array, as_bounds, check_choice, check_positive
from ..koopman.edmd import one_blas_thread
from .base import SolveStats, angle_window_near, check_call, shift_one_step, weight_matrix
from .condensed import condense, to_dm
from .prediction import PREDICTIONS, LiftedPrediction, relifted_prediction
from .rti import ReliftedRiccati
from .sqp import SequentialQP
from .structured import QP_FORMS, StructuredQP, choose_qp_form, hessian_condition

log = logging.getLogger(__name__)

SOLVERS = {
    "daqp": {},
    "qpoases": {"printLevel": "none"},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 20000}},
}
COSTS = ("state", "lifted")
#: The longest horizon KoopmanMPC builds, and the condensed QP size past which its step is slow
#: enough to warn about (the warning's figures: ``benchmarks/mpc.py --build-times``).
MAX_HORIZON, SLOW_BUILD_VARIABLES = 1000, 200
STATE_CONSTRAINTS = ("soft", "hard")


@contextlib.contextmanager
def _quiet_c_stdout():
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
    """Accept a LiftedModel or a learner that exports one (``to_lifted()``)."""
    if hasattr(model, "to_lifted"):
        model = model.to_lifted()
    for attr in ("lift_function", "A", "B", "nx", "nu", "k"):
        if not hasattr(model, attr):
            raise KoopocError(f"model: expected a koopoc LiftedModel (lift, A, B, C), got {type(model).__name__}")
    return model



def _check_conic_options(solver: str, options: dict) -> None:
    """Refuse options ``solver``'s CasADi conic does not know, in one line, before anything is
    built (CasADi would raise its own multi-line RuntimeError when the QP is made)."""
    try:
        ca.conic("options_check", solver, {"h": ca.Sparsity.dense(1, 1), "a": ca.Sparsity(0, 1)}, options)
    except RuntimeError as exc:
        first = next((line for line in str(exc).splitlines() if line.strip()), str(exc))
        raise KoopocError(f"solver_options: {solver} does not take {sorted(options)}: "
                          f"{first.split(': ', 1)[-1].strip()}") from None

class KoopmanMPC:
    """Tracking MPC on a lifted linear model: one convex QP per step.

    Solves, at each call, with y_0 = lift(x) and y_{k+1} = A y_k + B u_k, ::

        min  sum_{k=1..N} ||C y_k - r_k||^2_Q  (Q_terminal at k = N)            cost="state"
             or ||y_k - lift(r_k)||^2_Q_lifted                                  cost="lifted"
           + sum_{k=0..N-1} ||u_k - u_ref,k||^2_R + ||u_k - u_{k-1}||^2_R_delta + slack penalty
        s.t. u_min <= u_k <= u_max,  |u_k - u_{k-1}| <= du_max,
             x_min <= C y_k <= x_max  (soft by default: violations cost slack_weight (s^2 + s))

    Q and R weigh physical states and inputs, as in :class:`koopoc.NMPC`, so both are compared on
    one cost. Angle references are moved to the branch (multiple of 2 pi) nearest the current
    state, so angle errors are wrapped. Bounds left out mean unbounded.

    Parameters
    ----------
    model : LiftedModel or a learner with ``to_lifted()``
    horizon : int
    Q, R : array_like
        Scalar, diagonal or matrix weights on states (nx) and inputs (nu).
    u_min, u_max, du_max, x_min, x_max : array_like, optional
        Left out: the ``plant``'s where one is given (as :class:`koopoc.NMPC` takes its plant's),
        else unbounded.
    plant : Plant, optional
        The plant this controller will drive: its input and state bounds fill those left out, and
        its dt, state and input names must be the model's.
    cost : {"state", "lifted"}
        "state" (default) tracks r_k through x = C y (exact for state-inclusive lifts; needs C);
        "lifted" is the thesis's form, tracking lift(r_k) with ``Q_lifted`` (default identity).
    Q_terminal, R_delta, Q_lifted : array_like, optional
    state_constraints : {"soft", "hard"}
    slack_weight : float
        Weight of the quadratic and linear slack penalties of soft state constraints.
    solver : {"daqp", "qpoases", "osqp"}
        The QP solver behind ``casadi.conic``.
    solver_options : dict, optional
        Options passed to the solver plugin (merged over koopoc's defaults).
    move_blocks : int or sequence of int, optional
        Move blocking: the horizon's inputs in blocks held constant, as a number of equal blocks
        (the last takes the remainder) or the block lengths (summing to ``horizon``). Fewer
        decisions for a long horizon; linear models only.
    slack : {"per_step", "per_bound"}
        Soft state constraints with one slack per bound and predicted step (default), or one per
        bound over the whole horizon (its largest violation): far fewer QP variables.
    sqp_iterations : int
        On a bilinear model (y+ = A y + B u + sum_i u_i N_i y): Gauss-Newton QPs per step, each
        condensed about the current plan, the first about the previous step's plan shifted by one
        step (default 1: the real-time iteration). ``stats.iterations`` counts the QPs solved.
        Ignored for a linear model, whose one QP is exact.
    warm_start : {"tracked", "shifted"}
        For the sequence of QPs (a bilinear model, or ``prediction="relifted"``), where the first QP
        of a step starts: the previous plan shifted by one
        step and tracked from the new state by the time-varying LQR of its linearisation, or that
        plan replayed as it is, whichever has the lower cost ("tracked", default); or always the
        plan replayed ("shifted"). See ``koopoc.mpc.sqp``.
    prediction : {"lifted", "relifted"}
        How the model predicts over the horizon: in the lifted space ("lifted", default: the
        Koopman predictor, y_0 = lift(x)), or read out and lifted again at every step
        ("relifted": x+ = decode(A lift(x) + B u + sum_i u_i N_i lift(x)), a nonlinear model on x,
        solved by the sequence of QPs on linear models too; ``cost="state"`` only). See
        ``koopoc.mpc.prediction``.
    gauss_newton : {"auto", "qp", "riccati"}
        Bilinear and re-lifted models: how each Gauss-Newton step is solved. "qp": the condensed QP
        of the sequence of QPs (``sqp.py``), which takes bounds, rate weights and a line search.
        "riccati": the unconstrained step by a Riccati recursion, rollout and Jacobians included,
        in one compiled CasADi call (``rti.py``), starting from the shifted previous plan and taking
        the full step; for ``prediction="relifted"`` with no input, rate or state bounds, no
        ``R_delta`` and ``sqp_iterations=1``. "auto" (default): "riccati" where it applies.
        ``gauss_newton`` then holds the choice.
    jit : bool
        With the Riccati step: compile it to C with the system's compiler (about 10 s at build,
        6-9x faster a step); without a compiler it runs uncompiled, logged. See ``rti.py``.
    qp_form : {"auto", "condensed", "structured"}
        Linear models: the QP with the lifted states eliminated ("condensed", solved by ``solver``)
        or kept as variables, the dynamics as constraints ("structured", HPIPM; see
        ``koopoc.mpc.structured``), or structured where the condensed Hessian's condition number
        (``hessian_condition``, computed once, unless "structured" is asked for) exceeds
        ``koopoc.mpc.structured.CONDITION_LIMIT`` (1e10), as on an unstable model over a long
        horizon ("auto", default). ``qp_form`` then holds the form chosen. Bilinear and re-lifted
        models solve condensed QPs.

    Examples
    --------
    >>> import casadi as ca, numpy as np, koopoc as kp
    >>> x = ca.SX.sym("x", 1)
    >>> identity = ca.Function("lift", [x], [x])
    >>> model = kp.LiftedModel(identity, identity, A=[[1.0]], B=[[0.1]], C=[[1.0]], dt=0.1)
    >>> mpc = kp.KoopmanMPC(model, horizon=10, Q=1.0, R=1e-3, u_min=-1, u_max=1)
    >>> round(float(mpc([0.0], np.ones((11, 1)))[0]), 6)
    1.0
    """

    def __init__(self, model, horizon: int, Q, R, *, u_min=None, u_max=None, du_max=None, x_min=None,
                 x_max=None, cost: str = "state", Q_terminal=None, R_delta=None, Q_lifted=None,
                 state_constraints: str = "soft", slack_weight: float = 1e4, solver: str = "daqp",
                 solver_options: dict | None = None, sqp_iterations: int = 1, warm_start: str = "tracked",
                 prediction: str = "lifted", move_blocks=None, slack: str = "per_step", qp_form: str = "auto",
                 gauss_newton: str = "auto", jit: bool = False, plant=None):
        model = as_lifted(model)
        if plant is not None:     # the plant's bounds where none are given, as NMPC does
            from types import SimpleNamespace

            from ..simulate import check_consistent

            check_consistent(plant, SimpleNamespace(model=model))
            u_min, u_max, x_min, x_max = (getattr(plant, name, None) if value is None else value for name, value in
                                          (("u_min", u_min), ("u_max", u_max), ("x_min", x_min), ("x_max", x_max)))
        check_positive(horizon, "horizon", integer=True)
        if horizon > MAX_HORIZON:
            raise KoopocError(f"horizon: expected at most {MAX_HORIZON} steps (a plan longer than that is no real-time "
                              f"controller: the condensed QP at N = 1000 on 2 inputs takes seconds a step), got {horizon}")
        check_choice(cost, "cost", COSTS)
        check_choice(state_constraints, "state_constraints", STATE_CONSTRAINTS)
        check_choice(solver, "solver", SOLVERS)
        check_choice(qp_form, "qp_form", QP_FORMS)
        check_positive(slack_weight, "slack_weight")
        nx, nu, N = model.nx, model.nu, int(horizon)
        self.model, self.horizon, self.nx, self.nu, self.angles = model, N, nx, nu, model.angles
        self.cost, self.solver = cost, solver
        self.Q = weight_matrix(Q, nx, "Q")
        self.R = weight_matrix(R, nu, "R")
        self.Q_terminal = self.Q if Q_terminal is None else weight_matrix(Q_terminal, nx, "Q_terminal")
        self.R_delta = None if R_delta is None else weight_matrix(R_delta, nu, "R_delta")
        self.Q_lifted = np.eye(model.k) if Q_lifted is None else weight_matrix(Q_lifted, model.k, "Q_lifted")
        self.u_min, self.u_max = as_bounds(u_min, u_max, nu, "input")
        self.du_max = None if du_max is None else as_bounds(None, du_max, nu, "input rate")[1]
        if self.du_max is not None and np.any(self.du_max < 0):
            raise KoopocError(f"du_max: expected values >= 0, got {self.du_max}")
        self.x_min, self.x_max = as_bounds(x_min, x_max, nx, "state")
        self._constrained = np.flatnonzero(np.isfinite(self.x_min) | np.isfinite(self.x_max))
        if model.C is None and (cost == "state" or self._constrained.size):
            raise KoopocError("model: cost='state' and state constraints need a linear read-out C; "
                              "this model has none (use cost='lifted', or a state-inclusive model)")
        self.state_constraints, self.slack_weight = state_constraints, float(slack_weight)
        check_positive(sqp_iterations, "sqp_iterations", integer=True)
        self.sqp_iterations = int(sqp_iterations)
        check_choice(warm_start, "warm_start", ("tracked", "shifted"))
        self.warm_start = warm_start
        check_choice(slack, "slack", ("per_step", "per_bound"))
        self.slack = slack
        check_choice(prediction, "prediction", PREDICTIONS)
        self.prediction = prediction
        if prediction == "relifted" and cost != "state":
            raise KoopocError(f"cost: prediction='relifted' tracks the states themselves (cost='state'), got {cost!r}")
        nonlinear = getattr(model, "N", None) is not None or prediction == "relifted"
        self.block_of = _block_index(move_blocks, N)
        if (move_blocks is not None or slack != "per_step") and nonlinear:
            raise KoopocError("move_blocks, slack: available on linear models predicted in the lifted space only; "
                              f"this one is {'bilinear' if getattr(model, 'N', None) is not None else 're-lifted'}")
        if solver_options is not None and not isinstance(solver_options, dict):
            raise KoopocError(f"solver_options: expected a dict of {solver} options, got {type(solver_options).__name__}")
        options = dict(SOLVERS[solver], **(solver_options or {}))
        _check_conic_options(solver, options)
        self.solver_options = options
        self._sqp = self._structured = self.hessian_condition = None
        if nonlinear and qp_form == "structured":
            raise KoopocError("qp_form: 'structured' is available on linear models predicted in the lifted space only")
        self.qp_form = "condensed"
        check_choice(gauss_newton, "gauss_newton", ("auto", "qp", "riccati"))
        if not isinstance(jit, (bool, np.bool_)):
            raise KoopocError(f"jit: expected True or False, got {jit!r}")
        self._rti = None
        if nonlinear:
            with _quiet_c_stdout():
                self._sqp = self._build_sqp(options)
            why_not = self._riccati_refusal()
            if gauss_newton == "riccati" and why_not:
                raise KoopocError(f"gauss_newton: 'riccati' solves the unconstrained re-lifted problem with one step a "
                                  f"call; this one has {why_not}")
            if gauss_newton == "riccati" or (gauss_newton == "auto" and not why_not):
                weights = np.stack([self.Q_terminal if t == N - 1 else self.Q for t in range(N)])
                self._rti = ReliftedRiccati(model, N, weights, self.R, self.angles, jit=bool(jit))
            self.gauss_newton = "riccati" if self._rti is not None else "qp"
            self.reset()
            return
        self.gauss_newton = None
        if qp_form != "structured" and N * nu > SLOW_BUILD_VARIABLES:
            log.warning("KoopmanMPC: the condensed QP has %d input variables; each step solves it dense, in time "
                        "growing with the cube of its size (Dubins, 2 inputs, daqp: 1.3 ms a step at N = 80, 31 ms at "
                        "200, 0.5 s at 400 on a busy 2-core machine); qp_form='structured' grows linearly with N",
                        N * nu)
        n_con = self._constrained.size if state_constraints == "soft" else 0
        self._slack_shape = (n_con, N if slack == "per_step" else 1) if n_con else (0, 0)
        if qp_form != "structured":     # the condensed step, and its Hessian's condition number
            with _quiet_c_stdout():     # solver instances (and qpOASES's banner) are made here
                self._compile(options)
        self.qp_form = choose_qp_form(qp_form, self.hessian_condition)
        if self.qp_form == "structured":
            self._structured = StructuredQP(
                model, N, Q=self.Q, R=self.R, Q_terminal=self.Q_terminal, R_delta=self.R_delta, Q_lifted=self.Q_lifted,
                cost=cost, u_min=self.u_min, u_max=self.u_max, du_max=self.du_max, constrained=self._constrained,
                x_min=self.x_min, x_max=self.x_max, soft=state_constraints == "soft", slack=slack,
                slack_weight=self.slack_weight, block_of=self.block_of)
            self._n_z, self.qp_size = self._structured.n_z, self._structured.qp_size
        self.reset()

    # -- the problem, as it reads in the thesis -------------------------------------------------
    def _build_opti(self, bilinear: bool = False) -> None:
        """The problem as thesis eq. 2.7: a QP (``Opti('conic')``) on a linear model; on a
        bilinear one the same problem is an NLP (plain ``Opti``), the reference of the SQP."""
        m, N, nx, nu = self.model, self.horizon, self.nx, self.nu
        A, B = ca.DM(m.A), ca.DM(m.B)
        Ns = [ca.DM(n) for n in m.N] if bilinear and m.N is not None else []
        relifted = self.prediction == "relifted"
        C = None if m.C is None else ca.DM(m.C)
        opti = ca.Opti() if bilinear else ca.Opti("conic")
        blocks = opti.variable(nu, int(self.block_of[-1]) + 1)
        U = blocks if blocks.shape[1] == N else ca.horzcat(*[blocks[:, b] for b in self.block_of])
        y0, ref = opti.parameter(nx if relifted else m.k), opti.parameter(nx, N + 1)
        ref_lifted, u_ref, u_prev = opti.parameter(m.k, N + 1), opti.parameter(nu, N), opti.parameter(nu)
        offset = opti.parameter(nx)  # an output disturbance: the states predicted are C y_k + offset
        S = None if self.state_constraints == "hard" else \
            opti.variable(self._constrained.size, N if self.slack == "per_step" else 1)
        cost, y = 0, y0
        for k in range(N):
            y_now = m.lift_function(y) if relifted else y       # relifted: y holds x itself
            y = A @ y_now + B @ U[:, k] + sum(U[i, k] * (Ns[i] @ y_now) for i in range(len(Ns)))
            if relifted:
                y = m.decode_function(y)
            x_k = y if relifted else C @ y if C is not None else None
            if self.cost == "state":
                e = x_k + offset - ref[:, k + 1]
                cost += ca.bilin(self.Q_terminal if k == N - 1 else self.Q, e, e)
            else:
                e = y - ref_lifted[:, k + 1]
                cost += ca.bilin(self.Q_lifted, e, e)
            du = U[:, k] - u_ref[:, k]
            cost += ca.bilin(self.R, du, du)
            rate = U[:, k] - (u_prev if k == 0 else U[:, k - 1])
            moves = k == 0 or self.block_of[k] != self.block_of[k - 1]  # inside a block u holds
            if self.R_delta is not None and moves:
                cost += ca.bilin(self.R_delta, rate, rate)
            if self.du_max is not None and moves:
                opti.subject_to(opti.bounded(-self.du_max, rate, self.du_max))
            for j, i in enumerate(self._constrained):
                xi = x_k[i] + offset[i]
                if S is None:
                    opti.subject_to(opti.bounded(self.x_min[i], xi, self.x_max[i]))
                    continue
                s_jk = S[j, k if self.slack == "per_step" else 0]
                if np.isfinite(self.x_max[i]):
                    opti.subject_to(xi - s_jk <= self.x_max[i])
                if np.isfinite(self.x_min[i]):
                    opti.subject_to(xi + s_jk >= self.x_min[i])
        if S is not None and S.numel():
            opti.subject_to(ca.vec(S) >= 0)
            cost += self.slack_weight * (ca.sumsqr(S) + ca.sum1(ca.vec(S)))
        for i in range(nu):
            if np.isfinite(self.u_min[i]) or np.isfinite(self.u_max[i]):
                opti.subject_to(opti.bounded(self.u_min[i], blocks[i, :], self.u_max[i]))
        opti.minimize(cost)
        self._opti, self._U, self._S = opti, U, S
        self._params = (y0, ref, ref_lifted, u_ref, u_prev, offset)

    # -- compiled once: fixed Hessian and constraint matrix, one Function per step ---------------
    def _condensed_matrices(self) -> tuple:
        """The QP of ``_build_opti`` condensed with numpy (``koopoc.mpc.condensed``): H, G, the
        affine maps J, c of the parameters to [gradient; constraint offset], lbg and ubg."""
        m = self.model
        if self.cost == "state":
            output, stage, terminal = m.C, self.Q, self.Q_terminal
        else:
            output, stage, terminal = np.eye(m.k), self.Q_lifted, self.Q_lifted
        qp = condense(m.A, m.B, m.C, self.horizon, self.block_of, nx=self.nx, output=output, W=stage,
                      W_terminal=terminal, R=self.R, R_delta=self.R_delta, u_min=self.u_min, u_max=self.u_max,
                      du_max=self.du_max, constrained=self._constrained, x_min=self.x_min, x_max=self.x_max,
                      soft=self.state_constraints == "soft", per_step=self.slack == "per_step",
                      slack_weight=self.slack_weight, state_cost=self.cost == "state")
        return to_dm(qp.H), to_dm(qp.G), to_dm(qp.J), ca.DM(qp.c), ca.DM(qp.lbg), ca.DM(qp.ubg)

    def _compile(self, solver_options: dict, matrices: tuple | None = None) -> None:
        """The compiled step on the QP ``matrices`` (H, G, J, c, lbg, ubg as DM: the QP
        min 1/2 z'H z + g'z s.t. lbg <= G z + o <= ubg with [g; o] = J p + c), by default
        :meth:`_condensed_matrices`; a test passes those of the symbolic build instead."""
        # small dense products and an eigendecomposition: a second BLAS thread gains nothing on
        # them and, on a busy 2-core machine, stalls (eigvalsh of the N = 200 Dubins Hessian:
        # 4.2 s on two threads at load 6, 0.03 s on one)
        with one_blas_thread():
            H_num, G_num, J_num, c_num, lbg, ubg = self._condensed_matrices() if matrices is None else matrices
            self.hessian_condition = hessian_condition(H_num)
        n_z = H_num.shape[0]
        qp = ca.conic("koopman_qp", self.solver, {"h": H_num.sparsity(), "a": G_num.sparsity()},
                      dict(error_on_fail=False, **solver_options))
        nx, nu, N = self.nx, self.nu, self.horizon
        x = ca.MX.sym("x", nx)
        ref, u_ref, u_prev = ca.MX.sym("ref", nx, N + 1), ca.MX.sym("u_ref", nu, N), ca.MX.sym("u_prev", nu)
        offset = ca.MX.sym("offset", nx)
        z_guess = ca.MX.sym("z_guess", n_z)
        ref_near = ca.vertcat(*[angle_window_near(x[i], ref[i, :]) if i in self.angles else ref[i, :]
                                for i in range(nx)])
        y0 = self.model.lift_function(x)
        ref_lifted = self.model.lift_function.map(N + 1)(ref_near) if self.cost == "lifted" else ca.MX.zeros(self.model.k, N + 1)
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
        self._n_z = n_z
        self._shift = self._shifted(np.arange(self._n_z))    # the warm start's permutation, once
        self.qp_size = {"variables": n_z, "constraints": G_num.shape[0]}
        # numpy <-> DM conversion costs ~20 us an argument; the buffer API evaluates in place
        self._args = [np.zeros(n) for n in (nx, nx * (N + 1), nu * N, nu, n_z, nx)]
        self._res = [np.zeros(n_z), np.zeros(1)]
        self._buffer, self._evaluate = self._step.buffer()
        for i, a in enumerate(self._args):
            self._buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buffer.set_res(i, memoryview(r))
        try:    # the solver allocates its memory on the first evaluation; do it here, quietly
            self._evaluate()
        except RuntimeError:
            pass

    # -- bilinear models: a sequence of condensed QPs ------------------------------------------
    def _riccati_refusal(self) -> str:
        """Why the Riccati step does not apply here ('' when it does)."""
        reasons = [why for why, bad in (
            ("prediction other than 'relifted'", self.prediction != "relifted"),
            ("input bounds", np.isfinite(self.u_min).any() or np.isfinite(self.u_max).any()),
            ("input rate bounds", self.du_max is not None), ("state bounds", self._constrained.size > 0),
            ("an input rate weight", self.R_delta is not None),
            ("more than one QP a step", self.sqp_iterations != 1)) if bad]
        return ", ".join(reasons)

    def _call_rti(self, x, ref, u_ref) -> np.ndarray:
        start = time.perf_counter()
        target = self._sqp_target(x, ref)
        U = u_ref.copy() if self._plan is None else shift_one_step(self._plan)
        U, _ = self._rti.step(x, U, target, u_ref)
        ok = bool(np.all(np.isfinite(U)))
        if ok:
            self._plan = U
            u = U[0]
        else:
            log.info("Koopman MPC (Riccati step) gave a non-finite plan; applying the shifted previous plan")
            u = self._fallback()
        self._u_prev = u
        self.stats = SolveStats(time.perf_counter() - start, 1, "riccati" if ok else "non-finite plan", ok)
        return u.copy()

    def _build_sqp(self, solver_options: dict) -> SequentialQP:
        m, N = self.model, self.horizon
        dynamics = relifted_prediction(m, N) if self.prediction == "relifted" else LiftedPrediction(m)
        if self.cost == "state":
            output, stage, terminal, angles = dynamics.C, self.Q, self.Q_terminal, self.angles
        else:
            output, stage, terminal, angles = np.eye(m.k), self.Q_lifted, self.Q_lifted, ()
        weights = np.stack([terminal if t == N - 1 else stage for t in range(N)])
        sqp = SequentialQP(dynamics, N, output, weights, angles, self.R, self.R_delta, self.u_min, self.u_max, self.du_max,
                           self._constrained, self.x_min, self.x_max, self.state_constraints == "soft",
                           self.slack_weight, self.solver, solver_options)
        self.qp_size = {"variables": sqp.H.shape[0], "constraints": sqp.n_con}
        return sqp

    def _reference_near(self, x, ref) -> np.ndarray:
        ref_near = ref.copy()
        for i in self.angles:
            ref_near[:, i] = angle_window_near(x[i], ref[:, i])
        return ref_near

    def _initial_plan(self, y0, target, u_ref) -> np.ndarray:
        """Where the SQP starts: the previous plan, shifted and tracked from y0 (``warm_start``), or
        the (clipped) input reference."""
        if self._plan is None:
            return np.clip(u_ref, self.u_min, self.u_max)
        if self.warm_start == "shifted" or self._plan_states is None:
            return shift_one_step(self._plan)
        return self._sqp.warm_start(y0, self._plan, self._plan_states, target, u_ref, self._u_prev)

    def _sqp_target(self, x, ref) -> np.ndarray:
        """What the SQP's cost tracks at steps 1..N: the reference near x, or its lift."""
        ref_near = self._reference_near(x, ref)[1:]
        return ref_near if self.cost == "state" else self.model.lift(ref_near)

    def _call_sqp(self, x, ref, u_ref) -> np.ndarray:
        start = time.perf_counter()
        target = self._sqp_target(x, ref)
        y0 = self._sqp.dynamics.lift(x)
        U = self._initial_plan(y0, target, u_ref)
        U, done, status = self._sqp.solve(y0, U, target, u_ref, self._u_prev, self.sqp_iterations)
        ok = done > 0
        if ok:
            self._plan = U
            self._plan_states = self._sqp.predict(y0, U) if self.warm_start == "tracked" else None
            u = U[0]
        else:
            log.info("Koopman MPC (bilinear) QP failed (%s); applying the shifted previous plan", status)
            u = self._fallback()
            self._plan_states = None
        self._u_prev = u
        self.stats = SolveStats(time.perf_counter() - start, done, status, ok)
        return u.copy()

    # -- the controller protocol ---------------------------------------------------------------
    def reset(self, u_previous=None) -> None:
        """Forget the warm start; the previous input (what the rate terms start from) becomes
        ``u_previous``, default zeros: pass the set points in force when taking over a running plant.

        Parameters
        ----------
        u_previous : array_like, shape (nu,), optional
            The input in force (default zeros).
        """
        self._z = np.zeros(self._n_z) if self._sqp is None else None
        self._plan = self._plan_states = None
        self._u_prev = np.zeros(self.nu) if u_previous is None else as_array(u_previous, "u_previous", (self.nu,)).copy()
        self.stats = None

    def __call__(self, x, reference, u_reference=None, *, offset=None) -> np.ndarray:
        """The input to apply at state ``x``. ``offset`` (nx,), optional: a constant output
        disturbance added to every predicted state (C y_k + offset), in cost and constraints alike:
        the estimate an offset-free controller keeps of what the model mispredicts (linear models).

        Parameters
        ----------
        x : array_like, shape (nx,)
            The plant's state now.
        reference : array_like, shape (horizon + 1, nx)
            Reference rows r_0 .. r_N, r_0 now.
        u_reference : array_like, shape (horizon, nu), optional
            Input reference (R then weighs u - u_ref).
        offset : array_like, shape (nx,), optional
            A constant output disturbance added to every predicted state.

        Returns
        -------
        ndarray, shape (nu,)
        """
        x, ref, u_ref = check_call(x, reference, u_reference, self.nx, self.nu, self.horizon)
        offset = np.zeros(self.nx) if offset is None else as_array(offset, "offset", (self.nx,))
        if np.any(offset != 0) and (self._sqp is not None or self.cost != "state"):
            raise KoopocError("offset: available with cost='state' on linear models predicted in the lifted space "
                              f"only; this controller has cost={self.cost!r}, prediction={self.prediction!r} on a "
                              f"{'bilinear' if getattr(self.model, 'N', None) is not None else 'linear'} model")
        if self._rti is not None:
            return self._call_rti(x, ref, u_ref)
        if self._sqp is not None:
            return self._call_sqp(x, ref, u_ref)
        start = time.perf_counter()
        if self._structured is not None:
            z, st = self._structured.solve(x, ref, u_ref, self._u_prev, self._z, offset)
        else:
            # column-major (nx, N+1) is the row-major (N+1, nx) reference: r_0, r_1, ...
            for arg, value in zip(self._args, (x, ref.ravel(), u_ref.ravel(), self._u_prev, self._z, offset)):
                arg[:] = value
            try:
                self._evaluate()
                st = self._buffer.stats()
            except RuntimeError as exc:    # an ill-posed QP (e.g. crossed bounds) is a failed solve
                st = {"success": False, "return_status": str(exc).strip().splitlines()[-1]}
            z = self._res[0].copy()
        elapsed = time.perf_counter() - start
        ok = bool(st.get("success", False)) and np.all(np.isfinite(z))
        if ok and self._structured is not None:
            self._plan, self._z = self._structured.plan(z), self._structured.shifted(z)
            u = self._plan[0]
        elif ok:
            n_blocks = int(self.block_of[-1]) + 1
            self._plan = z[: self.nu * n_blocks].reshape(n_blocks, self.nu)[self.block_of]
            self._z = z[self._shift]
            u = self._plan[0]
        else:
            log.info("Koopman MPC QP failed (%s); applying the shifted previous plan", st.get("return_status"))
            u = self._fallback()
        self._u_prev = u
        self.stats = SolveStats(elapsed, int(st.get("iter_count", -1)), str(st.get("return_status", "unknown")), ok)
        return u.copy()

    def condensed_step(self) -> dict:
        """The compiled step of a linear controller with a condensed QP, as ``__call__`` uses it
        (what :func:`koopoc.mpc.export_c.export_c` generates C from).

        Returns
        -------
        dict
            ``function``: the CasADi Function (x, ref (nx, N+1), u_ref (nu, N), u_prev, z_guess,
            offset) -> (z, cost), lift, gradient and bound maps and QP solve in one graph;
            ``warm_start_shift``: indices, the next call's z_guess is ``z[warm_start_shift]``;
            ``block_of``: the input block of each predicted step (z starts with the blocks' inputs);
            ``qp_data``: the Function (x, ref, u_ref, u_prev, offset) -> (g, lba, uba) of the QP
            min 1/2 z'H z + g'z s.t. lba <= G z <= uba that ``function`` solves, with ``H`` and
            ``G`` (sparse DM, constant).

        Examples
        --------
        >>> import casadi as ca, koopoc as kp
        >>> x = ca.SX.sym("x", 1)
        >>> f = ca.Function("lift", [x], [x])
        >>> model = kp.LiftedModel(f, f, A=[[1.0]], B=[[0.1]], C=[[1.0]], dt=0.1)
        >>> step = kp.KoopmanMPC(model, horizon=3, Q=1.0, R=1e-3).condensed_step()
        >>> step["function"].name(), step["warm_start_shift"].tolist()
        ('koopman_mpc_step', [1, 2, 2])
        """
        if self._sqp is not None or self._structured is not None:
            raise KoopocError(f"controller: a condensed QP step exists for linear models predicted in the lifted space "
                              f"with qp_form='condensed'; this one has qp_form={self.qp_form!r}, prediction="
                              f"{self.prediction!r} on a {'bilinear' if self.model.bilinear else 'linear'} model")
        return {"function": self._step, "warm_start_shift": self._shift.copy(), "block_of": self.block_of.copy(),
                "qp_data": self._qp_data, "H": self._qp_matrices[0], "G": self._qp_matrices[1]}

    def _shifted(self, z: np.ndarray) -> np.ndarray:
        """The solution moved one step ahead (last step repeated): the next call's starting point.
        Blocked inputs and per-bound slacks have no steps to move and stay as they are."""
        n_blocks = int(self.block_of[-1]) + 1
        parts = [(self.nu, n_blocks), self._slack_shape]
        out, start = [], 0
        for rows, count in parts:
            block = z[start: start + rows * count].reshape(count, rows)
            out.append((shift_one_step(block) if count == self.horizon else block).ravel())
            start += rows * count
        return np.concatenate(out + [z[start:]])

    def _fallback(self) -> np.ndarray:
        if self._plan is not None and self.horizon > 1:
            self._plan = shift_one_step(self._plan)
            return self._plan[0]
        return np.clip(np.zeros(self.nu), self.u_min, self.u_max)

    def solve_with_opti(self, x, reference, u_reference=None, *, offset=None) -> np.ndarray:
        """The same problem solved through the plain ``Opti`` path (no compilation): the reference
        the compiled step is tested against, and the baseline its speed is measured against. On a
        bilinear model it is the nonlinear problem solved by IPOPT from the plan the SQP would
        start from, the local solution that ``sqp_iterations`` Gauss-Newton QPs converge to.

        Parameters
        ----------
        x : array_like, shape (nx,)
            The plant's state now.
        reference : array_like, shape (horizon + 1, nx)
            Reference rows r_0 .. r_N, r_0 now.
        u_reference : array_like, shape (horizon, nu), optional
            Input reference (R then weighs u - u_ref).
        offset : array_like, shape (nx,), optional
            A constant output disturbance added to every predicted state.

        Returns
        -------
        ndarray, shape (nu,)
            The first input of the plan.
        """
        x, ref, u_ref = check_call(x, reference, u_reference, self.nx, self.nu, self.horizon)
        ref_near = self._reference_near(x, ref)
        if not hasattr(self, "_opti"):     # built on first use: the compiled step does not need it
            self._build_opti(bilinear=self._sqp is not None)
            if self._sqp is not None:
                self._opti.solver("ipopt", {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-12,
                                            "ipopt.sb": "yes"})
            else:
                with _quiet_c_stdout():
                    self._opti.solver(self.solver, dict(self.solver_options, error_on_fail=True))
        y0, ref_p, ref_lifted_p, u_ref_p, u_prev_p, offset_p = self._params
        opti = self._opti
        opti.set_value(y0, self.model.lift(x) if self.prediction == "lifted" else x)
        opti.set_value(ref_p, ref_near.T)
        opti.set_value(ref_lifted_p, self.model.lift(ref_near).T if self.cost == "lifted" else 0)
        opti.set_value(u_ref_p, u_ref.T)
        opti.set_value(u_prev_p, self._u_prev)
        opti.set_value(offset_p, np.zeros(self.nx) if offset is None else as_array(offset, "offset", (self.nx,)))
        if self._sqp is not None:
            opti.set_initial(self._U, self._initial_plan(self._sqp.dynamics.lift(x), self._sqp_target(x, ref), u_ref).T)
        with _quiet_c_stdout():
            solution = opti.solve()
        return np.asarray(solution.value(self._U)).reshape(self.nu, self.horizon)[:, 0]


def _block_index(move_blocks, horizon: int) -> np.ndarray:
    """For each predicted step, the index of the input block it uses."""
    if move_blocks is None:
        return np.arange(horizon)
    if isinstance(move_blocks, (int, np.integer)) and not isinstance(move_blocks, bool):
        if not 1 <= move_blocks <= horizon:
            raise KoopocError(f"move_blocks: expected a number of blocks in [1, horizon={horizon}], got {move_blocks}")
        size = horizon // int(move_blocks)
        lengths = [size] * (int(move_blocks) - 1) + [horizon - size * (int(move_blocks) - 1)]
    else:
        lengths = list(move_blocks)
        if not lengths or any(not isinstance(n, (int, np.integer)) or n < 1 for n in lengths) or sum(lengths) != horizon:
            raise KoopocError(f"move_blocks: expected positive block lengths summing to horizon={horizon}, got {lengths}")
    return np.repeat(np.arange(len(lengths)), lengths)
