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

The warm start. Replaying the previous plan's inputs from the state actually reached diverges from
that plan wherever the model is unstable (a pendulum near upright, a swing that must arrive with the
right energy): a small model error moves the start into another, much worse, local solution, where
a few Gauss-Newton steps stay. So the shifted plan is *tracked* instead: u_t = U_t + K_t (y_t - Y_t),
with K_t the time-varying LQR gains of the last QP's linearisation (the same Jacobians and weights),
clipped to the input and rate bounds; the start is whichever of that and the plain shifted plan has
the lower nonlinear cost. On the cart-pole's own equations with the pole 5 % heavy, one QP a step
at N = 30, the plain shifted plan fails all six cases and the tracked one passes all six; at
N = 60 with the pole 1 % heavy, 0 and 6 (``benchmarks/sqp_true_model.py --mass-error 0.05
[--horizon 60] [--warm-start shifted]``).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .base import shift_one_step, wrap_angle


class SequentialQP:
    """The condensed Gauss-Newton QP of a bilinear lifted model, rebuilt about each plan.

    ``dynamics`` is how it predicts (``prediction.py``: in the lifted space, or re-lifted each
    step, where y is x itself); ``output`` (n_z, k) maps y to what the cost tracks (C for ``cost="state"``, I for
    ``"lifted"``); ``weights`` are the (N, n_z, n_z) stage weights on it; ``angles`` are the
    output components whose errors are wrapped to (-pi, pi] at every predicted step, as NMPC does
    (the linear QP can only move the reference branch; here the residual is nonlinear anyway, and
    the wrap lets the prediction reach the target from either side); ``constrained`` rows of C
    carry state bounds. Everything else is in physical units, as in :class:`KoopmanMPC`.
    """

    def __init__(self, dynamics, horizon: int, output: np.ndarray, weights: np.ndarray, angles, R: np.ndarray,
                 R_delta, u_min, u_max, du_max, constrained, x_min, x_max, soft: bool, slack_weight: float,
                 solver: str, solver_options: dict):
        self.dynamics, self.N, self.nu, self.k = dynamics, horizon, dynamics.nu, dynamics.k
        self.output, self.weights, self.angles, self.R, self.R_delta = output, weights, list(angles), R, R_delta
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
        self.qp = ca.conic("koopman_sqp_qp", solver, {"h": ca.Sparsity.dense(nv, nv),
                                                       "a": ca.Sparsity.dense(self.n_con, nv)},
                           dict(error_on_fail=False, **solver_options))
        self.H = np.zeros((nv, nv))
        self.linearisation = []             # (A_t, B_t) about the plan the last QP started from
        self._last_rollout = None           # (y0, U, Y): a step asks for the same rollout up to three times
        self.Acon = np.zeros((self.n_con, nv))
        if self.n_s:
            self.H[self.n_du:, self.n_du:] = 2 * slack_weight * np.eye(self.n_s)
        if n_rate:
            self.Acon[:n_rate, :self.n_du] = self.D

    def predict(self, y0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """The rollout Y (N + 1, k) along the plan U (N, nu); non-finite where it overflows. The
        last one is kept: the warm start's cost, the QP about that start and the line search's
        base cost, and the plan's states after the accepted step, each roll out a plan just rolled
        out."""
        last = self._last_rollout
        if last is not None and np.array_equal(last[0], y0) and np.array_equal(last[1], U):
            return last[2]
        with np.errstate(over="ignore", invalid="ignore"):
            Y = self.dynamics.rollout(y0, U)
        self._last_rollout = (np.array(y0, dtype=float), np.array(U, dtype=float), Y)
        return Y

    def sensitivities(self, Y: np.ndarray, U: np.ndarray) -> np.ndarray:
        """M (N, k, N nu): M[t] = d y_{t+1} / d U along the rollout Y (forward in time, zero for
        inputs after t)."""
        N, nu = self.N, self.nu
        M = np.zeros((N, self.k, N * nu))
        with np.errstate(over="ignore", invalid="ignore"):
            self.linearisation = self.dynamics.jacobians_along(Y, U)
            for t, (A_t, B_t) in enumerate(self.linearisation):
                if t:
                    M[t, :, : t * nu] = A_t @ M[t - 1, :, : t * nu]
                M[t, :, t * nu:(t + 1) * nu] = B_t
        return M

    def feedback_gains(self) -> list[np.ndarray]:
        """K_t (nu, k), t = 0..N-1: the time-varying LQR of the last linearisation, with the QP's
        output weights on y_{t+1} and R on u_t (the rate terms left out: it only steers a warm start)."""
        K = [np.zeros((self.nu, self.k))] * self.N
        P = self.output.T @ self.weights[-1] @ self.output
        for t in reversed(range(self.N)):
            A_t, B_t = self.linearisation[t]
            # least squares, not solve: R + B' P B is singular where R is only semi-definite
            K[t] = -np.linalg.lstsq(self.R + B_t.T @ P @ B_t, B_t.T @ P @ A_t, rcond=None)[0]
            P = A_t.T @ P @ (A_t + B_t @ K[t])
            if t:
                P = 0.5 * (P + P.T) + self.output.T @ self.weights[t - 1] @ self.output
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
            if not all(np.all(np.isfinite(K)) for K in gains):
                return shifted
            gains, targets = gains[1:] + gains[-1:], plan_states[1:]
            tracked, y, u_last = np.empty_like(shifted), np.asarray(y0, float), np.asarray(u_prev, float)
            for t in range(self.N):
                lo, hi = self.u_min, self.u_max
                if self.du_max is not None:
                    lo, hi = np.maximum(lo, u_last - self.du_max), np.minimum(hi, u_last + self.du_max)
                tracked[t] = u_last = np.clip(shifted[t] + gains[t] @ (y - targets[t]), lo, hi)
                y = self.dynamics.step(y, tracked[t])
        if not np.all(np.isfinite(tracked)):
            return shifted
        cost = lambda U: self.cost(y0, U, reference, u_reference, u_prev)
        return tracked if cost(tracked) <= cost(shifted) else shifted

    def tracking_error(self, Y: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """output y_t - r_t for t = 1..N, angle components wrapped."""
        e = Y[1:] @ self.output.T - reference
        if self.angles:
            e[:, self.angles] = wrap_angle(e[:, self.angles])
        return e

    def cost(self, y0, U, reference, u_reference, u_prev) -> float:
        """The nonlinear cost of plan U, the one each QP models: tracking, input and rate terms,
        and the soft state-constraint penalty on the violations (inf when the rollout overflows)."""
        Y = self.predict(y0, U)
        if not np.all(np.isfinite(Y)):
            return np.inf
        e, du = self.tracking_error(Y, reference), U - u_reference
        J = np.einsum("tz,tzw,tw->", e, self.weights, e) + np.einsum("ti,ij,tj->", du, self.R, du)
        if self.R_delta is not None:
            rate = np.diff(np.vstack([u_prev, U]), axis=0)
            J += np.einsum("ti,ij,tj->", rate, self.R_delta, rate)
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
            trial = U + alpha * step
            if self.cost(y0, trial, reference, u_reference, u_prev) < base or not np.isfinite(base):
                return trial
            alpha /= 2
        return None

    def iterate(self, y0, U, reference, u_reference, u_prev) -> tuple[np.ndarray | None, dict]:
        """One Gauss-Newton QP about the plan U; returns (U + its step, solver stats), or None
        for the plan when the QP failed."""
        N, nu, n_du = self.N, self.nu, self.n_du
        Y = self.predict(y0, U)
        M = self.sensitivities(Y, U) if np.all(np.isfinite(Y)) else Y
        if not (np.all(np.isfinite(Y)) and np.all(np.isfinite(M))):     # the model blew up along the plan
            return None, {"success": False, "return_status": "non-finite prediction along the plan"}
        G = np.einsum("zk,tkv->tzv", self.output, M)                  # (N, n_z, N nu)
        WG = np.einsum("tzw,twv->tzv", self.weights, G)
        e = self.tracking_error(Y, reference)
        u = U.ravel()
        du_ref = u - u_reference.ravel()
        H, g = self.H, np.zeros(self.H.shape[0])
        H[:n_du, :n_du] = 2 * (np.einsum("tzv,tzw->vw", G, WG) + np.kron(np.eye(N), self.R))
        g[:n_du] = 2 * (np.einsum("tzv,tz->v", WG, e) + (du_ref.reshape(N, nu) @ self.R).ravel())
        rate = self.D @ u
        rate[:nu] -= u_prev
        if self.R_delta is not None:
            Rd = np.kron(np.eye(N), self.R_delta)
            H[:n_du, :n_du] += 2 * self.D.T @ Rd @ self.D
            g[:n_du] += 2 * self.D.T @ Rd @ rate
        if self.n_s:
            g[n_du:] = self.slack_weight
        lba, uba = np.full(self.n_con, -np.inf), np.full(self.n_con, np.inf)
        if self.n_rate:
            lba[:self.n_rate], uba[:self.n_rate] = -np.tile(self.du_max, N) - rate, np.tile(self.du_max, N) - rate
        if len(self.constrained):
            Xc = Y[1:] @ self.C_con.T                                    # (N, nc)
            Gc = np.einsum("ck,tkv->tcv", self.C_con, M).reshape(-1, n_du)
            lo, hi = (np.tile(b, N) - Xc.ravel() for b in (self.x_lo, self.x_hi))
            r0, n = self.n_rate, Gc.shape[0]
            if self.soft:
                S = np.eye(n)
                self.Acon[r0:r0 + n, :n_du], self.Acon[r0:r0 + n, n_du:] = Gc, -S
                self.Acon[r0 + n:, :n_du], self.Acon[r0 + n:, n_du:] = Gc, S
                uba[r0:r0 + n], lba[r0 + n:] = hi, lo
            else:
                self.Acon[r0:, :n_du] = Gc
                lba[r0:], uba[r0:] = lo, hi
        lbx = np.concatenate([np.tile(self.u_min, N) - u, np.zeros(self.n_s)])
        ubx = np.concatenate([np.tile(self.u_max, N) - u, np.full(self.n_s, np.inf)])
        try:
            sol = self.qp(h=H, g=g, a=self.Acon, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        except RuntimeError as exc:     # an ill-posed QP is a failed solve, as on the linear path
            return None, {"success": False, "return_status": str(exc).strip().splitlines()[-1]}
        stats = self.qp.stats()
        step = np.asarray(sol["x"]).ravel()[:n_du]
        if not stats.get("success", False) or not np.all(np.isfinite(step)):
            return None, stats
        return U + step.reshape(N, nu), stats

    def solve(self, y0, U, reference, u_reference, u_prev, iterations: int) -> tuple[np.ndarray, int, str]:
        """Up to ``iterations`` Gauss-Newton QPs from the plan U, each step shortened by the line
        search; stops early when no step lowers the cost or the plan moves less than 1e-10.
        Returns (plan, QPs solved, status): the status of the last QP solved, or, when the first
        fails, why it failed."""
        done, status = 0, "not solved"
        for _ in range(iterations):
            new, st = self.iterate(y0, U, reference, u_reference, u_prev)
            if new is None:
                if not done:
                    status = str(st.get("return_status", "unknown"))
                break
            status = str(st.get("return_status", "unknown"))
            done += 1
            new = self.line_search(y0, U, new - U, reference, u_reference, u_prev)
            if new is None:     # no step lowers the cost: the plan is (locally) optimal
                break
            converged = np.max(np.abs(new - U)) < 1e-10
            U = new
            if converged:
                break
        return U, done, status
