"""Koopman MPC on a bilinear lifted model: a short sequence of condensed QPs per step.

On y+ = A y + B u + sum_i u_i N_i y the predicted states are no longer affine in the inputs, so
the problem of :class:`koopoc.KoopmanMPC` becomes a (small) nonlinear least-squares problem. Each
iteration linearises the lifted rollout about the current plan U (Gauss-Newton),

    y_{t+1} + dy_{t+1} = f(y_t, u_t) + (A + sum_i u_t,i N_i) dy_t + (B + [N_1 y_t ... N_nu y_t]) du_t,

eliminates the dy (condensing: dY = M dU, M built forward in time), and solves the resulting QP in
dU with the same cost, bounds and soft state constraints as the linear case; the next plan is
U + a dU with the longest a in 1, 1/2, ... that lowers the nonlinear cost. One iteration per step,
warm-started from the previous step's plan, is the real-time iteration; more iterations converge to
a local solution of the nonlinear problem.

Keeping a linearisation. With ``relinearise_above`` > 0, a QP after a step's first keeps the
sensitivities M of the last linearisation where the plan has moved no input by more than
``relinearise_above`` of its range since, and takes the residuals, the state rows' values and the
line search's cost of the current plan: on a re-lifted network the Jacobians are the largest part
of a QP's time, and M errs in proportion to that drift (an inexact Newton step).

The warm start. Replaying the previous plan's inputs from the state actually reached diverges from
that plan wherever the model is unstable (a pendulum near upright, a swing that must arrive with the
right energy): a small model error moves the start into another, much worse, local solution, where
a few Gauss-Newton steps stay. So the shifted plan is *tracked* instead: u_t = U_t + K_t (y_t - Y_t),
with K_t the time-varying LQR gains of the step's last linearisation (the same Jacobians and weights),
clipped to the input and rate bounds; the start is whichever of that and the plain shifted plan has
the lower nonlinear cost. On the cart-pole's own equations with the pole 5 % heavy, one QP a step
at N = 30, the plain shifted plan fails all six cases and the tracked one passes all six; at
N = 60 with the pole 1 % heavy, 0 and 6 (``benchmarks/sqp_true_model.py --mass-error 0.05
[--horizon 60] [--warm-start shifted]``).

What a step costs. The QP is evaluated in place (CasADi's buffer API); the QP without the state
rows and their slacks is solved first where the last full QP left every state row inactive, and
its step is taken where it keeps them all, when it is the full QP's (the dropped rows' multipliers
and slacks are zero there); with soft constraints, the QP with the state rows hard and no slacks
next, whose step is taken where it is feasible and no row's multiplier exceeds ``slack_weight``,
when it solves the soft QP with zero slacks (the linear penalty is exact there): where the plan
rests on a bound (the cart-pole's track end) it takes the place of the soft QP at a quarter of its
time; then the QP with slacks on the first ``EARLY_SOFT_STEPS`` steps' rows only and the later rows
hard, taken on the same test of the later rows' multipliers: where the start lies just past a
bound (the cart at rest 1e-5 m past the track's tightened end), only the first steps need slacks,
and it takes the place of the soft QP there. Rollouts and costs are kept for the plans a step asks for again (the
warm start's candidates, the line search's base). For few states (``koopoc.mpc.kernel.
SMALL_STATE``) the condensing, the warm start's Riccati recursion and the nonlinear cost run in
the C kernel of ``koopoc.mpc.kernel``, in CasADi Functions (``koopoc.mpc.casadi_algebra``) where it
is not built, as chosen when the SequentialQP is built (``algebra``); each is tested against its
numpy code (tests/test_relifted_speed.py), which runs for more states.
"""
from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

from .base import in_place, shift_one_step, wrap_angle
from . import casadi_algebra, kernel
from .kernel import CompiledCost, condense, gauss_newton_terms, kernel_library, riccati_gains
from .prediction import tracked_rollout

KEPT_ROLLOUTS = 3   # the tracked and the shifted start, and the plan the last step accepted
EARLY_SOFT_STEPS = 3    # a state past its bound now can only be brought back over a plan's first steps
SLACK_USED = 1e-9       # a slack above this is in use (an ADMM solver's zero is inexact): only which QP is tried next


class _BufferedQP:
    """A dense QP through ``casadi.conic``, evaluated in place (buffer API): a call with numpy
    arguments converted each dense H and A to a DM, about two thirds of the call (1.5 ms against
    0.6 ms on the cart-pole's N = 30 QP). ``H`` and ``A`` are column-major views of the solver's
    arguments, ``inputs`` all of them by name, ``multipliers`` the last solution's of the rows."""

    def __init__(self, name: str, solver: str, nv: int, n_con: int, options: dict):
        self.function = ca.conic(name, solver, {"h": ca.Sparsity.dense(nv, nv), "a": ca.Sparsity.dense(n_con, nv)},
                                 dict(error_on_fail=False, **options))
        f = self.function
        self._buffer, self._evaluate, self._args, self._res = in_place(f)
        self.inputs = {n: self._args[i] for i, n in enumerate(f.name_in())}
        self.H = self.inputs["h"].reshape(nv, nv, order="F")
        self.A = self.inputs["a"].reshape(n_con, nv, order="F")
        self.multipliers = self._res[f.name_out().index("lam_a")]

    def solve(self) -> tuple[np.ndarray, dict]:
        """(the solution, the solver's stats); RuntimeError where the solver refuses the QP."""
        for name in ("x0", "lam_x0", "lam_a0"):     # the solver starts cold, as a call without them did
            self.inputs[name][:] = 0.0
        self._evaluate()
        return self._res[0], self._buffer.stats()


class Linearisation(Sequence):
    """The pairs (A_t, B_t) of a linearisation along a plan, kept as the arrays A (N, k, k) and
    B (N, k, nu) the kernel gave (zipping and stacking them again cost more than the products
    they feed)."""

    def __init__(self, A: np.ndarray, B: np.ndarray):
        self.A, self.B = A, B

    def __len__(self) -> int:
        return len(self.A)

    def __getitem__(self, t):
        return self.A[t], self.B[t]


def _stacked(linearisation) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(linearisation, Linearisation):
        return linearisation.A, linearisation.B
    return tuple(np.asarray(J) for J in zip(*linearisation))


def _key(*arrays) -> bytes:
    """The arrays' values as one key (their shapes are fixed within a SequentialQP)."""
    return b"".join(np.ascontiguousarray(a, dtype=float).tobytes() for a in arrays)


def _remember(kept: dict, key: bytes, value, size: int) -> None:
    """Keep ``value`` under ``key`` as the newest of at most ``size``."""
    kept.pop(key, None)
    kept[key] = value
    while len(kept) > size:
        del kept[next(iter(kept))]


def _least_squares(S: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The minimum-norm least-squares solution of S X = b: ``numpy.linalg.lstsq``, by division
    for one input (its 1 x 1 case, without lstsq's SVD call, the larger part of the warm start's
    Riccati recursion in numpy). Least squares, not solve: S = R + B' P B is singular where R is
    only semi-definite."""
    if S.shape == (1, 1):
        s = S[0, 0]
        return b / s if s != 0 else np.zeros_like(b)
    return np.linalg.lstsq(S, b, rcond=None)[0]


class SequentialQP:
    """The condensed Gauss-Newton QP of a bilinear lifted model, rebuilt about each plan.

    ``dynamics`` is how it predicts (``prediction.py``: in the lifted space, or re-lifted each
    step, where y is x itself); ``output`` (n_z, k) maps y to what the cost tracks (C for ``cost="state"``, I for
    ``"lifted"``); ``weights`` are the (N, n_z, n_z) stage weights on it; ``angles`` are the
    output components whose errors are wrapped to (-pi, pi] at every predicted step, as NMPC does
    (the linear QP can only move the reference branch; here the residual is nonlinear anyway, and
    the wrap lets the prediction reach the target from either side); ``constrained`` rows of C
    carry state bounds. Everything else is in physical units, as in :class:`KoopmanMPC`.
    ``algebra`` says where the condensing and the warm start's Riccati recursion run: "C" (the
    kernel of :mod:`koopoc.mpc.kernel`), "CasADi" (:mod:`koopoc.mpc.casadi_algebra`, where the kernel
    is not built; each in numpy where that is faster, above its ``CONDENSE_MAX`` and
    ``RICCATI_MAX_STATES``) or "numpy" (more than ``SMALL_STATE`` states); the nonlinear cost runs in C
    wherever the kernel is built, else in CasADi up to ``SMALL_STATE`` states, else in numpy.
    """

    def __init__(self, dynamics, horizon: int, output: np.ndarray, weights: np.ndarray, angles, R: np.ndarray,
                 R_delta, u_min, u_max, du_max, constrained, x_min, x_max, soft: bool, slack_weight: float,
                 solver: str, solver_options: dict):
        self.dynamics, self.N, self.nu, self.k = dynamics, horizon, dynamics.nu, dynamics.k
        self.output, self.weights, self.angles, self.R, self.R_delta = output, weights, list(angles), R, R_delta
        self._stage = output.T @ weights @ output        # (N, k, k): C' W_t C, the recursion's stage weights
        self.u_min, self.u_max, self.du_max = u_min, u_max, du_max
        self.constrained, self.soft, self.slack_weight = constrained, soft, slack_weight
        self.C_con = dynamics.C[constrained] if len(constrained) else np.zeros((0, dynamics.k))
        self.x_lo, self.x_hi = x_min[constrained], x_max[constrained]
        N, nu, nc = horizon, self.nu, len(constrained)
        self.n_du, self.n_s = N * nu, (N * nc if soft else 0)
        nv = self.n_du + self.n_s
        # input-rate rows: D U - [u_prev; 0 ...] (D: first differences, block lower bidiagonal)
        self.D = np.eye(N * nu) - np.eye(N * nu, k=-nu)
        n_rate = N * nu if du_max is not None else 0
        n_state = N * nc * (2 if soft else 1)
        self.n_rate, self.n_con = n_rate, n_rate + n_state
        self._full = _BufferedQP("koopman_sqp_qp", solver, nv, self.n_con, solver_options)
        self.qp, self.H, self.Acon = self._full.function, self._full.H, self._full.A
        self._qp_in = self._full.inputs
        # the same QP without the state rows and their slacks: where its solution keeps every
        # state row, it is the full QP's (the dropped rows' multipliers and slacks are zero at
        # it), and it solves several times faster (0.08 against 0.5 ms on the cart-pole at N = 35)
        self._free = _BufferedQP("koopman_sqp_qp_free", solver, self.n_du, n_rate, solver_options) \
            if n_state else None
        self._try_free = True
        if self._free is not None and n_rate:
            self._free.A[:, :] = self.D
        # the same QP with the state rows hard and no slacks: where it is feasible and no row's
        # multiplier exceeds the slack's linear weight, its step with zero slacks solves the soft
        # QP's KKT conditions (the linear penalty is exact there), at half the variables and a
        # third of the rows (0.1 against 0.4 ms at the cart-pole's track end, where the free QP fails)
        self._hard = self._exact_penalty_qp("koopman_sqp_qp_hard", 0, solver, solver_options) if self.n_s else None
        self._try_hard = True
        # and with slacks on the rows of the first EARLY_SOFT_STEPS steps only, the rest hard: where
        # no hard row's multiplier exceeds the slack weight, its solution with zero slacks on them is
        # the soft QP's, as for the hard QP; where a start lies past a bound (the cart at rest just
        # past the track's tightened end) the soft QP needs slacks on the first steps alone
        self._n_early = min(EARLY_SOFT_STEPS, N) * nc if self.n_s else 0
        self._early = self._exact_penalty_qp("koopman_sqp_qp_early", self._n_early, solver, solver_options) \
            if 0 < self._n_early < N * nc else None
        self._try_early = True
        self.linearisation = []             # (A_t, B_t) about the plan last linearised at
        self._sensitivities = None          # M of that linearisation, for the QPs that keep it
        self._rollouts, self._costs = {}, {}    # the last rollouts and costs: a step asks for each up to four times
        if self.n_s:
            self.H[self.n_du:, self.n_du:] = 2 * slack_weight * np.eye(self.n_s)
        if n_rate:
            self.Acon[:n_rate, :self.n_du] = self.D
        if self.n_s:
            n = N * nc
            self.Acon[n_rate:n_rate + n, self.n_du:], self.Acon[n_rate + n:, self.n_du:] = -np.eye(n), np.eye(n)
        # what every QP shares: the input weight's block, the rate terms' matrices, tiled bounds
        self._R2_blocks = 2 * np.kron(np.eye(N), R)
        self._rate_hessian = None if R_delta is None else self.D.T @ np.kron(np.eye(N), R_delta) @ self.D
        self._rate_gradient = None if R_delta is None else self.D.T @ np.kron(np.eye(N), R_delta)
        self._du_bound = None if du_max is None else np.tile(du_max, N)
        self._u_lo, self._u_hi = np.tile(u_min, N), np.tile(u_max, N)
        span = np.asarray(u_max, float) - np.asarray(u_min, float)
        self._input_range = np.where(np.isfinite(span) & (span > 0), span, 1.0)     # the stopping test's units
        self._x_lo, self._x_hi = np.tile(self.x_lo, N), np.tile(self.x_hi, N)
        self._identity_output = output.shape == (self.k, self.k) and np.array_equal(output, np.eye(self.k))
        # where the small dense algebra runs, chosen once (a C kernel built later, or KOOPOC_COMPILE
        # set later, changes nothing here): the C kernel, else CasADi, numpy for many states
        self._library = kernel_library()[0]
        small = self.k <= kernel.SMALL_STATE
        self.algebra = ("C" if self._library is not None else "CasADi") if small else "numpy"
        cost_terms = (weights, self.angles, R, R_delta, self.C_con, self.x_lo, self.x_hi, soft, slack_weight)
        self._compiled_cost = CompiledCost(self._library, output, *cost_terms) if self._library is not None else \
            (casadi_algebra.CasadiCost(horizon, output, *cost_terms) if small else None)
        if self.algebra == "CasADi":
            casadi_algebra.prepare(horizon, self.k, self.nu)

    def predict(self, y0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """The rollout Y (N + 1, k) along the plan U (N, nu); non-finite where it overflows. The
        last ``KEPT_ROLLOUTS`` are kept: the warm start's two candidates' costs, the QP about the
        one chosen and the line search's base cost, and the plan's states after the accepted
        step, each roll out a plan just rolled out."""
        key = _key(y0, U)
        Y = self._rollouts.get(key)
        if Y is None:
            with np.errstate(over="ignore", invalid="ignore"):
                Y = self.dynamics.rollout(y0, U)
            self._keep(y0, U, Y, key)
        return Y

    def _keep(self, y0, U, Y, key=None) -> None:
        _remember(self._rollouts, _key(y0, U) if key is None else key, Y, KEPT_ROLLOUTS)

    def sensitivities(self, Y: np.ndarray, U: np.ndarray) -> np.ndarray:
        """M (N, k, N nu): M[t] = d y_{t+1} / d U along the rollout Y (forward in time, zero for
        inputs after t)."""
        N, nu = self.N, self.nu
        with np.errstate(over="ignore", invalid="ignore"):
            arrays = getattr(self.dynamics, "jacobian_arrays", None)
            self.linearisation = Linearisation(*arrays(Y, U)) if arrays is not None else \
                self.dynamics.jacobians_along(Y, U)
            A, B = _stacked(self.linearisation)
            M = casadi_algebra.condense(A, B) if self.algebra == "CasADi" else condense(A, B, self._library)
            if M is not None:
                return M
            M = np.zeros((N, self.k, N * nu))
            for t, (A_t, B_t) in enumerate(self.linearisation):
                if t:
                    M[t, :, : t * nu] = A_t @ M[t - 1, :, : t * nu]
                M[t, :, t * nu:(t + 1) * nu] = B_t
        return M

    def feedback_gains(self) -> np.ndarray:
        """K (N, nu, k), K[t] for t = 0..N-1: the time-varying LQR of the last linearisation, with
        the QP's output weights on y_{t+1} and R on u_t (the rate terms left out: it only steers a
        warm start)."""
        A, B = _stacked(self.linearisation)
        compiled = casadi_algebra.riccati_gains(A, B, self._stage, self.R) if self.algebra == "CasADi" else \
            riccati_gains(A, B, self._stage, self.R, self._library)
        if compiled is not None:
            return compiled
        K = np.zeros((self.N, self.nu, self.k))
        stage = self._stage
        P = stage[-1]
        for t in reversed(range(self.N)):
            A_t, B_t = self.linearisation[t]
            PB = P @ B_t
            K[t] = -_least_squares(self.R + B_t.T @ PB, PB.T @ A_t)
            P = A_t.T @ (P @ A_t + PB @ K[t])
            if t:
                P = 0.5 * (P + P.T) + stage[t - 1]
        return K

    def warm_start(self, y0, plan, plan_states, reference, u_reference, u_prev) -> np.ndarray:
        """Where the next step's iterations start: the previous ``plan`` (N, nu) and its predicted
        ``plan_states`` (N + 1, k), shifted by one step and tracked from y0 by the feedback of
        :meth:`feedback_gains` (see the module's docstring), or the plain shifted plan when that
        has the lower nonlinear cost (or the tracked rollout overflows)."""
        shifted = shift_one_step(plan)
        with np.errstate(over="ignore", invalid="ignore"):
            try:
                gains = self.feedback_gains()
            except np.linalg.LinAlgError:
                return shifted
            gains = np.concatenate([gains[1:], gains[-1:]])
            if not np.isfinite(gains).all():
                return shifted
            targets = plan_states[1:]
            track = getattr(self.dynamics, "tracked_rollout", None)
            args = (np.asarray(y0, float), shifted, gains, targets, self.u_min, self.u_max, self.du_max,
                    np.asarray(u_prev, float))
            tracked, Y = track(*args) if track is not None else tracked_rollout(self.dynamics.step, *args)
        if not np.isfinite(tracked).all():
            return shifted
        self._keep(y0, tracked, Y)      # its cost, and the QP about it when chosen, need no new rollout
        cost = lambda U: self.cost(y0, U, reference, u_reference, u_prev)
        return tracked if cost(tracked) <= cost(shifted) else shifted

    def tracking_error(self, Y: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """output y_t - r_t for t = 1..N, angle components wrapped."""
        e = (Y[1:] if self._identity_output else Y[1:] @ self.output.T) - reference
        if self.angles:
            e[:, self.angles] = wrap_angle(e[:, self.angles])
        return e

    def cost(self, y0, U, reference, u_reference, u_prev) -> float:
        """The nonlinear cost of plan U, the one each QP models: tracking, input and rate terms,
        and the soft state-constraint penalty on the violations (inf when the rollout overflows)."""
        key = _key(y0, U, reference, u_reference, u_prev)
        if key in self._costs:      # the line search's base: the warm start's or the last step's
            return self._costs[key]
        J = self._cost(self.predict(y0, U), U, reference, u_reference, u_prev)
        _remember(self._costs, key, J, KEPT_ROLLOUTS)
        return J

    def _cost(self, Y, U, reference, u_reference, u_prev) -> float:
        if self._compiled_cost is not None:
            return self._compiled_cost(Y, U, reference, u_reference, u_prev)
        return self._numpy_cost(Y, U, reference, u_reference, u_prev)

    def _numpy_cost(self, Y, U, reference, u_reference, u_prev) -> float:
        if not np.all(np.isfinite(Y)):
            return np.inf
        e, du = self.tracking_error(Y, reference), U - u_reference
        J = np.sum((self.weights @ e[:, :, None])[:, :, 0] * e) + np.sum((du @ self.R) * du)
        if self.R_delta is not None:
            rate = np.diff(np.vstack([u_prev, U]), axis=0)
            J += np.sum((rate @ self.R_delta) * rate)
        if self.soft and len(self.constrained):
            Xc = Y[1:] @ self.C_con.T
            v = np.maximum(Xc - self.x_hi, 0) + np.maximum(self.x_lo - Xc, 0)
            J += self.slack_weight * np.sum(v**2 + v)
        return float(J)

    def line_search(self, y0, U, step, reference, u_reference, u_prev, halvings: int = 10):
        """The longest of step, step / 2, ... that lowers the nonlinear cost (full Gauss-Newton
        steps can cycle between two plans on a strongly nonlinear model); None when none does.
        Every trial plan is a convex combination of feasible ones, so bounds and rate limits hold."""
        base = self.cost(y0, U, reference, u_reference, u_prev)
        alpha = 1.0
        for _ in range(halvings + 1):
            trial = self._within_bounds(U + alpha * step)
            if self.cost(y0, trial, reference, u_reference, u_prev) < base or not np.isfinite(base):
                return trial
            alpha /= 2
        return None

    def iterate(self, y0, U, reference, u_reference, u_prev, linearise: bool = True) -> tuple[np.ndarray | None, dict]:
        """One Gauss-Newton QP about the plan U; returns (U + its step, solver stats), or None
        for the plan when the QP failed. With ``linearise=False`` the QP keeps the sensitivities
        of the last linearisation within the current :meth:`solve` (the residuals, state rows and
        costs are U's); outside one, or before its first, it linearises."""
        N, nu, n_du = self.N, self.nu, self.n_du
        Y = self.predict(y0, U)
        finite = np.isfinite(Y).all()
        if not finite:
            M = Y
        elif linearise or self._sensitivities is None:
            M = self._sensitivities = self.sensitivities(Y, U)
        else:
            M = self._sensitivities
        if not (finite and np.isfinite(M).all()):     # the model blew up along the plan
            return None, {"success": False, "return_status": "non-finite prediction along the plan"}
        G = M if self._identity_output else self.output @ M            # (N, n_z, N nu)
        e = self.tracking_error(Y, reference)
        u = U.ravel()
        du_ref = u - u_reference.ravel()
        H, g = self.H, self._qp_in["g"]
        if not gauss_newton_terms(G, self.weights, e, nu, self._R2_blocks, H, g, self._library):
            WG = self.weights @ G
            n_out = G.shape[1]
            H[:n_du, :n_du] = 2 * (G.reshape(N * n_out, n_du).T @ WG.reshape(N * n_out, n_du)) + self._R2_blocks
            g[:n_du] = 2 * (WG.reshape(N * n_out, n_du).T @ e.ravel())
        g[:n_du] += 2 * (du_ref.reshape(N, nu) @ self.R).ravel()
        rate = self.D @ u
        rate[:nu] -= u_prev
        if self.R_delta is not None:
            H[:n_du, :n_du] += 2 * self._rate_hessian
            g[:n_du] += 2 * self._rate_gradient @ rate
        if self.n_s:
            g[n_du:] = self.slack_weight
        lba, uba = self._qp_in["lba"], self._qp_in["uba"]
        lba[:], uba[:] = -np.inf, np.inf
        if self.n_rate:
            lba[:self.n_rate], uba[:self.n_rate] = -self._du_bound - rate, self._du_bound - rate
        if len(self.constrained):
            Xc = (Y[1:] @ self.C_con.T).ravel()                          # (N nc,)
            Gc = (self.C_con @ M).reshape(-1, n_du)
            lo, hi = self._x_lo - Xc, self._x_hi - Xc
            r0, n = self.n_rate, Gc.shape[0]
            if self.soft:
                self.Acon[r0:r0 + n, :n_du], self.Acon[r0 + n:, :n_du] = Gc, Gc
                uba[r0:r0 + n], lba[r0 + n:] = hi, lo
            else:
                self.Acon[r0:, :n_du] = Gc
                lba[r0:], uba[r0:] = lo, hi
        lbx, ubx = self._qp_in["lbx"], self._qp_in["ubx"]
        lbx[:n_du], ubx[:n_du] = self._u_lo - u, self._u_hi - u
        lbx[n_du:], ubx[n_du:] = 0.0, np.inf
        if self._free is not None and self._try_free:
            step, stats = self._solve_free(lo, hi, Gc)
            if step is not None:
                return self._within_bounds(U + step.reshape(N, nu)), stats
        if self._hard is not None and self._try_hard:
            step, stats = self._solve_hard(lo, hi, Gc)
            if step is not None:
                return self._within_bounds(U + step.reshape(N, nu)), stats
        if self._early is not None and self._try_early:
            step, stats = self._solve_early(lo, hi, Gc)
            if step is not None:
                return self._within_bounds(U + step.reshape(N, nu)), stats
        try:
            x, stats = self._full.solve()
        except RuntimeError as exc:     # an ill-posed QP is a failed solve, as on the linear path
            return None, {"success": False, "return_status": str(exc).strip().splitlines()[-1]}
        step = x[:n_du].copy()
        if not stats.get("success", False) or not np.all(np.isfinite(step)):
            return None, stats
        if self._free is not None:      # would the QP without state rows have done? Then try it next time
            self._try_free = self._keeps_state_rows(step, lo, hi, Gc)
        if self._hard is not None:      # and the hard QP, where no slack is used
            self._try_hard = not np.any(x[n_du:] > SLACK_USED)
        if self._early is not None:     # and the QP of early slacks, where no later one is used
            self._try_early = not np.any(x[n_du + self._n_early:] > SLACK_USED)
        return self._within_bounds(U + step.reshape(N, nu)), stats

    def _within_bounds(self, U: np.ndarray) -> np.ndarray:
        """U clipped to the input bounds: a QP's step to a bound lands on it only to rounding
        (u + (u_min - u) can be an ulp past u_min), and an input is never applied past its bound."""
        return np.minimum(np.maximum(U, self.u_min), self.u_max)

    def _keeps_state_rows(self, step, lo, hi, Gc) -> bool:
        v = Gc @ step
        return bool(np.all(v <= hi) and np.all(v >= lo))

    def _exact_penalty_qp(self, name: str, soft_rows: int, solver: str, solver_options: dict) -> _BufferedQP:
        """The QP in the inputs with every state row hard but the first ``soft_rows``, each of those
        with a slack after the inputs (weighted as the soft QP's): its rows the rate rows, every
        state row (a soft one's upper side), then the soft rows' lower sides (:meth:`_smaller_qp`
        fills the rest each call)."""
        n_du, n_rate, n = self.n_du, self.n_rate, self.N * len(self.constrained)
        qp = _BufferedQP(name, solver, n_du + soft_rows, n_rate + n + soft_rows, solver_options)
        qp.A[:n_rate, :n_du] = self.D[:n_rate]
        qp.A[n_rate:n_rate + soft_rows, n_du:], qp.A[n_rate + n:, n_du:] = -np.eye(soft_rows), np.eye(soft_rows)
        qp.H[n_du:, n_du:] = 2 * self.slack_weight * np.eye(soft_rows)
        qp.inputs["g"][n_du:], qp.inputs["lbx"][n_du:], qp.inputs["ubx"][n_du:] = self.slack_weight, 0.0, np.inf
        qp.inputs["uba"][n_rate + n:] = np.inf
        return qp

    def _smaller_qp(self, qp: _BufferedQP, state_rows=None, soft_rows: int = 0):
        """``qp`` (the free, the hard or the early QP) given the full QP's Hessian block of the
        inputs, its gradient, input bounds and rate rows, and ``state_rows`` (Gc, lo, hi) as hard
        rows after them but for the first ``soft_rows``: those keep their upper side there and
        their lower side in the rows after all of them, each with its slack after the inputs (the
        slacks' columns, weights and bounds set when ``qp`` was built); solved: (its solution,
        stats), or (None, None) where the solver failed."""
        n_du, n_rate, inputs, full = self.n_du, self.n_rate, qp.inputs, self._full.inputs
        qp.H[:n_du, :n_du] = self.H[:n_du, :n_du]
        inputs["g"][:n_du], inputs["lbx"][:n_du], inputs["ubx"][:n_du] = \
            full["g"][:n_du], full["lbx"][:n_du], full["ubx"][:n_du]
        inputs["lba"][:n_rate], inputs["uba"][:n_rate] = full["lba"][:n_rate], full["uba"][:n_rate]
        if state_rows is not None:
            Gc, lo, hi = state_rows
            end = n_rate + len(Gc)
            qp.A[n_rate:end, :n_du], inputs["lba"][n_rate:end], inputs["uba"][n_rate:end] = Gc, lo, hi
            if soft_rows:       # the soft rows: Gc du - s <= hi above, Gc du + s >= lo in the rows after
                inputs["lba"][n_rate:n_rate + soft_rows] = -np.inf
                qp.A[end:, :n_du], inputs["lba"][end:] = Gc[:soft_rows], lo[:soft_rows]
        try:
            x, stats = qp.solve()
        except RuntimeError:
            return None, None
        if not (stats.get("success", False) and np.all(np.isfinite(x))):
            return None, None
        return x.copy(), stats

    def _solve_free(self, lo, hi, Gc):
        """The step of the QP without state rows where it keeps them all, else (None, None)."""
        step, stats = self._smaller_qp(self._free)
        if step is None or not self._keeps_state_rows(step, lo, hi, Gc):
            self._try_free = False
            return None, None
        return step, stats

    def _solve_hard(self, lo, hi, Gc):
        """The step of the QP with hard state rows where it is the soft QP's, else (None, None)."""
        step, stats, _ = self._exact_penalty_step(self._hard, lo, hi, Gc, 0)
        if step is None:
            self._try_hard = False
        return step, stats

    def _solve_early(self, lo, hi, Gc):
        """The step of the QP with slacks on the first steps' state rows only where it is the
        soft QP's, else (None, None)."""
        step, stats, slacks = self._exact_penalty_step(self._early, lo, hi, Gc, self._n_early)
        if step is None:
            self._try_early = False
        elif not np.any(slacks > SLACK_USED):       # no slack used: the hard QP would have done
            self._try_hard = True
        return step, stats

    def _exact_penalty_step(self, qp, lo, hi, Gc, soft_rows: int):
        """``qp``'s step (the QP with every state row hard but the first ``soft_rows``, which keep
        their slacks) where it solves the soft QP: solved, and no hard row's multiplier above
        ``slack_weight`` (at zero slack the soft QP's KKT conditions then hold with the same
        multipliers: its linear penalty is exact); else None. Returns (step, stats, the slacks).
        Where no hard row is active either (to a solver's rounding), the free QP would have
        done: it is tried next."""
        x, stats = self._smaller_qp(qp, (Gc, lo, hi), soft_rows)
        if x is None:
            return None, None, None
        multipliers = qp.multipliers[self.n_rate + soft_rows:self.n_rate + len(Gc)]
        if not np.all(np.abs(multipliers) <= self.slack_weight):
            return None, None, None
        slacks = x[self.n_du:]
        if not np.any(slacks > SLACK_USED):
            self._try_free = bool(np.all(np.abs(qp.multipliers[self.n_rate:]) <= 1e-9))
        return x[:self.n_du], stats, slacks

    def solve(self, y0, U, reference, u_reference, u_prev, iterations: int, relinearise_above: float = 0.0,
              tolerance: float = 1e-10) -> tuple[np.ndarray, int, str]:
        """Up to ``iterations`` Gauss-Newton QPs from the plan U, each step shortened by the line
        search. Each QP linearises about its own plan, but where the plan has moved no input by
        more than ``relinearise_above`` of its range (u_max - u_min; 1 where an input is
        unbounded) since the last linearisation, whose sensitivities it keeps. Stops early when no
        step lowers the cost or a QP's step (before the line search) moves no input by
        ``tolerance`` of its range or more, on kept sensitivities too: judging such a stop again
        on a fresh linearisation cost the cart-pole a third more time a step and changed none of
        its closed loops. Returns (plan, QPs solved, status): the status of the last QP solved,
        or, when the first fails, why it failed."""
        done, status = 0, "not solved"
        self._sensitivities, linearised_at = None, None
        try:
            for _ in range(iterations):
                linearise = linearised_at is None or \
                    np.max(np.abs(U - linearised_at) / self._input_range) > relinearise_above
                linearised_at = U if linearise else linearised_at
                new, st = self.iterate(y0, U, reference, u_reference, u_prev, linearise=linearise)
                if new is None:
                    if not done:
                        status = str(st.get("return_status", "unknown"))
                    break
                status = str(st.get("return_status", "unknown"))
                done += 1
                converged = np.max(np.abs(new - U) / self._input_range) < tolerance
                new = self.line_search(y0, U, new - U, reference, u_reference, u_prev)
                if new is None:     # no step lowers the cost: the plan is (locally) optimal
                    break
                U = new
                if converged:
                    break
        finally:
            self._sensitivities = None          # kept within one solve only
        return U, done, status
