"""The lifted linear MPC as a structured (multistage, sparse) QP, solved by HPIPM.

Why. The condensed QP of :class:`koopoc.KoopmanMPC` eliminates the lifted states,
y_k = A^k y_0 + sum_j A^(k-1-j) B u_j, so on an unstable model its Hessian holds products of
powers of A up to A^N: with the cart-pole linearised upright (|lambda| = 1.32 at dt = 0.05) its
condition number passes 1e16 by N = 60 and the dense solvers return wrong or failed solutions. Here
the lifted states stay decision variables and the dynamics are equality constraints, one stage at a
time; every matrix holds A at most once, whatever the horizon, and HPIPM's Riccati-based interior
point method solves the problem in O(N (k + nu)^3) instead of O((N nu)^3).

HPIPM's tolerances are absolute, and CasADi's interface gives every variable a box (+-1e8 where
unbounded). So the QP is solved equilibrated and scaled: z = s D z_e, rows scaled by E and the
cost by c / s^2, where D, E and c (Ruiz equilibration of the KKT matrix, as OSQP does) come from
the constant matrices once and s, an estimate of the solution's size, from each step's data; in
those units infinity is :data:`INFINITY`. Measured against the condensed form where that one is
well conditioned: plans within 3e-8 on the test oscillator; on the shipped pipeline model
(pressures in kPa, speeds in Hz, active pressure limits) within 2e-9, or 8e-6 along a direction
the cost hardly sees (the costs equal to 3e-11); 3e-11 with the oscillator's states in units 100
times smaller, but 4e-6 at 1000 times (the plan's last inputs). Where the weights span many
orders of magnitude (a slack weight of 1e4 on states in units 1e5 times smaller: 1e14 times the
tracking weight) HPIPM reported a plan off by 0.2 (a cost 0.3 % too high) as solved. Keep the
weights in proportion to the units.

The same problem as the condensed form: cost, input and rate bounds, soft (or hard) state
constraints, input reference, output offset, move blocks and both slack layouts. Stage k = 0..N-1
holds, in HPIPM's order [x_0 w_0 x_1 w_1 ... x_N] with the rows [gap_0 con_0 gap_1 con_1 ...]:

    x_k = [y_k; u_{k-1} (when rates are weighed, bounded or blocked); one slack per bound (slack="per_bound")]
          (x_0 is empty: y_0 = lift(x), u_{-1} = the previous input, both parameters)
    w_k = [u_k (when the input moves at k); the slacks of step k+1 (slack="per_step")]
          (the per-bound slacks are chosen in w_0 and carried in x_k from then on)
    gap_k: x_{k+1} = [A y_k + B u_k; u_k; slacks]        con_k: rate bounds at k, state bounds on
    y_{k+1} = A y_k + B u_k (written at stage k, where the slack of step k+1 lives); x_N = y_N.

Like the condensed form it is built once: the Hessian and constraint matrix are constant, the
gradient and bounds affine in the parameters (y_0, the reference and its lift, the input reference,
the previous input, the offset) through constant sparse matrices, and a step is one compiled
CasADi Function (lift, vectors, HPIPM).
"""
from __future__ import annotations

import logging

import casadi as ca
import numpy as np

from ..errors import ArgumentError, KoopocError, check_choice
from .base import in_place, tracked_reference

log = logging.getLogger(__name__)

QP_FORMS = ("auto", "condensed", "structured")

#: ``qp_form="auto"`` solves the structured QP when the condensed Hessian's condition number (its
#: largest over its smallest eigenvalue) exceeds this. In double precision a Cholesky factor of H
#: loses about log10(cond) of its 16 digits; above 1e10 fewer than 6 are left, fewer than the 1e-6
#: a plan is used to. On the upright cart-pole the condensed daqp inputs agreed with the
#: structured ones to 3e-7 at cond 2.8e9 (N = 40), were 1e-2 off at 1.9e14 (N = 60, reported
#: solved) and failed at every step from N = 100 (``benchmarks/mpc.py --only-qp-forms``).
CONDITION_LIMIT = 1e10

#: What HPIPM is given for an infinite bound, in the equilibrated and scaled units (see the
#: module's docstring). CasADi's interface bounds every variable, +-1e8 where unbounded; bounds
#: that far out leave a residual floor (1e-16 x 1e8) above tolerances of 1e-10, and HPIPM stopped
#: at its iteration limit even on unconstrained problems whose solution it had found. On data
#: scaled to order one, stand-ins from 1e3 to 1e5 all reached 1e-10; 1e6 did not.
INFINITY = 1e4

#: HPIPM in its robust mode, to the tolerances the condensed solvers reach (1e-10), with
#: complementarity to 1e-11: an interior point stops with slack x multiplier below res_m_max, so
#: on a weakly active bound both can be about its square root (at 1e-10 plans were 2e-7 off the
#: active-set solvers', at 1e-11 5e-8; at 1e-12 HPIPM stopped at its iteration limit on the
#: upright cart-pole). HPIPM starts from its own central point, not from the (shifted) guess,
#: unless ``{"hpipm": {"warm_start": 1}}`` is passed.
HPIPM_OPTIONS = {"inf": INFINITY, "hpipm": {"mode": "robust", "iter_max": 100, "res_g_max": 1e-10,
                                            "res_b_max": 1e-10, "res_d_max": 1e-10, "res_m_max": 1e-11}}

#: A failed first try whose iterate is this many times larger than its scale is solved again at
#: the iterate's size. A solution much larger than the estimate (a prediction that grows a
#: thousandfold over the horizon) leaves residuals above HPIPM's absolute tolerances, or is cut
#: off by the stand-in for infinity; the iterate it stopped at is close to it.
RETRY_GROWTH = 10.0


def hessian_condition(H) -> float:
    """The condition number of a symmetric positive semidefinite Hessian: its largest eigenvalue
    over its smallest, inf when it is singular."""
    H = np.asarray(ca.DM(H).full(), dtype=float)
    if H.size == 0:
        return 1.0
    eig = np.linalg.eigvalsh(0.5 * (H + H.T))
    return float(eig[-1] / eig[0]) if eig[0] > 0 else float("inf")


def choose_qp_form(qp_form: str, condition: float | None) -> str:
    """"condensed" or "structured" for ``qp_form`` ("auto" compares ``condition``, the condensed
    Hessian's condition number, with :data:`CONDITION_LIMIT`). An explicit "condensed" above the
    limit is kept, and logged as a warning: its solutions are not to be trusted there."""
    check_choice(qp_form, "qp_form", QP_FORMS)
    ill = condition is not None and not condition <= CONDITION_LIMIT
    if qp_form == "condensed" and ill:
        log.warning("Koopman MPC: the condensed Hessian's condition number is %.3g (above %.0e): expect wrong or "
                    "failed solutions; qp_form='structured' or 'auto' avoids them", condition, CONDITION_LIMIT)
    if qp_form == "auto":
        return "structured" if ill else "condensed"
    return qp_form


class StructuredQP:
    """The multistage QP of a linear lifted model, compiled once, solved by HPIPM each step.

    The arguments are those of :class:`koopoc.KoopmanMPC`, already checked into its
    :class:`~koopoc.mpc.MPCOptions` (weights as matrices, bounds as arrays with +-inf where
    unbounded; :class:`~koopoc.mpc.engines.StructuredMPC` passes them); ``constrained`` are the indices of the
    states with a finite bound, ``soft`` says whether their bounds carry slacks, laid out per step
    or per bound (``slack``), and ``block_of`` gives each step's input block (move blocking).

    A step is :meth:`solve`, which returns the QP's solution and the solver's statistics; the
    input plan is read from it by :meth:`plan`, and :meth:`shifted` moves it one step ahead as the
    next step's starting point, as the condensed form does with its own solution.

    Each step's QP is solved equilibrated and scaled (see the module's docstring). A solution
    that reaches half of the stand-in for infinity belongs to another problem and counts as
    failed. A failed try whose iterate is larger than :data:`RETRY_GROWTH` times its scale is
    solved once more at the iterate's size; the status says so (``stats["scale"]``: the last
    try's).

    Examples
    --------
    Chosen by ``KoopmanMPC`` (``qp_form="structured"``, or "auto" on an ill-conditioned problem):

    >>> import casadi as ca, numpy as np, koopoc as kp
    >>> x = ca.SX.sym("x", 1)
    >>> identity = ca.Function("lift", [x], [x])
    >>> model = kp.LiftedModel(identity, identity, A=[[1.0]], B=[[0.1]], C=[[1.0]], dt=0.1)
    >>> mpc = kp.KoopmanMPC(model, horizon=10, Q=1.0, R=1e-3, u_min=-1, u_max=1, qp_form="structured")
    >>> mpc.qp_form, round(float(mpc([0.0], np.ones((11, 1)))[0]), 6)
    ('structured', 1.0)
    """

    def __init__(self, model, horizon: int, *, Q, R, Q_terminal, R_delta, Q_lifted, cost: str, u_min, u_max, du_max,
                 constrained, x_min, x_max, soft: bool, slack: str, slack_weight: float, block_of,
                 solver_options: dict | None = None):
        check_choice(cost, "cost", ("state", "lifted"))
        check_choice(slack, "slack", ("per_step", "per_bound"))
        if getattr(model, "N", None) is not None:
            raise ArgumentError("model: the structured QP takes a linear lifted model; this one is bilinear")
        constrained = np.asarray(constrained, dtype=int)
        if model.C is None and (cost == "state" or constrained.size):
            raise ArgumentError("model: cost='state' and state constraints need a linear read-out C")
        self.model, self.N, self.nx, self.nu, self.cost = model, int(horizon), model.nx, model.nu, cost
        self.angles = tuple(model.angles)
        self.x_min, self.x_max = np.asarray(x_min, dtype=float), np.asarray(x_max, dtype=float)
        problem = _multistage(model, self.N, Q=Q, R=R, Q_terminal=Q_terminal, R_delta=R_delta, Q_lifted=Q_lifted,
                              cost=cost, u_min=u_min, u_max=u_max, du_max=du_max, constrained=constrained,
                              x_min=x_min, x_max=x_max, soft=soft, slack=slack, slack_weight=slack_weight,
                              block_of=np.asarray(block_of, dtype=int))
        self.structure, self._input_index = problem["structure"], problem["input_index"]
        self.n_z = problem["z"].numel()
        self.qp_size = {"variables": self.n_z, "constraints": problem["g"].numel()}
        self._shift = _shift_permutation(problem["keys"], shift_inputs=problem["all_move"])
        self._compile(problem, solver_options or {})

    def _compile(self, problem: dict, solver_options: dict) -> None:
        """Constant H and A, affine vectors, the HPIPM instance and the step Function."""
        f, zv, gv, params = problem["f"], problem["z"], problem["g"], problem["params"]
        N, nx, nu, n_z, m = self.N, self.nx, self.nu, self.n_z, self.model
        H = ca.hessian(f, zv)[0]
        G = ca.jacobian(gv, zv)
        P = ca.vertcat(*[ca.vec(p) for p in params])
        if ca.depends_on(H, P) or ca.depends_on(G, P):
            raise KoopocError("internal: the structured QP is not parametric in its vectors only")
        # gradient and row offsets are affine in the parameters: constant sparse maps, as condensed
        zero = ca.DM.zeros(n_z)
        affine = ca.vertcat(ca.substitute(ca.gradient(f, zv), zv, zero), ca.substitute(gv, zv, zero))
        matrices = ca.Function("structured_matrices", [zv, P], [H, G, ca.jacobian(affine, P), affine])
        H_num, G_num, J_num, c_num = (ca.sparsify(M) for M in matrices(zero, ca.DM.zeros(P.numel())))
        self.hessian, self.constraint_matrix = H_num, G_num

        st = self.structure
        options = dict(HPIPM_OPTIONS, error_on_fail=False, N=N, nx=st["nx"], nu=st["nu"], ng=st["ng"])
        for key, value in solver_options.items():
            options[key] = dict(options.get(key, {}), **value) if isinstance(value, dict) else value
        qp = ca.conic("koopman_structured_qp", "hpipm", {"h": H_num.sparsity(), "a": G_num.sparsity()}, options)
        self._reach_limit = 0.5 * options.get("inf", 1e8)

        # HPIPM's tolerances are absolute: solved in equilibrated variables z = s D z_e, rows
        # scaled by E, cost by c / s^2 (D, E, c from the constant matrices, once; s from the step's
        # data), in which the matrices, the vectors and the solution are all of order one
        D, E, c = _equilibrate(H_num, G_num)
        H_e = ca.DM(H_num.sparsity(), c * _scaled_nonzeros(H_num, D, D))
        G_e = ca.DM(G_num.sparsity(), _scaled_nonzeros(G_num, E, D))
        lbx, ubx, lbg, ubg = (np.asarray(problem[b], dtype=float) for b in ("lbx", "ubx", "lbg", "ubg"))

        x = ca.MX.sym("x", nx)
        ref, u_ref, u_prev = ca.MX.sym("ref", nx, N + 1), ca.MX.sym("u_ref", nu, N), ca.MX.sym("u_prev", nu)
        offset, z_guess, at_least = ca.MX.sym("offset", nx), ca.MX.sym("z_guess", n_z), ca.MX.sym("at_least")
        ref_near = tracked_reference(x, ref, self.angles, self.x_min, self.x_max)
        lifted = m.lift_function.map(N + 1)(ref_near) if self.cost == "lifted" else ca.MX.zeros(m.k, N + 1)
        p_value = ca.vertcat(*[ca.vec(p) for p in (m.lift_function(x), ref_near, lifted, u_ref, u_prev, offset)])
        affine_value = ca.mtimes(J_num, p_value) + c_num
        D_dm, E_dm = ca.DM(D), ca.DM(E)
        q = c * D_dm * affine_value[:n_z]
        lba, uba = E_dm * (ca.DM(lbg) - affine_value[n_z:]), E_dm * (ca.DM(ubg) - affine_value[n_z:])
        lbx_e, ubx_e = lbx / D, ubx / D

        # the solution's size, estimated (an overestimate loosens the tolerances as much): the
        # dynamics' offsets (A y_0: the state), the boxes of the variables bounded on both sides
        # (the inputs), for those without bounds (the lifted states) the unconstrained optimum along
        # their own axis, |q_i| / H_ii (a reference tracked), and the previous solution. Not the
        # one-sided bounds or the bounded ones' gradients: a slack's penalty says 1 / D_s, with
        # the slack at zero, and a state bound need not be anywhere near the state.
        diag = np.asarray(ca.diag(H_e)).ravel()
        free = np.flatnonzero(~np.isfinite(lbx) & ~np.isfinite(ubx) & (diag > 0))
        boxed = np.isfinite(lbx) & np.isfinite(ubx)
        equal = np.flatnonzero(lbg == ubg)
        along_axis = ca.mmax(ca.fabs(q[free.tolist()]) / ca.DM(diag[free])) if free.size else 0.0
        offsets = ca.mmax(ca.fabs(lba[equal.tolist()])) if equal.size else 0.0
        box = float(np.max(np.abs(np.concatenate([lbx_e[boxed], ubx_e[boxed]])), initial=0.0))
        scale = ca.fmax(ca.fmax(offsets, box), along_axis)
        scale = ca.fmax(scale, ca.fmax(ca.mmax(ca.fabs(z_guess / D_dm)), at_least))
        scale = ca.if_else(scale > 0, scale, 1.0)
        sol = qp(h=H_e, g=q / scale, a=G_e, lba=lba / scale, uba=uba / scale, lbx=ca.DM(lbx_e) / scale,
                 ubx=ca.DM(ubx_e) / scale, x0=z_guess / (D_dm * scale))
        reach = ca.fmax(ca.mmax(ca.fabs(sol["x"])), ca.mmax(ca.fabs(ca.mtimes(G_e, sol["x"]))))
        # CasADi 3.8.2's HPIPM interface writes the multipliers whether or not they are asked for:
        # a graph that leaves them out hands it null pointers and the process segfaults
        self._step = ca.Function("koopman_structured_step", [x, ref, u_ref, u_prev, z_guess, offset, at_least],
                                 [scale * D_dm * sol["x"], scale ** 2 / c * sol["cost"], scale, reach, sol["lam_a"],
                                  sol["lam_x"]],
                                 ["x", "ref", "u_ref", "u_prev", "z_guess", "offset", "scale_at_least"],
                                 ["z", "cost", "scale", "reach", "lam_a", "lam_x"])
        self._D = D
        self._buffer, self._evaluate, self._args, self._res = in_place(self._step)

    def solve(self, x, ref, u_ref, u_prev, z_guess, offset) -> tuple[np.ndarray, dict]:
        """One QP: x (nx,), the reference window (N + 1, nx), the input reference (N, nu), the
        previous input (nu,), the starting point (n_z,) and the output offset (nx,), all checked
        by the caller. Returns the solution z and HPIPM's statistics (``success``,
        ``return_status``, ``iter_count``, ``scale``); an ill-posed QP is a failed solve, not an
        exception. A failed first try whose iterate outgrew its scale (see the class) is solved
        again at the iterate's scale; the status then says so, and ``iter_count`` counts both."""
        # column-major (nx, N+1) is the row-major (N+1, nx) reference: r_0, r_1, ...
        for arg, value in zip(self._args, (x, np.ravel(ref), np.ravel(u_ref), u_prev, z_guess, offset, 0.0)):
            arg[:] = value
        stats = self._try()
        size = np.max(np.abs(self._res[0] / self._D), initial=0.0)        # in the equilibrated units
        if not stats["success"] and np.isfinite(size) and size > RETRY_GROWTH * stats["scale"]:
            first, self._args[6][0] = stats, size
            stats = self._try()
            stats = dict(stats, iter_count=int(first.get("iter_count", 0)) + int(stats.get("iter_count", 0)),
                         return_status=f"{stats.get('return_status')} (second try, at scale {size:.3g}; the first, "
                                       f"at scale {first['scale']:.3g}, ended with {first.get('return_status')})")
        return self._res[0].copy(), stats

    def _try(self) -> dict:
        try:
            self._evaluate()
            stats = self._buffer.stats()
        except RuntimeError as exc:
            return {"success": False, "return_status": str(exc).strip().splitlines()[-1], "scale": np.inf}
        stats = dict(stats, success=bool(stats.get("success", False)), scale=float(self._res[2][0]))
        if stats["success"] and not self._res[3][0] < self._reach_limit:
            stats.update(success=False, return_status="a predicted value reached HPIPM's stand-in for infinity")
        return stats

    def plan(self, z: np.ndarray) -> np.ndarray:
        """The inputs u_0..u_{N-1} (N, nu) of a solution z (held inputs repeated)."""
        return z[self._input_index]

    def shifted(self, z: np.ndarray) -> np.ndarray:
        """The solution moved one step ahead (last step repeated): the next call's starting
        point. Blocked inputs and per-bound slacks stay as they are, as in the condensed form."""
        return z[self._shift]


def _equilibrate(H: ca.DM, G: ca.DM, iterations: int = 25):
    """Ruiz equilibration of the KKT matrix [[H, G'], [G, 0]]: diagonal D (variables) and E (rows)
    that bring every row and column of [[D H D, D G' E], [E G D, 0]] to an infinity norm near 1,
    and a cost factor c that brings c D H D's columns to a mean norm of 1 (as OSQP does)."""
    n, m = H.size1(), G.size1()
    rows, cols = (np.asarray(i, dtype=int) for i in H.sparsity().get_triplet())
    g_rows, g_cols = (np.asarray(i, dtype=int) for i in G.sparsity().get_triplet())
    h, g = np.abs(np.asarray(H.nonzeros(), dtype=float)), np.abs(np.asarray(G.nonzeros(), dtype=float))
    D, E = np.ones(n), np.ones(m)
    for _ in range(iterations):
        hs, gs = h * D[rows] * D[cols], g * E[g_rows] * D[g_cols]
        col = np.zeros(n)
        np.maximum.at(col, cols, hs)
        np.maximum.at(col, g_cols, gs)
        row = np.zeros(m)
        np.maximum.at(row, g_rows, gs)
        D /= np.sqrt(np.where(col > 0, col, 1.0))
        E /= np.sqrt(np.where(row > 0, row, 1.0))
    hs = h * D[rows] * D[cols]
    col = np.zeros(n)
    np.maximum.at(col, cols, hs)
    mean = float(np.mean(col)) if n else 1.0
    return D, E, (1.0 / mean if mean > 0 else 1.0)


def _scaled_nonzeros(M: ca.DM, row_scale: np.ndarray, col_scale: np.ndarray) -> np.ndarray:
    rows, cols = (np.asarray(i, dtype=int) for i in M.sparsity().get_triplet())
    return np.asarray(M.nonzeros(), dtype=float) * row_scale[rows] * col_scale[cols]


def _shift_permutation(keys, shift_inputs: bool) -> np.ndarray:
    """For each variable (name, step, index), the position of the same variable one step later,
    or its own where there is none (the last step, and what has no steps to move)."""
    where = {key: n for n, key in enumerate(keys)}
    movable = {"y", "c", "s"} | ({"u"} if shift_inputs else set())
    return np.array([where.get((name, step + 1, i), n) if name in movable else n
                     for n, (name, step, i) in enumerate(keys)], dtype=int)


def _multistage(m, N: int, *, Q, R, Q_terminal, R_delta, Q_lifted, cost, u_min, u_max, du_max, constrained, x_min,
                x_max, soft, slack, slack_weight, block_of) -> dict:
    """The problem in HPIPM's order (see the module's docstring): cost f, variables z, rows g,
    their bounds, the parameters, the stage sizes, each variable's (name, step, index) and where
    each step's input is."""
    nx, nu, ky, nc = m.nx, m.nu, m.k, constrained.size
    A, B, C = ca.DM(m.A), ca.DM(m.B), None if m.C is None else ca.DM(m.C)
    moves = [k == 0 or block_of[k] != block_of[k - 1] for k in range(N)]
    per_step, per_bound = soft and nc > 0 and slack == "per_step", soft and nc > 0 and slack == "per_bound"
    carry = R_delta is not None or du_max is not None or not all(moves)     # u_{k-1} kept in the state

    y0, ref, ref_lifted = ca.MX.sym("y0", ky), ca.MX.sym("ref", nx, N + 1), ca.MX.sym("ref_lifted", ky, N + 1)
    u_ref, u_prev, offset = ca.MX.sym("u_ref", nu, N), ca.MX.sym("u_prev", nu), ca.MX.sym("offset", nx)
    z, keys, lbx, ubx, rows, lbg, ubg = [], [], [], [], [], [], []
    counts = [0, 0]                                          # variables and rows so far

    def variable(name, n, key, lo=-np.inf, hi=np.inf):
        v = ca.MX.sym(name, n)
        z.append(v)
        counts[0] += n
        keys.extend((key[0], key[1], i) for i in range(n))
        lbx.extend(np.broadcast_to(lo, (n,)))
        ubx.extend(np.broadcast_to(hi, (n,)))
        return v

    def constrain(expr, lo, hi):
        rows.append(expr)
        counts[1] += expr.numel()
        lbg.extend(np.broadcast_to(lo, (expr.numel(),)))
        ubg.extend(np.broadcast_to(hi, (expr.numel(),)))

    n_x, n_w, n_g = [0], [], []
    f, y, c, s_bar = 0, y0, u_prev, None                     # stage 0's "state": parameters
    input_index, block_start = np.zeros((N, nu), dtype=int), {}
    for k in range(N):
        last, start = k == N - 1, counts[0]
        # w_k
        v = variable(f"u_{k}", nu, ("u", int(block_of[k])), u_min, u_max) if moves[k] else None
        s = variable(f"s_{k + 1}", nc, ("s", k + 1), 0.0) if per_step else None
        if per_bound and k == 0:
            s_bar = variable("s_bar", nc, ("s_bar", 0), 0.0)
        n_w.append(counts[0] - start)
        if moves[k]:
            block_start[int(block_of[k])] = start
        input_index[k] = block_start[int(block_of[k])] + np.arange(nu)
        u = v if moves[k] else c
        rate = u - c if carry or k == 0 else None
        y_next = ca.mtimes(A, y) + ca.mtimes(B, u)
        # x_{k+1}, declared after w_k so that the gap rows' -I falls on it; the gap rows, then con_k
        start = counts[0]
        y_new = variable(f"y_{k + 1}", ky, ("y", k + 1))
        c_new = variable(f"c_{k + 1}", nu, ("c", k + 1)) if carry and not last else None
        s_bar_new = variable(f"s_bar_{k + 1}", nc, ("s_bar_carried", k + 1)) if per_bound and not last else None
        n_x.append(counts[0] - start)
        constrain(y_next - y_new, 0.0, 0.0)
        if c_new is not None:
            constrain(u - c_new, 0.0, 0.0)
        if s_bar_new is not None:
            constrain(s_bar - s_bar_new, 0.0, 0.0)
        start = counts[1]
        if du_max is not None and moves[k]:
            constrain(rate, -du_max, du_max)
        for j, i in enumerate(constrained):
            xi = ca.mtimes(C[i, :], y_next) + offset[i]
            if not soft:
                constrain(xi, x_min[i], x_max[i])
                continue
            s_j = s[j] if per_step else s_bar[j]
            if np.isfinite(x_max[i]):
                constrain(xi - s_j, -np.inf, x_max[i])
            if np.isfinite(x_min[i]):
                constrain(xi + s_j, x_min[i], np.inf)
        n_g.append(counts[1] - start)
        # the cost, as the condensed form's: tracking at k + 1, input, rate where it moves, slacks
        if cost == "state":
            e = ca.mtimes(C, y_new) + offset - ref[:, k + 1]
            f += ca.bilin(ca.DM(Q_terminal if last else Q), e, e)
        else:
            e = y_new - ref_lifted[:, k + 1]
            f += ca.bilin(ca.DM(Q_lifted), e, e)
        du = u - u_ref[:, k]
        f += ca.bilin(ca.DM(R), du, du)
        if R_delta is not None and moves[k]:
            f += ca.bilin(ca.DM(R_delta), rate, rate)
        slacks = s if per_step else s_bar if per_bound and k == 0 else None
        if slacks is not None:
            f += slack_weight * (ca.sumsqr(slacks) + ca.sum1(slacks))
        y, c, s_bar = y_new, c_new, s_bar_new if s_bar_new is not None else s_bar
    n_w.append(0)
    n_g.append(0)
    zv, gv = ca.vertcat(*z), ca.vertcat(*rows)
    structure = {"N": N, "nx": n_x, "nu": n_w, "ng": n_g}
    if sum(n_x) + sum(n_w) != zv.numel() or sum(n_x[1:]) + sum(n_g) != gv.numel():
        raise KoopocError(f"internal: the structured QP's stages do not add up ({structure})")
    return {"f": f, "z": zv, "g": gv, "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg,
            "params": (y0, ref, ref_lifted, u_ref, u_prev, offset), "structure": structure, "keys": keys,
            "input_index": input_index, "all_move": bool(all(moves))}
