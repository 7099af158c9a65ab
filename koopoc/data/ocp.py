"""Trajectories from optimal control problems: multiple shooting with casadi.Opti (thesis Algorithm 2).

Each trajectory solves min cost(X, U) s.t. X[k+1] = F_h(X[k], U[k]), the bounds, X[0] = x0 and
X[N] = xT (thesis eq. 3.20), with F_h the plant's RK4 discretisation at h = horizon_time / N.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import pickle
import time

import casadi as ca
import numpy as np
from tqdm.auto import tqdm

from ..defaults import IPOPT_QUIET
from ..errors import ArgumentError, SolverError, as_array, as_bounds, check_positive

logger = logging.getLogger(__name__)

__all__ = ["cartpole_swingup_boundary", "ocp_sample"]

SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def cartpole_swingup_boundary(rng):
    """The thesis's swing-up boundary conditions (eq. 3.20) for ``kp.plants.CartPole``.

    x(0) = [x1, 0, theta0, 0] and x(T) = [x1T, 0, pi, 0] with x1, x1T ~ U[-1, 1] and
    theta0 ~ U[-pi/8, pi/8] (theta = 0 hanging down, pi upright).

    Parameters
    ----------
    rng : numpy.random.Generator
        The generator the boundary states are drawn with.

    Returns
    -------
    tuple of ndarray
        (x(0), x(T)).

    Examples
    --------
    >>> import numpy as np
    >>> x0, xT = cartpole_swingup_boundary(np.random.default_rng(0))
    >>> float(xT[2]) == float(np.pi)
    True
    """
    x1, x1T = rng.uniform(-1.0, 1.0, size=2)
    theta0 = rng.uniform(-np.pi / 8, np.pi / 8)
    return np.array([x1, 0.0, theta0, 0.0]), np.array([x1T, 0.0, np.pi, 0.0])


class _Solver:
    """One multiple-shooting Opti problem, built once and re-solved for each boundary pair."""

    def __init__(self, F_serialized: str, nx: int, nu: int, N: int, h: float, bounds, cost,
                 ipopt_options: dict, tol: float, max_attempts: int, expand: bool):
        F = ca.Function.deserialize(F_serialized)
        self.F, self.nx, self.nu, self.N, self.h = F, nx, nu, N, h
        self.bounds, self.tol, self.max_attempts = bounds, tol, max_attempts
        opti = ca.Opti()
        X, U = opti.variable(nx, N + 1), opti.variable(nu, N)
        self.x0, self.xT = opti.parameter(nx), opti.parameter(nx)
        opti.subject_to(X[:, 1:] == F.map(N)(X[:, :-1], U))
        opti.subject_to(X[:, 0] == self.x0)
        opti.subject_to(X[:, N] == self.xT)
        for var, lo, hi in ((U, bounds[0], bounds[1]), (X, bounds[2], bounds[3])):
            for j in range(var.shape[0]):
                if np.isfinite(lo[j]) and np.isfinite(hi[j]):
                    opti.subject_to(opti.bounded(lo[j], var[j, :], hi[j]))
                elif np.isfinite(lo[j]):
                    opti.subject_to(var[j, :] >= lo[j])
                elif np.isfinite(hi[j]):
                    opti.subject_to(var[j, :] <= hi[j])
        J = ca.sumsqr(U) * h if cost is None else cost(X, U)
        if not isinstance(J, ca.MX) or J.numel() != 1:
            raise ArgumentError(f"cost: expected cost(X, U) to return a scalar casadi expression, got "
                                f"{type(J).__name__} of shape {getattr(J, 'shape', None)}")
        opti.minimize(J)
        opts = {**IPOPT_QUIET, "max_iter": 500}
        opts.update(ipopt_options)
        opti.solver("ipopt", {"expand": expand, "print_time": False}, opts)
        self.opti, self.X, self.U = opti, X, U

    def _guess(self, x0, xT, rng):
        """A rollout of random piecewise-constant inputs from x0: dynamically consistent, not symmetric."""
        ulo, uhi, xlo, xhi = self.bounds
        lo = np.where(np.isfinite(ulo), ulo, np.where(np.isfinite(uhi), uhi - 2.0, -1.0))
        hi = np.where(np.isfinite(uhi), uhi, lo + 2.0)
        hold = max(1, self.N // 10)
        n_seg = -(-self.N // hold)
        Ug = np.repeat(rng.uniform(lo, hi, size=(n_seg, self.nu)), hold, axis=0)[: self.N].T
        Xg = np.asarray(self.F.mapaccum(self.N)(x0, Ug))
        Xg = np.hstack([x0[:, None], Xg])
        if not np.all(np.isfinite(Xg)):  # the rollout diverged: fall back to linear interpolation
            Xg = x0[:, None] + (xT - x0)[:, None] * np.linspace(0.0, 1.0, self.N + 1)
        return np.clip(Xg, xlo[:, None], xhi[:, None]), Ug

    def _check(self, Xs, Us, x0, xT) -> float:
        """Largest violation of the dynamics (re-simulated), bounds and boundary conditions."""
        ulo, uhi, xlo, xhi = self.bounds
        defect = np.asarray(self.F.map(self.N)(Xs[:, :-1], Us)) - Xs[:, 1:]
        viol = [np.abs(defect).max(), np.abs(Xs[:, 0] - x0).max(), np.abs(Xs[:, -1] - xT).max(),
                np.max(ulo[:, None] - Us, initial=0.0), np.max(Us - uhi[:, None], initial=0.0),
                np.max(xlo[:, None] - Xs, initial=0.0), np.max(Xs - xhi[:, None], initial=0.0)]
        return float(max(viol))

    def solve(self, index: int, x0, xT, rng) -> dict:
        opti = self.opti
        opti.set_value(self.x0, x0)
        opti.set_value(self.xT, xT)
        t0 = time.perf_counter()
        status, viol = "not_run", float("nan")
        for attempt in range(1, self.max_attempts + 1):
            Xg, Ug = self._guess(x0, xT, rng)
            opti.set_initial(self.X, Xg)
            opti.set_initial(self.U, Ug)
            try:
                opti.solve()
            except RuntimeError:
                pass
            status = opti.stats()["return_status"]
            if status not in SOLVED:
                continue
            Xs = np.asarray(opti.value(self.X)).reshape(self.nx, self.N + 1)
            Us = np.asarray(opti.value(self.U)).reshape(self.nu, self.N)
            Us = np.clip(Us, self.bounds[0][:, None], self.bounds[1][:, None])
            viol = self._check(Xs, Us, x0, xT)
            if viol <= self.tol:
                return {"index": index, "ok": True, "x": Xs.T, "u": Us.T, "status": status,
                        "attempts": attempt, "time": time.perf_counter() - t0}
            status = "constraint_violation"
        return {"index": index, "ok": False, "status": status, "attempts": self.max_attempts,
                "violation": viol, "time": time.perf_counter() - t0}


_WORKER: _Solver | Exception | None = None


def _init_worker(args):
    global _WORKER
    try:
        _WORKER = _Solver(*args)
    except Exception as exc:  # an initializer that raises makes Pool respawn workers forever
        _WORKER = exc


def _solve_in_worker(task):
    if isinstance(_WORKER, Exception):
        raise _WORKER
    return _WORKER.solve(*task)


def _seed_entropy(seed) -> int:
    if isinstance(seed, np.random.Generator):
        return int(seed.integers(2**63))
    if isinstance(seed, (int, np.integer)) and seed >= 0:
        return int(seed)
    raise ArgumentError(f"seed: expected a non-negative integer or a numpy Generator, got {seed!r}")


def ocp_sample(plant, n_traj: int, *, horizon_time: float, n_intervals: int | None = None,
               sample_boundary, cost=None, u_min=None, u_max=None, x_min=None, x_max=None, seed=0,
               workers: int = 1, progress: bool = False, ipopt_options: dict | None = None,
               tol: float = 1e-6, max_attempts: int = 4):
    """Optimal trajectories between random boundary states (thesis Algorithm 2, eq. 3.20).

    Each trajectory i solves a multiple-shooting NLP with IPOPT: variables X (nx, N+1) and
    U (nu, N), X[:, k+1] = F_h(X[:, k], U[:, k]) with the plant's discretisation at
    h = horizon_time / N, X[:, 0] = x0, X[:, N] = xT and the finite bounds as constraints.

    **Initial guess.** Linear interpolation of the states with zero inputs leaves IPOPT in a
    symmetric point it often cannot leave (about a quarter of cart-pole swing-ups failed). Each
    attempt instead starts from a rollout of the plant from x0 under random piecewise-constant
    inputs (held N // 10 intervals, uniform within the input bounds), clipped to the state
    bounds: dynamically consistent and asymmetric. A failed attempt is retried from a fresh
    random rollout, up to ``max_attempts``; the draws come from trajectory i's own generator
    (``SeedSequence(seed, spawn_key=(i,))``, which also draws its boundary pair), so results do
    not depend on ``workers``.

    A solve counts only when IPOPT reports success (or the acceptable level) and the solution
    re-simulated step by step with F_h meets the dynamics, bounds and boundary conditions within
    ``tol``; failures are logged, counted in ``meta`` and excluded.

    Parameters
    ----------
    plant : koopoc.Plant
    n_traj : int
        Number of OCPs to solve (the result holds the solved ones).
    horizon_time : float
        Horizon T in seconds.
    n_intervals : int, optional
        Shooting intervals N; default round(T / plant.dt), so that h = plant.dt.
    sample_boundary : callable
        ``sample_boundary(rng) -> (x0, xT)``, each of shape (nx,); e.g. cartpole_swingup_boundary.
    cost : callable, optional
        ``cost(X, U) -> scalar casadi expression`` of the Opti variables; default
        sum_k u_k^T u_k h (the integral of ``|u|^2``). With ``workers > 1`` it must be picklable
        (a module-level function) unless the 'fork' start method is available.
    u_min, u_max, x_min, x_max : array_like or float, optional
        Bounds; default the plant's. Only finite bounds become constraints.
    seed : int or numpy.random.Generator
    workers : int
        Processes solving in parallel ('spawn' start method; each builds its own Opti). Spawned
        workers import the calling script again, as Python's multiprocessing does, so a script
        that calls ``ocp_sample(..., workers=2)`` at its top level must guard that code::

            if __name__ == "__main__":
                data = kp.data.ocp_sample(plant, 150, horizon_time=5.0, workers=2, seed=0)

        (without the guard each worker would run the script itself). ``workers=1`` needs none.
    progress : bool
        Show a tqdm bar over solved problems.
    ipopt_options : dict, optional
        IPOPT options over the defaults (print_level 0, max_iter 500).
    tol : float
        Largest accepted violation of the re-simulated dynamics, bounds and boundary conditions.
    max_attempts : int
        Solves from fresh random guesses per trajectory before it counts as failed.

    Returns
    -------
    Trajectories
        x (n_solved, N+1, nx), u (n_solved, N, nu), dt = h; ``meta`` holds the settings,
        ``solved``, ``failed``, ``failures`` [{"index", "status", "attempts"}], ``indices`` and
        ``attempts`` of the solved problems.

    Examples
    --------
    >>> import koopoc as kp
    >>> from koopoc.data import ocp_sample, cartpole_swingup_boundary
    >>> data = ocp_sample(kp.plants.CartPole(), 2, horizon_time=5.0,
    ...                   sample_boundary=cartpole_swingup_boundary, seed=0)
    >>> data.x.shape, data.u.shape
    ((2, 101, 4), (2, 100, 1))
    """
    from ..plants.blackbox import require_equations
    from .trajectories import Trajectories

    require_equations(plant, "ocp_sample")
    check_positive(n_traj, "n_traj", integer=True)
    check_positive(horizon_time, "horizon_time")
    if n_intervals is None:
        n_intervals = max(1, int(round(horizon_time / plant.dt)))
    check_positive(n_intervals, "n_intervals", integer=True)
    check_positive(workers, "workers", integer=True)
    check_positive(tol, "tol")
    check_positive(max_attempts, "max_attempts", integer=True)
    if not callable(sample_boundary):
        raise ArgumentError(f"sample_boundary: expected a callable rng -> (x0, xT), got {sample_boundary!r}")
    if cost is not None and not callable(cost):
        raise ArgumentError(f"cost: expected None or a callable cost(X, U), got {cost!r}")
    if ipopt_options is not None and not isinstance(ipopt_options, dict):
        raise ArgumentError(f"ipopt_options: expected a dict, got {type(ipopt_options).__name__}")
    h = horizon_time / n_intervals
    plant_h = plant if abs(h - plant.dt) <= 1e-12 * plant.dt else plant.with_dt(h)
    bounds = (*as_bounds(plant.u_min if u_min is None else u_min, plant.u_max if u_max is None else u_max,
                         plant.nu, "input"),
              *as_bounds(plant.x_min if x_min is None else x_min, plant.x_max if x_max is None else x_max,
                         plant.nx, "state"))

    entropy = _seed_entropy(seed)
    tasks = []
    for i in range(n_traj):
        rng = np.random.default_rng(np.random.SeedSequence(entropy, spawn_key=(i,)))
        pair = sample_boundary(rng)
        if not isinstance(pair, (tuple, list)) or len(pair) != 2:
            raise ArgumentError(f"sample_boundary: expected a pair (x0, xT), got {type(pair).__name__} "
                                f"of length {len(pair) if hasattr(pair, '__len__') else 'none'}")
        x0 = as_array(pair[0], "sample_boundary x0", (plant.nx,))
        xT = as_array(pair[1], "sample_boundary xT", (plant.nx,))
        for name, xb in (("x0", x0), ("xT", xT)):
            bad = np.flatnonzero((xb < bounds[2]) | (xb > bounds[3]))
            if bad.size:
                j = int(bad[0])
                raise ArgumentError(f"sample_boundary {name}: expected states within the bounds, got "
                                    f"{name}[{j}]={xb[j]} outside [{bounds[2][j]}, {bounds[3][j]}]")
        tasks.append((i, x0, xT, rng))

    args = (plant_h.F.serialize(), plant.nx, plant.nu, n_intervals, h, bounds, cost,
            dict(ipopt_options or {}), float(tol), int(max_attempts), plant.integrator != "cvodes")
    t_start = time.perf_counter()
    results = []
    bar = tqdm(total=n_traj, desc="ocp_sample", disable=not progress, leave=False)
    try:
        if workers == 1 or n_traj == 1:
            solver = _Solver(*args)
            for task in tasks:
                results.append(solver.solve(*task))
                bar.update(1)
        else:
            ctx = mp.get_context("spawn")
            try:
                pickle.dumps(cost)
            except Exception:
                if "fork" not in mp.get_all_start_methods():
                    raise ArgumentError("cost: expected a picklable callable (a module-level function) "
                                        f"with workers={workers}, got {cost!r}") from None
                ctx = mp.get_context("fork")  # initargs are inherited, not pickled
            with ctx.Pool(min(workers, n_traj), initializer=_init_worker, initargs=(args,)) as pool:
                for res in pool.imap_unordered(_solve_in_worker, tasks):
                    results.append(res)
                    bar.update(1)
    finally:
        bar.close()
    results.sort(key=lambda r: r["index"])
    wall = time.perf_counter() - t_start

    good = [r for r in results if r["ok"]]
    failures = [{"index": int(r["index"]), "status": str(r["status"]), "attempts": int(r["attempts"])}
                for r in results if not r["ok"]]
    for f in failures:
        logger.warning("ocp_sample: trajectory %d failed after %d attempts (%s); excluded",
                       f["index"], f["attempts"], f["status"])
    logger.info("ocp_sample: solved %d of %d OCPs (%d needed a retry) in %.1f s", len(good), n_traj,
                sum(r["attempts"] > 1 for r in good), wall)
    if not good:
        raise SolverError(f"ocp_sample: expected at least one solved OCP, got 0 of {n_traj} "
                          f"(statuses: {sorted({f['status'] for f in failures})})")
    meta = {"generator": "ocp_sample", "seed": entropy, "n_traj": int(n_traj),
            "horizon_time": float(horizon_time), "n_intervals": int(n_intervals), "h": float(h),
            "cost": "sum u^T u h" if cost is None else getattr(cost, "__name__", "custom"),
            "boundary": getattr(sample_boundary, "__name__", "custom"),
            "solved": len(good), "failed": len(failures), "failures": failures,
            "indices": [int(r["index"]) for r in good], "attempts": [int(r["attempts"]) for r in good],
            "solve_time_mean_s": float(np.mean([r["time"] for r in results])),
            "workers": int(workers)}
    x, u = np.stack([r["x"] for r in good]), np.stack([r["u"] for r in good])
    return Trajectories.from_plant(plant_h, x, u, meta=meta)
