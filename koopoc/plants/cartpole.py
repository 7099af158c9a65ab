"""The cart-pole of the thesis, eq. 3.18.

State (x, xdot, theta, thetadot) with theta = 0 hanging down and theta = pi upright; input the
horizontal force F on the cart. The mass-matrix form (3.18) is solved in closed form:

    [M + m        m l cos th] [vdot    ]   [-d v + m l w^2 sin th + F]
    [m l cos th   I + m l^2 ] [thetaddot] = [-m g l sin th           ]

Eq. 3.16 of the thesis carries a sign typo on the centripetal term and eq. 3.19 mixes M and m;
(3.18) is the form that follows from the Lagrangian with the pole's centre of mass at
(x + l sin th, -l cos th), and is the one used here.
"""
from __future__ import annotations

import math

import casadi as ca

from ..plant import Plant


class CartPole(Plant):
    """Cart-pole with viscous cart friction ``d``; defaults are the thesis's parameters.

    ``f_max`` bounds ``|F|`` and ``x_max`` bounds ``|x|`` (None for unbounded).

    Parameters
    ----------
    dt : float, default 0.05
        Sampling time in seconds.
    M, m : float
        Cart and pole mass (kg).
    l : float
        Distance from the pivot to the pole's centre of mass (m).
    I : float
        The pole's moment of inertia about its centre of mass (kg m^2).
    d : float
        Viscous friction of the cart (N s/m).
    g : float
        Gravity (m/s^2).
    f_max : float or None, default 2.0
        Bound on the force.
    x_max : float or None, default 1.0
        Bound on the cart's position.
    **kwargs
        More options of :class:`koopoc.Plant` (``integrator``, ``substeps``, ...).

    Examples
    --------
    >>> import koopoc as kp, numpy as np
    >>> pole = kp.plants.CartPole()
    >>> np.allclose(pole.step([0, 0, 0, 0], [0]), 0)   # hanging at rest stays at rest
    True
    """

    def __init__(self, dt: float = 0.05, *, M: float = 0.5, m: float = 0.2, l: float = 0.3,
                 I: float = 0.006, d: float = 0.1, g: float = 9.81, f_max: float | None = 2.0,
                 x_max: float | None = 1.0, **kwargs):
        self.params = dict(M=M, m=m, l=l, I=I, d=d, g=g)
        x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 1)
        v, th, w = x[1], x[2], x[3]
        c, s = ca.cos(th), ca.sin(th)
        a11, a12, a22 = M + m, m * l * c, I + m * l**2
        r1 = -d * v + m * l * w**2 * s + u[0]
        r2 = -m * g * l * s
        det = a11 * a22 - a12**2
        vdot = (a22 * r1 - a12 * r2) / det
        wdot = (a11 * r2 - a12 * r1) / det
        super().__init__(ca.vertcat(v, vdot, w, wdot), dt, x=x, u=u,
                         state_names=("x", "xdot", "theta", "thetadot"), input_names=("F",),
                         state_units=("m", "m/s", "rad", "rad/s"), input_units=("N",),
                         u_min=None if f_max is None else -f_max, u_max=f_max,
                         x_min=None if x_max is None else [-x_max, -math.inf, -math.inf, -math.inf],
                         x_max=None if x_max is None else [x_max, math.inf, math.inf, math.inf],
                         angles=("theta",), name="cartpole", **kwargs)

    def energy(self, x) -> float:
        """Mechanical energy (kinetic + potential, zero potential at the pivot height).

        Parameters
        ----------
        x : array_like, shape (4,)
            The state.

        Returns
        -------
        float
        """
        p = self.params
        _, v, th, w = (float(xi) for xi in x)
        kin = 0.5 * (p["M"] + p["m"]) * v**2 + p["m"] * p["l"] * v * w * math.cos(th) \
            + 0.5 * (p["I"] + p["m"] * p["l"] ** 2) * w**2
        return kin - p["m"] * p["g"] * p["l"] * math.cos(th)
