"""Closed loop: any controller against any plant, with tracking and timing metrics."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from tqdm.auto import tqdm

from .errors import KoopocError, as_array, check_positive
from .mpc.base import SolveStats, pad_rows, tracking_error


@dataclass(frozen=True)
class ClosedLoopResult:
    """A closed-loop run: x (steps+1, nx), u (steps, nu), the reference (steps+1, nx) the
    controller was asked to track, per-step solve stats, and :attr:`metrics`."""

    x: np.ndarray
    u: np.ndarray
    reference: np.ndarray
    dt: float
    stats: tuple[SolveStats, ...]
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    angles: tuple[int, ...] = ()
    u_reference: np.ndarray | None = None
    metrics: dict = field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "metrics", closed_loop_metrics(self))

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.x.shape[0]) * self.dt

    @property
    def error(self) -> np.ndarray:
        """x - reference at every sample, angle components wrapped."""
        return tracking_error(self.x, self.reference, self.angles)

    def _inside(self, tolerance) -> np.ndarray:
        tol = as_array(tolerance, "tolerance", (self.x.shape[1],), finite=False)
        return np.all(np.abs(self.error) < tol, axis=1)

    def settling_time(self, tolerance) -> float:
        """The first time from which every |x_i - r_i| < tolerance_i until the end (inf where a
        state is not judged); ``inf`` when the run never settles."""
        inside = self._inside(tolerance)
        if not inside[-1]:
            return float("inf")
        outside = np.flatnonzero(~inside)
        return float(0.0 if outside.size == 0 else (outside[-1] + 1) * self.dt)

    def holds_over_last(self, tolerance, seconds: float) -> bool:
        """Whether every |x_i - r_i| < tolerance_i over the final ``seconds`` of the run."""
        n = int(round(seconds / self.dt)) + 1
        return bool(self._inside(tolerance)[-n:].all())


def closed_loop_metrics(result: ClosedLoopResult) -> dict:
    """Tracking errors (per state and overall), final error, solve-time percentiles, failures.

    Times are in milliseconds; errors in the states' units. ``mae`` is the mean absolute error
    over all states and samples, the figure the pass criteria use.
    """
    err = np.abs(result.error)
    times = np.array([s.time for s in result.stats]) * 1e3 if result.stats else np.zeros(1)
    names = result.state_names
    per_state = lambda v: {n: float(x) for n, x in zip(names, v)}  # noqa: E731
    return {
        "mae": float(err.mean()),
        "rmse": float(np.sqrt((err**2).mean())),
        "mae_per_state": per_state(err.mean(axis=0)),
        "rmse_per_state": per_state(np.sqrt((err**2).mean(axis=0))),
        "max_abs_error": per_state(err.max(axis=0)),
        "final_error": per_state(err[-1]),
        "solve_ms_p50": float(np.percentile(times, 50)),
        "solve_ms_p95": float(np.percentile(times, 95)),
        "solve_ms_max": float(times.max()),
        "iterations_mean": float(np.mean([s.iterations for s in result.stats])) if result.stats else 0.0,
        "failed_solves": int(sum(not s.success for s in result.stats)),
        "steps": len(result.stats),
    }


def simulate(plant, controller, x0, reference, steps: int | None = None, *, u_reference=None,
             progress: bool = False) -> ClosedLoopResult:
    """Run ``controller`` in closed loop on ``plant`` from ``x0``.

    Parameters
    ----------
    plant : Plant or object with ``step(x, u) -> x_next``
        The true plant; an external simulator needs only ``step`` (and, optionally, ``dt``,
        ``state_names``, ``input_names``, ``angles``).
    controller : callable
        Follows the controller protocol: ``u = controller(x, reference_window, u_reference=...)``,
        ``reset()``, ``stats``, ``horizon``.
    x0 : array_like (nx,)
    reference : array_like (T, nx)
        The reference, row k at time k dt. A reference shorter than ``steps + horizon + 1`` rows is
        padded with its last row.
    steps : int, optional
        Closed-loop steps; default ``len(reference) - 1``.
    u_reference : array_like (T - 1, nu), optional
        Inputs known to produce the reference (for controllers that weigh u - u_ref).

    Examples
    --------
    >>> import numpy as np, koopoc as kp
    >>> car = kp.plants.DubinsCar(dt=0.05)
    >>> nmpc = kp.NMPC(car, horizon=10, Q=[10, 10, 1, 1], R=0.01)
    >>> ref = np.column_stack([np.linspace(0, 1, 21), np.zeros((21, 2)), np.ones(21)])
    >>> res = kp.simulate(car, nmpc, ref[0], ref)
    >>> res.x.shape, res.metrics["failed_solves"]
    ((21, 4), 0)
    """
    x = as_array(x0, "x0", (None,))
    nx = x.shape[0]
    if hasattr(plant, "nx") and plant.nx != nx:
        raise KoopocError(f"x0: expected {plant.nx} states (the plant's), got {nx}")
    ref = as_array(reference, "reference")
    if ref.ndim != 2 or ref.shape[1] != nx or ref.shape[0] == 0:
        raise KoopocError(f"reference: expected shape (T, {nx}) (one column per state), got {ref.shape}")
    steps = ref.shape[0] - 1 if steps is None else steps
    check_positive(steps, "steps", integer=True)
    horizon = int(getattr(controller, "horizon", 0))
    ref = pad_rows(ref, steps + horizon + 1)
    nu = getattr(plant, "nu", None)
    if u_reference is not None:
        u_reference = as_array(u_reference, "u_reference")
        if u_reference.ndim != 2 or (nu is not None and u_reference.shape[1] != nu):
            raise KoopocError(f"u_reference: expected shape (T, {nu}), got {u_reference.shape}")
        u_reference = pad_rows(u_reference, steps + horizon)
    if hasattr(controller, "reset"):
        controller.reset()
    xs, us, stats = [x], [], []
    for k in tqdm(range(steps), disable=not progress, desc="closed loop", leave=False):
        window = ref[k: k + horizon + 1]
        if u_reference is None:
            u = controller(x, window)
        else:
            u = controller(x, window, u_reference=u_reference[k: k + max(horizon, 1)])
        u = np.asarray(u, dtype=float).reshape(-1)
        x = np.asarray(plant.step(x, u), dtype=float).reshape(nx)
        if not np.all(np.isfinite(x)):
            raise KoopocError(f"plant.step: returned a non-finite state {x} at step {k} (input {u})")
        xs.append(x)
        us.append(u)
        if getattr(controller, "stats", None) is not None:
            stats.append(controller.stats)
    return ClosedLoopResult(
        x=np.array(xs), u=np.array(us), reference=ref[: steps + 1], dt=float(getattr(plant, "dt", 1.0)),
        stats=tuple(stats), state_names=tuple(getattr(plant, "state_names", [f"x{i}" for i in range(nx)])),
        input_names=tuple(getattr(plant, "input_names", [f"u{i}" for i in range(len(us[0]))])),
        angles=tuple(getattr(plant, "angles", ())),
        u_reference=None if u_reference is None else u_reference[:steps])

