"""The re-lifted engine without constraints: one compiled Riccati Gauss-Newton step a call.

With ``prediction="relifted"`` and no input, rate or state bounds, no rate weight and one
Gauss-Newton step a call, the step needs no QP: :class:`~koopoc.mpc.rti.ReliftedRiccati` computes
it by a Riccati recursion, rollout and Jacobians included, in one compiled CasADi call, from the
previous plan shifted by one step, and takes it whole.
"""
from __future__ import annotations

import time

import numpy as np

from ..base import shift_one_step
from ..rti import ReliftedRiccati
from .common import Engine


def why_not_riccati(options) -> str:
    """Why the Riccati step does not solve the problem of ``options`` ('' when it does).

    Parameters
    ----------
    options : MPCOptions
        The checked settings.

    Returns
    -------
    str
        The settings in the way, comma-separated.
    """
    o = options
    reasons = [why for why, bad in (
        ("prediction other than 'relifted'", o.prediction != "relifted"),
        ("input bounds", np.isfinite(o.u_min).any() or np.isfinite(o.u_max).any()),
        ("input rate bounds", o.du_max is not None), ("state bounds", o.constrained.size > 0),
        ("an input rate weight", o.R_delta is not None),
        ("more than one QP a step", o.sqp_iterations != 1)) if bad]
    return ", ".join(reasons)


class RiccatiMPC(Engine):
    """The unconstrained re-lifted problem, one Riccati step a call.

    Parameters
    ----------
    model : LiftedModel
        Linear or bilinear, with ``lift_function`` and ``decode_function``.
    options : MPCOptions
        Settings for which :func:`why_not_riccati` is ''.

    Attributes
    ----------
    rti : ReliftedRiccati
        The compiled step (``rti.compiled`` says whether it runs as C).
    """

    gauss_newton = "riccati"

    def __init__(self, model, options):
        super().__init__(model, options)
        o = options
        self.rti = ReliftedRiccati(model, o.horizon, o.tracking_weights(), o.R, self.angles, jit=o.jit)
        # the QP this step stands for: the inputs, no rows (it applies only without bounds)
        self.qp_size = {"variables": o.horizon * self.nu, "constraints": 0}

    def opti_start(self, x, ref, u_ref) -> np.ndarray:
        # the plan the step starts from: the previous one shifted, else the input reference (this engine
        # has no input bounds: why_not_riccati refuses them)
        return u_ref.copy() if self.plan is None else shift_one_step(self.plan)

    def step(self, x, ref, u_ref, offset=None) -> np.ndarray:
        # one Riccati step from the shifted plan, the input to apply (the arguments checked by the caller;
        # ``offset`` is not taken by this engine)
        start = time.perf_counter()
        target = self.tracked_reference(x, ref)[1:]
        U, _ = self.rti.step(x, self.opti_start(x, ref, u_ref), target, u_ref)
        ok = bool(np.all(np.isfinite(U)))
        return self.applied(U if ok else None, time.perf_counter() - start, 1, "riccati" if ok else "non-finite plan",
                            "Riccati step")
