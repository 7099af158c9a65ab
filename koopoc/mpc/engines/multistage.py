"""The linear engine with the lifted states kept: the structured QP, solved by HPIPM.

Where the condensed Hessian is ill-conditioned (an unstable model over a long horizon; see
``koopoc.mpc.structured``) the dynamics stay equality constraints, one stage at a time, and each
step solves the multistage QP of :class:`~koopoc.mpc.structured.StructuredQP`.
"""
from __future__ import annotations

import time

import numpy as np

from ..structured import StructuredQP
from .common import Engine


class StructuredMPC(Engine):
    """The structured QP of a linear lifted model, compiled once, solved by HPIPM each step.

    Parameters
    ----------
    model : LiftedModel
        Linear (no N), predicted in the lifted space.
    options : MPCOptions
        The checked settings.
    hessian_condition : float, optional
        The condensed Hessian's condition number where it was computed (``qp_form="auto"``
        chose this form on it).

    Attributes
    ----------
    qp : StructuredQP
        The compiled QP.
    z : ndarray
        The next call's starting point: the last solution shifted by one step.
    """

    qp_form = "structured"

    def __init__(self, model, options, hessian_condition: float | None = None):
        super().__init__(model, options)
        o = options
        self.hessian_condition = hessian_condition
        self.qp = StructuredQP(model, o.horizon, Q=o.Q, R=o.R, Q_terminal=o.Q_terminal, R_delta=o.R_delta,
                               Q_lifted=o.Q_lifted, cost=o.cost, u_min=o.u_min, u_max=o.u_max, du_max=o.du_max,
                               constrained=o.constrained, x_min=o.x_min, x_max=o.x_max, soft=o.soft, slack=o.slack,
                               slack_weight=o.slack_weight, block_of=o.block_of)
        self.n_z, self.qp_size = self.qp.n_z, self.qp.qp_size
        self.z = np.zeros(self.n_z)

    def reset(self, u_previous: np.ndarray) -> None:
        # Forget the plan and the warm start; ``u_previous`` becomes the input in force
        super().reset(u_previous)
        self.z = np.zeros(self.n_z)

    def step(self, x, ref, u_ref, offset) -> np.ndarray:
        # the input to apply (the arguments checked by the caller)
        start = time.perf_counter()
        z, st = self.qp.solve(x, ref, u_ref, self.u_prev, self.z, offset)
        elapsed = time.perf_counter() - start
        plan = None
        if st.get("success", False) and np.all(np.isfinite(z)):
            plan, self.z = self.qp.plan(z), self.qp.shifted(z)
        return self.applied(plan, elapsed, int(st.get("iter_count", -1)), str(st.get("return_status", "unknown")), "QP")
