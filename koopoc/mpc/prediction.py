"""How Koopman MPC's sequence of QPs predicts with a lifted model: in the lifted space, or
re-lifted at every step.

``"lifted"``: y_0 = lift(x), y+ = A y + B u + sum_i u_i N_i y, and x = C y read out (the
Koopman predictor; linear in y, bilinear in (y, u)). ``"relifted"``: the state predicted at each
step is read out and lifted again, x+ = decode(A lift(x) + B u + sum_i u_i N_i lift(x)): a
nonlinear model on x, which keeps the lift on the states it was trained on, so its error grows
far more slowly over a horizon (on the cart-pole's held-out swing-ups the pole's angle is 0.05-0.12
rad off after 30 steps re-lifted, 1.2 after 60 in the lifted space). Both give the SQP the same
things: a lift of the measured state, one step, the rollout along a plan and the Jacobians
along it.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

PREDICTIONS = ("lifted", "relifted")


class LiftedPrediction:
    """Predict in the lifted space of ``model`` (a LiftedModel): state y, read-out C."""

    def __init__(self, model):
        self.model, self.k, self.nu, self.C = model, model.k, model.nu, model.C

    def lift(self, x) -> np.ndarray:
        return self.model.lift(x)

    def step(self, y, u) -> np.ndarray:
        return self.model.advance(np.asarray(y)[None], np.asarray(u)[None])[0]

    def rollout(self, y0, U) -> np.ndarray:
        """(N + 1, k): y0 and the states along the plan U (N, nu)."""
        Y = np.empty((len(U) + 1, self.k))
        Y[0] = y0
        for t, u in enumerate(U):
            Y[t + 1] = self.step(Y[t], u)
        return Y

    def jacobians_along(self, Y, U) -> list[tuple[np.ndarray, np.ndarray]]:
        """(d y_{t+1} / d y_t, d y_{t+1} / d u_t) for t = 0..N-1 along the rollout Y of plan U."""
        return [self.model.jacobians(y, u) for y, u in zip(Y, U)]


def relifted_prediction(model, horizon: int):
    """The re-lifted prediction of ``model``: in numpy where the model carries its lift as a
    network with the state in its rows (a Deep Koopman lift: :class:`NetworkReliftedPrediction`),
    else compiled from its CasADi lift and decode (:class:`ReliftedPrediction`). Both give the
    same numbers (tests/test_bilinear.py)."""
    network = getattr(model, "lift_network", None)
    if network is not None and network.include_state and model.C is not None:
        return NetworkReliftedPrediction(model)
    return ReliftedPrediction(model, horizon)


class ReliftedPrediction:
    """Predict on x, re-lifting ``model`` at every step, compiled once for plans of ``horizon``
    steps (the rollout is one ``mapaccum`` call, the Jacobians one ``map`` call)."""

    def __init__(self, model, horizon: int):
        nx, nu = model.nx, model.nu
        x, u = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
        y = model.lift_function(x)
        y_next = ca.mtimes(ca.DM(model.A), y) + ca.mtimes(ca.DM(model.B), u)
        for i in range(nu if model.N is not None else 0):
            y_next = y_next + u[i] * ca.mtimes(ca.DM(model.N[i]), y)
        x_next = model.decode_function(y_next)
        step = ca.Function("relifted_step", [x, u], [x_next])
        jacobians = ca.Function("relifted_jacobians", [x, u], [ca.jacobian(x_next, x), ca.jacobian(x_next, u)])
        try:    # an SX graph evaluates several times faster; a lift with MX-only operations stays MX
            step, jacobians = step.expand(), jacobians.expand()
        except RuntimeError:
            pass
        self._step, self._rollout = step, step.mapaccum(int(horizon))
        self._jacobians = jacobians.map(int(horizon))
        self.k, self.nu, self.C = nx, nu, np.eye(nx)

    def lift(self, x) -> np.ndarray:
        return np.asarray(x, dtype=float)

    def step(self, x, u) -> np.ndarray:
        return np.asarray(self._step(x, u)).ravel()

    def rollout(self, x0, U) -> np.ndarray:
        X = np.asarray(self._rollout(x0, np.asarray(U).T)).T
        return np.vstack([np.asarray(x0, dtype=float)[None], X])

    def jacobians_along(self, X, U) -> list[tuple[np.ndarray, np.ndarray]]:
        A, B = (np.asarray(J) for J in self._jacobians(np.asarray(X[:-1]).T, np.asarray(U).T))
        k, nu = self.k, self.nu
        return [(A[:, t * k:(t + 1) * k], B[:, t * nu:(t + 1) * nu]) for t in range(len(U))]


class NetworkReliftedPrediction:
    """Predict on x, re-lifting at every step through ``model.lift_network`` (numpy), for a
    state-inclusive lift read out linearly, x = C y: then x+ = C (A + sum_i u_i N_i) lift(x) +
    C B u, and its Jacobians come from the network's, all steps of a plan in one batch."""

    def __init__(self, model):
        self.network, nx, C = model.lift_network, model.nx, model.C
        self.CA, self.CB = C @ model.A, C @ model.B
        self.CN = np.zeros((model.nu, nx, model.k)) if model.N is None else np.einsum("xk,ikl->ixl", C, model.N)
        self._stacked = np.vstack([self.CA, *self.CN])   # one product gives C A y and every C N_i y
        self.k, self.nu, self.C = nx, model.nu, np.eye(nx)

    def lift(self, x) -> np.ndarray:
        return np.asarray(x, dtype=float)

    def step(self, x, u) -> np.ndarray:
        z = (self._stacked @ self.network.lift_one(np.asarray(x, dtype=float))).reshape(self.nu + 1, self.k)
        u = np.asarray(u, dtype=float)
        return z[0] + self.CB @ u + u @ z[1:]

    def rollout(self, x0, U) -> np.ndarray:
        U = np.asarray(U, dtype=float)
        X = np.empty((len(U) + 1, self.k))
        X[0] = x0
        for t in range(len(U)):
            X[t + 1] = self.step(X[t], U[t])
        return X

    def jacobians_along(self, X, U) -> list[tuple[np.ndarray, np.ndarray]]:
        U = np.asarray(U, dtype=float)
        Y, J = self.network.jacobian(np.asarray(X[:-1], dtype=float))
        M = self.CA[None] + np.einsum("ni,ixl->nxl", U, self.CN)
        A = M @ J
        B = self.CB[None] + np.einsum("ixl,nl->nxi", self.CN, Y)
        return list(zip(A, B))
