"""The nonlinear engine: a short sequence of condensed Gauss-Newton QPs a step.

On a bilinear model (y+ = A y + B u + sum_i u_i N_i y), or one re-lifted at every predicted step
(``prediction="relifted"``), the predicted states are no longer affine in the inputs; each QP is
condensed about the current plan (:class:`~koopoc.mpc.sqp.SequentialQP`, where the method and the
warm start are described). The first QP of a step starts from the previous plan shifted by one
step and tracked from the new state (``warm_start="tracked"``), or replayed as it is.
"""
from __future__ import annotations

import time

import numpy as np

from ..base import quiet_c_stdout, shift_one_step
from ..prediction import LiftedPrediction, relifted_prediction
from ..sqp import SequentialQP
from .common import Engine


class SequentialMPC(Engine):
    """The sequence of condensed QPs on a bilinear or re-lifted model.

    Parameters
    ----------
    model : LiftedModel
        Bilinear, or any model with ``options.prediction == "relifted"``.
    options : MPCOptions
        The checked settings.

    Attributes
    ----------
    sqp : SequentialQP
        The Gauss-Newton QP, rebuilt about each plan.
    plan_states : ndarray (N + 1, k) or None
        The states predicted along ``plan`` (kept for the tracked warm start).
    """

    gauss_newton = "qp"

    def __init__(self, model, options):
        super().__init__(model, options)
        o, N = options, options.horizon
        dynamics = relifted_prediction(model, N) if o.prediction == "relifted" else LiftedPrediction(model)
        if o.cost == "state":
            output, weights, angles = dynamics.C, o.tracking_weights(), self.angles
        else:
            output, weights, angles = np.eye(model.k), o.tracking_weights(o.Q_lifted, o.Q_lifted), ()
        with quiet_c_stdout():
            self.sqp = SequentialQP(dynamics, N, output, weights, angles, o.R, o.R_delta, o.u_min, o.u_max, o.du_max,
                                    o.constrained, o.x_min, o.x_max, o.soft, o.slack_weight, o.solver,
                                    dict(o.solver_options))
        self.qp_size = {"variables": self.sqp.H.shape[0], "constraints": self.sqp.n_con}
        self.plan_states = None

    def reset(self, u_previous: np.ndarray) -> None:
        # Forget the plan and its states; ``u_previous`` becomes the input in force
        super().reset(u_previous)
        self.plan_states = None

    def target(self, x, ref) -> np.ndarray:
        """What the QPs' cost tracks at steps 1..N: the reference near x, or its lift.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            The state.
        ref : ndarray, shape (N + 1, nx)
            The reference rows.

        Returns
        -------
        ndarray, shape (N, nx) or (N, k)
        """
        ref_near = self.tracked_reference(x, ref)[1:]
        return ref_near if self.options.cost == "state" else self.model.lift(ref_near)

    def initial_plan(self, y0, target, u_ref) -> np.ndarray:
        """Where a step's first QP starts: the previous plan, shifted and tracked from y0
        (``warm_start``), or the input reference clipped to the bounds.

        Parameters
        ----------
        y0 : ndarray
            The lifted state now (x itself when re-lifted).
        target : ndarray
            :meth:`target`'s rows.
        u_ref : ndarray, shape (N, nu)
            The input reference.

        Returns
        -------
        ndarray, shape (N, nu)
        """
        if self.plan is None:
            return np.clip(u_ref, self.options.u_min, self.options.u_max)
        if self.options.warm_start == "shifted" or self.plan_states is None:
            return shift_one_step(self.plan)
        return self.sqp.warm_start(y0, self.plan, self.plan_states, target, u_ref, self.u_prev)

    def opti_start(self, x, ref, u_ref) -> np.ndarray:
        # The plan the SQP would start from (:meth:`initial_plan`)
        return self.initial_plan(self.sqp.dynamics.lift(x), self.target(x, ref), u_ref)

    def step(self, x, ref, u_ref, offset=None) -> np.ndarray:
        # ``sqp_iterations`` QPs at most, the input to apply (the arguments checked by the caller; ``offset``
        # is not taken by this engine)
        start = time.perf_counter()
        target = self.target(x, ref)
        y0 = self.sqp.dynamics.lift(x)
        U = self.initial_plan(y0, target, u_ref)
        o = self.options
        U, done, status = self.sqp.solve(y0, U, target, u_ref, self.u_prev, o.sqp_iterations, o.sqp_relinearise_above,
                                         o.sqp_tolerance)
        ok = done > 0
        self.plan_states = self.sqp.predict(y0, U) if ok and self.options.warm_start == "tracked" else None
        return self.applied(U if ok else None, time.perf_counter() - start, done, status, "(bilinear) QP")
