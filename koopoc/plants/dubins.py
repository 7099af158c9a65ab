"""The 4D extended Dubins car (thesis eqs. 3.2-3.5)."""
from __future__ import annotations

import casadi as ca

from ..plant import Plant


class DubinsCar(Plant):
    """State (x, y, theta, v), input (omega, a): xdot = v cos(theta), ydot = v sin(theta),
    thetadot = omega, vdot = a.

    Inputs are unbounded unless ``u_min``/``u_max`` are given; theta is flagged as an angle.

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
    >>> car = kp.plants.DubinsCar(dt=0.01)
    >>> round(float(car.step([0, 0, 0, 1.0], [0, 0])[0]), 6)
    0.01
    """

    def __init__(self, dt: float = 0.01, *, u_min=None, u_max=None, **kwargs):
        x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
        theta, v = x[2], x[3]
        xdot = ca.vertcat(v * ca.cos(theta), v * ca.sin(theta), u[0], u[1])
        super().__init__(xdot, dt, x=x, u=u, state_names=("x", "y", "theta", "v"),
                         input_names=("omega", "a"), state_units=("m", "m", "rad", "m/s"),
                         input_units=("rad/s", "m/s^2"), u_min=u_min, u_max=u_max,
                         angles=("theta",), name="dubins", **kwargs)
