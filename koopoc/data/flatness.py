"""Dubins-car trajectories from differential flatness and Bezier curves (thesis Algorithm 1).

The flat outputs of the extended Dubins car are the position (x, y); heading, speed and both
inputs follow algebraically from the first two time derivatives (thesis eqs. 3.9-3.12). Each
trajectory is a Bezier curve through random constraint points (eqs. 3.13-3.14).
"""
from __future__ import annotations

import logging
from math import comb

import numpy as np
from tqdm.auto import tqdm

from ..errors import ArgumentError, check_positive

logger = logging.getLogger(__name__)

__all__ = ["bernstein_matrix", "bezier_coefficients", "bezier_derivatives", "dubins_bezier"]


def bernstein_matrix(s, degree: int) -> np.ndarray:
    """Bernstein basis of ``degree`` at ``s`` in [0, 1]: M[j, i] = C(n, i) s_j^i (1 - s_j)^(n - i)."""
    s = np.asarray(s, dtype=float).reshape(-1, 1)
    i = np.arange(degree + 1)
    binom = np.array([comb(degree, k) for k in i], dtype=float)
    return binom * s**i * (1.0 - s) ** (degree - i)


def bezier_coefficients(points, s) -> np.ndarray:
    """Control points b (n_waypoints, dim) of the Bezier curve through ``points`` at parameters ``s``.

    Solves M b = points (eqs. 3.13-3.14) with the square Bernstein matrix of degree len(s) - 1.
    """
    points = np.asarray(points, dtype=float)
    M = bernstein_matrix(s, len(s) - 1)
    return np.linalg.solve(M, points)


def bezier_derivatives(b, s, duration: float = 1.0):
    """Position, first and second time derivatives of the Bezier curve ``b`` at parameters ``s``.

    The curve is traversed in ``duration`` seconds (t = s * duration), so each derivative in t is the
    derivative in s divided by ``duration`` (chain rule). Returns three arrays (len(s), dim).
    """
    b = np.asarray(b, dtype=float)
    n = b.shape[0] - 1
    p = bernstein_matrix(s, n) @ b
    d1 = n * bernstein_matrix(s, n - 1) @ np.diff(b, 1, axis=0) if n >= 1 else np.zeros_like(p)
    d2 = n * (n - 1) * bernstein_matrix(s, n - 2) @ np.diff(b, 2, axis=0) if n >= 2 else np.zeros_like(p)
    return p, d1 / duration, d2 / duration**2


def _flat_map(d1, d2):
    """Heading, speed and inputs (eqs. 3.9-3.12) from first/second derivatives (k, 2)."""
    xd, yd = d1[:, 0], d1[:, 1]
    xdd, ydd = d2[:, 0], d2[:, 1]
    theta = np.arctan2(yd, xd)
    v = np.hypot(xd, yd)  # eq. 3.10: xdot / cos(theta), or ydot / sin(theta) where cos(theta) ~ 0
    omega = (ydd * xd - xdd * yd) / v**2
    a = (xd * xdd + yd * ydd) / v
    return theta, v, omega, a


def dubins_bezier(plant=None, n_traj: int = 70, n_points: int = 1000, *, dt: float | None = None,
                  n_waypoints: int = 6, box: float = 1.5, min_speed: float = 0.05, seed=0,
                  progress: bool = False, max_attempts: int | None = None):
    """Random feasible Dubins-car trajectories from Bezier flat outputs (thesis Algorithm 1).

    For each trajectory, ``n_waypoints`` constraint points are drawn uniformly in [-box, box]^2 at
    the parameters s_j = linspace(0, 1, n_waypoints); the Bezier curve of degree n_waypoints - 1
    through them is found by solving M b0 = xc, M b1 = yc (eqs. 3.13-3.14). The curve is traversed
    over (n_points - 1) * dt seconds; position derivatives come analytically from the Bernstein
    derivative formulas and the chain rule. Heading theta = atan2(ydot, xdot) (unwrapped), speed
    v = ``|(xdot, ydot)|`` (eq. 3.10), omega = (yddot xdot - xddot ydot) / v^2 and
    a = (xdot xddot + ydot yddot) / v (eqs. 3.11-3.12).

    **Input sampling.** The plant holds u constant over each step (zero-order hold), so the flat
    input of step k is sampled at the interval's midpoint t_k + dt/2, not at t_k. The midpoint
    value equals the interval average of u(t) up to O(dt^2), which makes simulating the plant
    with these inputs reproduce the flat states to second order in dt (sampling at t_k would be
    first order only).

    Curves are rejected (and counted) when the speed falls below ``min_speed`` anywhere (theta
    and omega are ill-defined at v = 0), when the position leaves the box, or when a state or
    input exceeds the plant's finite bounds.

    Parameters
    ----------
    plant : koopoc.Plant, optional
        A Dubins car (states x, y, theta, v; inputs omega, a); default ``kp.plants.DubinsCar()``.
    n_traj : int
        Number of accepted trajectories.
    n_points : int
        State samples per trajectory (inputs: n_points - 1).
    dt : float, optional
        Sampling time; default ``plant.dt`` (the plant is resampled with ``with_dt`` otherwise).
    n_waypoints : int
        Constraint points per curve (>= 3); the Bezier degree is n_waypoints - 1.
    box : float
        Half-width of the square the constraint points and the whole curve must lie in (m).
    min_speed : float
        Smallest speed accepted anywhere along the curve (m/s), >= 0.
    seed : int or numpy.random.Generator
    progress : bool
        Show a tqdm bar over accepted trajectories.
    max_attempts : int, optional
        Curves drawn at most before giving up; default 50 * n_traj.

    Returns
    -------
    Trajectories
        x (n_traj, n_points, 4), u (n_traj, n_points - 1, 2), with ``meta`` holding the settings
        and the rejection counts ``meta["rejected"] = {"low_speed", "outside_box", "bounds"}``.

    Raises
    ------
    KoopocError
        Bad arguments, or ``max_attempts`` curves drawn without ``n_traj`` accepted.

    Examples
    --------
    >>> import koopoc as kp
    >>> data = kp.data.dubins_bezier(n_traj=2, n_points=200, seed=1)
    >>> data.x.shape, data.u.shape
    ((2, 200, 4), (2, 199, 2))
    """
    from ..plants import DubinsCar
    from .trajectories import Trajectories

    plant = DubinsCar() if plant is None else plant
    if plant.nx != 4 or plant.nu != 2:
        raise ArgumentError(f"plant: expected a Dubins car with nx=4 (x, y, theta, v) and nu=2 (omega, a), "
                            f"got nx={plant.nx}, nu={plant.nu}")
    check_positive(n_traj, "n_traj", integer=True)
    check_positive(n_points, "n_points", integer=True)
    if n_points < 2:
        raise ArgumentError(f"n_points: expected an integer >= 2, got {n_points}")
    if not isinstance(n_waypoints, (int, np.integer)) or n_waypoints < 3:
        raise ArgumentError(f"n_waypoints: expected an integer >= 3, got {n_waypoints!r}")
    check_positive(box, "box")
    if not isinstance(min_speed, (int, float, np.number)) or not np.isfinite(min_speed) or min_speed < 0:
        raise ArgumentError(f"min_speed: expected a finite number >= 0, got {min_speed!r}")
    if dt is None:
        dt = plant.dt
    check_positive(dt, "dt")
    if abs(dt - plant.dt) > 1e-15 * max(1.0, plant.dt):
        plant = plant.with_dt(dt)
    if max_attempts is None:
        max_attempts = 50 * n_traj
    check_positive(max_attempts, "max_attempts", integer=True)

    try:
        rng = np.random.default_rng(seed)
    except (TypeError, ValueError) as exc:
        raise ArgumentError(f"seed: expected a non-negative integer or a numpy Generator, "
                            f"got {seed!r} ({exc})") from None
    seed_meta = seed if isinstance(seed, (int, np.integer)) else None
    duration = (n_points - 1) * dt
    s_wp = np.linspace(0.0, 1.0, n_waypoints)
    t = np.arange(n_points) * dt
    s_x = t / duration                   # state samples at t_k
    s_u = (t[:-1] + dt / 2) / duration   # input samples at interval midpoints t_k + dt/2
    xlo, xhi, ulo, uhi = plant.x_min, plant.x_max, plant.u_min, plant.u_max

    rejected = {"low_speed": 0, "outside_box": 0, "bounds": 0}
    xs, us = [], []
    attempts = 0
    bar = tqdm(total=n_traj, desc="dubins_bezier", disable=not progress, leave=False)
    try:
        while len(xs) < n_traj:
            if attempts >= max_attempts:
                raise ArgumentError(
                    f"max_attempts: expected enough attempts to accept n_traj={n_traj} curves, got "
                    f"{max_attempts} attempts with {len(xs)} accepted (rejected: {rejected}); "
                    f"loosen min_speed={min_speed}, box={box} or the plant's bounds")
            attempts += 1
            pts = rng.uniform(-box, box, size=(n_waypoints, 2))
            b = bezier_coefficients(pts, s_wp)
            p, d1, d2 = bezier_derivatives(b, s_x, duration)
            _, d1u, d2u = bezier_derivatives(b, s_u, duration)
            speed = min(np.hypot(d1[:, 0], d1[:, 1]).min(), np.hypot(d1u[:, 0], d1u[:, 1]).min())
            if speed < max(min_speed, 1e-12):
                rejected["low_speed"] += 1
                continue
            if np.abs(p).max() > box:
                rejected["outside_box"] += 1
                continue
            theta, v, _, _ = _flat_map(d1, d2)
            _, _, omega, a = _flat_map(d1u, d2u)
            x = np.column_stack([p[:, 0], p[:, 1], np.unwrap(theta), v])
            u = np.column_stack([omega, a])
            if np.any(x < xlo) or np.any(x > xhi) or np.any(u < ulo) or np.any(u > uhi):
                rejected["bounds"] += 1
                continue
            xs.append(x)
            us.append(u)
            bar.update(1)
    finally:
        bar.close()

    n_rej = sum(rejected.values())
    logger.info("dubins_bezier: accepted %d of %d curves, rejected %d (low speed %d, outside box %d, "
                "bounds %d)", n_traj, attempts, n_rej, rejected["low_speed"], rejected["outside_box"],
                rejected["bounds"])
    meta = {"generator": "dubins_bezier", "seed": None if seed_meta is None else int(seed_meta),
            "n_traj": int(n_traj), "n_points": int(n_points), "dt": float(dt),
            "n_waypoints": int(n_waypoints), "box": float(box), "min_speed": float(min_speed),
            "input_sampling": "interval midpoint t_k + dt/2 (zero-order hold)",
            "attempts": int(attempts), "rejected": rejected}
    return Trajectories.from_plant(plant, np.stack(xs), np.stack(us), meta=meta)
