"""Trajectories from random excitation: random initial states, random bounded inputs, open loop."""
from __future__ import annotations

import logging

import numpy as np

from ..errors import ArgumentError, as_array, check_choice, check_positive

logger = logging.getLogger(__name__)

__all__ = ["random_excitation", "KINDS"]

KINDS = ("piecewise", "smooth")


def _range(low, high, n: int, field: str, default_low=None, default_high=None):
    """(low, high) as finite length-n arrays with low <= high, defaults filling in None."""
    out = []
    for name, value, default in (("low", low, default_low), ("high", high, default_high)):
        value = default if value is None else value
        if value is None:
            raise ArgumentError(f"{field}_{name}: expected a value, got None")
        arr = np.asarray(value, dtype=float)
        arr = np.full(n, float(arr)) if arr.ndim == 0 else arr
        out.append(as_array(arr, f"{field}_{name}", (n,), finite=False))
    lo, hi = out
    for name, arr in (("low", lo), ("high", hi)):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            j = int(bad[0])
            hint = " (the plant's bound is infinite: pass u_low/u_high)" if field == "u" else ""
            raise ArgumentError(f"{field}_{name}: expected finite values, got {arr[j]} at index {j}{hint}")
    bad = np.flatnonzero(lo > hi)
    if bad.size:
        j = int(bad[0])
        raise ArgumentError(f"{field}_low, {field}_high: expected low <= high, got {lo[j]} > {hi[j]} "
                            f"at index {j}")
    return lo, hi


def random_excitation(plant, n_traj: int, n_steps: int, *, x0_low, x0_high, kind: str = "piecewise",
                      hold: int = 10, smoothing: float = 0.9, u_low=None, u_high=None, seed=0):
    """Open-loop responses of ``plant`` to random bounded inputs from random initial states.

    Initial states are uniform in [x0_low, x0_high]. Inputs are either

    * ``"piecewise"``: uniform in [u_low, u_high], held constant for ``hold`` steps (the last
      segment may be shorter), or
    * ``"smooth"``: white noise w_k uniform in [u_low, u_high] passed through the first-order
      filter u_{k+1} = smoothing * u_k + (1 - smoothing) * w_k from a uniform u_0. Each u_k is a
      convex combination of values in the box, so the bounds hold; larger ``smoothing`` gives
      slower inputs with a smaller spread around the box centre.

    All trajectories are simulated in one batched ``plant.simulate`` call (a black-box plant
    steps them together where it has ``batch_step`` or is ``vectorized``). Trajectories whose
    states become non-finite are excluded and counted (``meta["diverged"]``); the number that
    leave the plant's finite state bounds is recorded (``meta["outside_state_bounds"]``) but
    they are kept.

    Parameters
    ----------
    plant : koopoc.Plant or koopoc.plants.BlackBox
        Needs only ``nx``, ``nu``, the bounds, and ``simulate(x0, U)``; no equations.
    n_traj : int
    n_steps : int
        Input steps per trajectory (states: n_steps + 1).
    x0_low, x0_high : array_like (nx,) or float
        Finite box of initial states.
    kind : {"piecewise", "smooth"}
    hold : int
        Steps each value is held (``"piecewise"``).
    smoothing : float
        Filter pole in [0, 1) (``"smooth"``); 0 gives white noise.
    u_low, u_high : array_like (nu,) or float, optional
        Input range; default the plant's bounds (which must then be finite). Must lie within
        the plant's bounds.
    seed : int or numpy.random.Generator

    Returns
    -------
    Trajectories
        x (n, n_steps + 1, nx), u (n, n_steps, nu) with n = n_traj less diverged ones.

    Examples
    --------
    >>> import koopoc as kp
    >>> vdp = kp.plants.VanDerPol()
    >>> data = kp.data.random_excitation(vdp, 3, 50, x0_low=-1, x0_high=1, u_low=-1, u_high=1, seed=0)
    >>> data.x.shape, data.u.shape
    ((3, 51, 2), (3, 50, 1))
    """
    from .trajectories import Trajectories

    if not callable(getattr(plant, "simulate", None)):
        raise ArgumentError(f"plant: expected a kp.Plant or kp.plants.BlackBox (with simulate(x0, U)), got "
                            f"{type(plant).__name__}")
    check_positive(n_traj, "n_traj", integer=True)
    check_positive(n_steps, "n_steps", integer=True)
    check_choice(kind, "kind", KINDS)
    check_positive(hold, "hold", integer=True)
    if not isinstance(smoothing, (int, float, np.number)) or not 0 <= smoothing < 1:
        raise ArgumentError(f"smoothing: expected a number in [0, 1), got {smoothing!r}")
    xlo, xhi = _range(x0_low, x0_high, plant.nx, "x0")
    ulo, uhi = _range(u_low, u_high, plant.nu, "u", plant.u_min, plant.u_max)
    for name, arr, ok in (("u_low", ulo, ulo >= plant.u_min), ("u_high", uhi, uhi <= plant.u_max)):
        if not np.all(ok):
            j = int(np.flatnonzero(~ok)[0])
            raise ArgumentError(f"{name}: expected values within the plant's input bounds "
                                f"[{plant.u_min[j]}, {plant.u_max[j]}], got {arr[j]} at index {j}")

    try:
        rng = np.random.default_rng(seed)
    except (TypeError, ValueError) as exc:
        raise ArgumentError(f"seed: expected a non-negative integer or a numpy Generator, "
                            f"got {seed!r} ({exc})") from None
    x0 = rng.uniform(xlo, xhi, size=(n_traj, plant.nx))
    if kind == "piecewise":
        n_seg = -(-n_steps // hold)
        U = np.repeat(rng.uniform(ulo, uhi, size=(n_traj, n_seg, plant.nu)), hold, axis=1)[:, :n_steps]
    else:
        W = rng.uniform(ulo, uhi, size=(n_traj, n_steps, plant.nu))
        U = np.empty_like(W)
        U[:, 0] = W[:, 0]
        for k in range(1, n_steps):
            U[:, k] = smoothing * U[:, k - 1] + (1.0 - smoothing) * W[:, k]
        U = np.clip(U, ulo, uhi)  # only rounding can leave the box
    X = plant.simulate(x0, U)

    finite = np.all(np.isfinite(X), axis=(1, 2))
    outside = np.any((X < plant.x_min) | (X > plant.x_max), axis=(1, 2)) & finite
    n_div = int((~finite).sum())
    if n_div:
        logger.warning("random_excitation: %d of %d trajectories diverged (non-finite states); excluded",
                       n_div, n_traj)
    if n_div == n_traj:
        raise ArgumentError(f"random_excitation: expected at least one finite trajectory, got all {n_traj} "
                            "diverged; shorten n_steps or narrow the input/initial-state ranges")
    logger.info("random_excitation: %d trajectories of %d steps (%s), %d leave the state bounds",
                n_traj - n_div, n_steps, kind, int(outside.sum()))
    meta = {"generator": "random_excitation",
            "seed": int(seed) if isinstance(seed, (int, np.integer)) else None,
            "n_traj": int(n_traj), "n_steps": int(n_steps), "kind": kind,
            "hold": int(hold) if kind == "piecewise" else None,
            "smoothing": float(smoothing) if kind == "smooth" else None,
            "x0_low": xlo.tolist(), "x0_high": xhi.tolist(), "u_low": ulo.tolist(), "u_high": uhi.tolist(),
            "diverged": n_div, "outside_state_bounds": int(outside.sum())}
    return Trajectories.from_plant(plant, X[finite], U[finite], meta=meta)
