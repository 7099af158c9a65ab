"""A forced Van der Pol oscillator: x1dot = 2 x2, x2dot = -0.8 x1 + 2 x2 - 10 x1^2 x2 + u."""
from __future__ import annotations

import casadi as ca

from ..plant import Plant


class VanDerPol(Plant):
    """Van der Pol oscillator with an additive input on the second state (a stable limit cycle).

    Parameters
    ----------
    dt : float, default 0.01
        Sampling time in seconds.
    u_min, u_max : array_like or float, optional
        Input bounds (default unbounded).
    **kwargs
        More options of :class:`koopoc.Plant` (``integrator``, ``substeps``, ...).

    Examples
    --------
    >>> import koopoc as kp
    >>> kp.plants.VanDerPol(dt=0.01).nx
    2
    """

    def __init__(self, dt: float = 0.01, *, u_min=None, u_max=None, **kwargs):
        x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
        xdot = ca.vertcat(2 * x[1], -0.8 * x[0] + 2 * x[1] - 10 * x[0] ** 2 * x[1] + u[0])
        super().__init__(xdot, dt, x=x, u=u, state_names=("x1", "x2"), input_names=("u",),
                         u_min=u_min, u_max=u_max, name="vanderpol", **kwargs)
