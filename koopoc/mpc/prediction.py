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

Speed. A step of Koopman MPC on a re-lifted model asks for 2-6 rollouts of the horizon and one
batch of Jacobians a QP. On a network lift (:class:`NetworkReliftedPrediction`) they run in the C
kernel of :mod:`koopoc.mpc.kernel`, compiled once a process with the system's C compiler (``cc``/``gcc``, or ``$CC``), on
the network with the read-out folded into its last layer and its block-diagonal layers (a
stacked ensemble) multiplied block by block; the same library holds the sequence of QPs' small
dense algebra (condensing, the warm start's Riccati recursion, the nonlinear cost). Where no
compiler builds it (or ``KOOPOC_COMPILE=0``), the reason is logged and counted
(``COMPILE_FALLBACKS``) and the same computation runs without it: the folded network in numpy
on buffers allocated once (:mod:`koopoc.mpc.fallback`), the small algebra in CasADi Functions
evaluated in place (:mod:`koopoc.mpc.casadi_algebra`; the sequence of QPs says which it took:
``SequentialQP.algebra``). Both give the
reference's numbers to rounding (tests/test_relifted_speed.py). On the shipped cart-pole
controller's swing-up the fallback's median step is 1.8 times the kernel's in the same run (the
former numpy fallback's 3.3 times on one BLAS thread; on two, on a loaded machine, it took
113-230 ms a step).
Figures: ``benchmarks/relifted_fallback.py``, ``benchmarks/cartpole_relifted.py --path compiled
numpy casadi``.
"""
from __future__ import annotations

import collections
import logging

import casadi as ca
import numpy as np

from ..errors import ArgumentError, KoopocError
from ..koopman.network import ReadOutLift
from .fallback import NumpyKernel
from .kernel import Kernel, kernel_library

log = logging.getLogger(__name__)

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


def relifted_prediction(model, horizon: int, compiled="auto"):
    """The re-lifted prediction of ``model``: through its network where the model carries its
    lift as one with the state in its rows (a Deep Koopman lift, or an average of them:
    :class:`NetworkReliftedPrediction`, in C or numpy as ``compiled`` says), else compiled from
    its CasADi lift and decode (:class:`ReliftedPrediction`). All give the same numbers to
    rounding (tests/test_bilinear.py, tests/test_relifted_speed.py)."""
    network = getattr(model, "lift_network", None)
    if network is not None and network.include_state and model.C is not None:
        return NetworkReliftedPrediction(model, compiled=compiled)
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
    """Predict on x, re-lifting at every step through ``model.lift_network``, for a
    state-inclusive lift read out linearly, x = C y: then x+ = z_0 + C B u + sum_i u_i z_i with
    z = S lift(x), S = [C A; C N_1; ...], and S is folded into the network
    (:class:`koopoc.koopman.network.ReadOutLift`): only (1 + nu) nx rows leave its last layer.

    Rollouts, the tracked rollout of the warm start and the Jacobians run in a small C kernel
    compiled once a process (``compiled``, :mod:`koopoc.mpc.kernel`), else
    in numpy (:class:`koopoc.mpc.fallback.NumpyKernel`: the rollout one state at a time, the
    Jacobians all steps of a plan in one batch).

    Parameters
    ----------
    model : LiftedModel
        With a state-inclusive ``lift_network`` and a read-out C.
    compiled : {"auto", True, False}
        The C kernel where it builds ("auto": else numpy, the reason logged and counted in
        ``COMPILE_FALLBACKS``), required (True: a KoopocError where it does not build), or numpy
        (False). ``self.compiled`` says which runs: ``self.kernel`` is the C kernel, else None and
        ``self.fallback`` the numpy one.
    """

    def __init__(self, model, compiled="auto"):
        if compiled not in ("auto", True, False):
            raise ArgumentError(f"compiled: expected 'auto', True or False, got {compiled!r}")
        network, nx, nu, C = model.lift_network, model.nx, model.nu, model.C
        N = np.zeros((nu, model.k, model.k)) if model.N is None else model.N
        self.readout = ReadOutLift(network, np.vstack([C @ model.A, *(C @ n for n in N)]))
        self.CB = C @ model.B
        self.k, self.nu, self.C = nx, nu, np.eye(nx)
        self.kernel, self.compiled, self.fallback = None, False, None
        if compiled is not False:
            library, reason = kernel_library()
            if library is None and compiled is True:
                raise KoopocError(f"compiled: the re-lifted kernel did not build ({reason})")
            if library is None:
                COMPILE_FALLBACKS[reason] += 1      # every prediction built; the warning once a reason
                (log.warning if COMPILE_FALLBACKS[reason] == 1 else log.debug)(
                    "re-lifted prediction in numpy, the QPs' small algebra in CasADi (koopoc.mpc.fallback, "
                    "koopoc.mpc.casadi_algebra): the C kernel is not available (%s)", reason)
            else:
                self.kernel, self.compiled = Kernel(library, self.readout, self.CB), True
        if self.kernel is None:
            self.fallback = NumpyKernel(self.readout, self.CB)

    def lift(self, x) -> np.ndarray:
        return np.asarray(x, dtype=float)

    def _route(self):
        """The C kernel, else the numpy one: the same calls."""
        return self.kernel if self.kernel is not None else self.fallback

    def step(self, x, u) -> np.ndarray:
        x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        return self._route().rollout(x, u[None])[1]

    def rollout(self, x0, U) -> np.ndarray:
        return self._route().rollout(np.asarray(x0, dtype=float), np.asarray(U, dtype=float))

    def tracked_rollout(self, x0, U, gains, targets, u_min, u_max, du_max, u_prev) -> tuple[np.ndarray, np.ndarray]:
        """The plan U (N, nu) tracked from x0 by u_t = clip(U_t + K_t (x_t - targets_t)) with
        ``gains`` K (N, nu, k), within the input bounds and, where ``du_max`` is given, the rate
        limit from ``u_prev``: (the inputs applied (N, nu), the states (N + 1, k)). The reference
        is :func:`tracked_rollout`, which this equals to rounding."""
        return self._route().tracked(np.asarray(x0, dtype=float), U, gains, targets, u_min, u_max, du_max, u_prev)

    def jacobians_along(self, X, U) -> list[tuple[np.ndarray, np.ndarray]]:
        return list(zip(*self.jacobian_arrays(X, U)))

    def jacobian_arrays(self, X, U) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`jacobians_along` as two arrays, A (N, k, k) and B (N, k, nu)."""
        return self._route().jacobians(np.asarray(X, dtype=float), np.asarray(U, dtype=float))


def tracked_rollout(step, x0, U, gains, targets, u_min, u_max, du_max, u_prev) -> tuple[np.ndarray, np.ndarray]:
    """The plan U tracked from x0 through ``step(x, u) -> x+`` (see
    :meth:`NetworkReliftedPrediction.tracked_rollout`): (inputs applied, states)."""
    tracked, X = np.empty_like(U, dtype=float), np.empty((len(U) + 1, len(x0)))
    X[0], u_last = x0, np.asarray(u_prev, dtype=float)
    for t in range(len(U)):
        lo, hi = u_min, u_max
        if du_max is not None:
            lo, hi = np.maximum(lo, u_last - du_max), np.minimum(hi, u_last + du_max)
        tracked[t] = u_last = np.clip(U[t] + gains[t] @ (X[t] - targets[t]), lo, hi)
        X[t + 1] = step(X[t], tracked[t])
    return tracked, X


COMPILE_FALLBACKS: collections.Counter = collections.Counter()
"""Why the re-lifted prediction fell back to :mod:`koopoc.mpc.fallback`, and how often (one count
a prediction built)."""
