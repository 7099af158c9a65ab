"""Closed loop: any controller against any plant, with tracking and timing metrics.

A run whose state leaves an envelope around the reference is stopped there and recorded as
diverged (:func:`reference_envelope` states the default rule), so that a controller on a model
that blows up ends in finite numbers instead of running on to 1e300.
"""
from __future__ import annotations

import contextlib
import math
import re
from dataclasses import dataclass, field

import numpy as np
from tqdm.auto import tqdm

from .blas import one_blas_thread
from .errors import ArgumentError, KoopocError, as_array, as_bounds, check_positive
from .mpc.base import SolveStats, pad_rows, tracking_error

ENVELOPE_MULTIPLE = 100.0
"""Default widening of the reference's range, in multiples of each state's scale."""
ENVELOPE_FLOOR = 1.0
"""Smallest scale of a state (in its own units) when the envelope is built."""


@dataclass(frozen=True)
class ClosedLoopResult:
    """A closed-loop run: x (steps+1, nx), u (steps, nu), the reference (steps+1, nx) the
    controller was asked to track, per-step solve stats, and :attr:`metrics`.

    :func:`simulate` makes it; the metrics are computed once, when it is made.

    Parameters
    ----------
    x : ndarray, shape (steps + 1, nx)
        The plant's states, ``x[0]`` the start.
    u : ndarray, shape (steps, nu)
        The inputs applied.
    reference : ndarray, shape (steps + 1, nx)
        The reference row for each state sample.
    dt : float
        Control interval in seconds.
    stats : tuple of SolveStats
        The controller's solve statistics, one per step.
    state_names, input_names : tuple of str
        Names of the states and inputs.
    angles : tuple of int, optional
        Indices of the angle states, whose errors are wrapped.
    u_reference : ndarray, optional
        The input reference the controller was given.
    diverged_step : int, optional
        The step at which the state left the envelope; None when it did not.
    envelope : tuple of ndarray, optional
        (lower, upper) bounds of the state the run was checked against.
    requested_steps : int, optional
        The steps the run was asked for (more than it ran when it diverged).
    measurements : ndarray, shape (steps, p), optional
        On a run on measurements (``simulate(..., measurement=..., noise_std=...)``): the noisy
        measurement o_k of each x_k that the controller or its estimator was shown.
    estimates : ndarray, shape (steps, nx) or (steps, nz), optional
        The estimator's x_hat_k (None without an estimator); in the estimator's own coordinates
        where it has them (a :class:`koopoc.DelayObserver`'s delay vectors, nz entries).
    estimate_names : tuple of str, optional
        The names of those coordinates; None when the estimates are of the plant's states.

    Examples
    --------
    >>> import numpy as np
    >>> from koopoc.simulate import ClosedLoopResult
    >>> res = ClosedLoopResult(x=np.array([[1.0], [0.5], [0.0]]), u=np.zeros((2, 1)),
    ...                        reference=np.zeros((3, 1)), dt=0.1, stats=(), state_names=("x",),
    ...                        input_names=("u",))
    >>> res.metrics["mae"], res.settling_time([0.1])
    (0.5, 0.2)
    """

    x: np.ndarray
    u: np.ndarray
    reference: np.ndarray
    dt: float
    stats: tuple[SolveStats, ...]
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    angles: tuple[int, ...] = ()
    u_reference: np.ndarray | None = None
    diverged_step: int | None = None
    envelope: tuple[np.ndarray, np.ndarray] | None = None
    requested_steps: int | None = None
    measurements: np.ndarray | None = None
    estimates: np.ndarray | None = None
    estimate_names: tuple[str, ...] | None = None
    metrics: dict = field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "metrics", closed_loop_metrics(self))

    @property
    def diverged(self) -> bool:
        """Whether the run was stopped because its state left :attr:`envelope`."""
        return self.diverged_step is not None

    @property
    def left_envelope(self) -> tuple[str, ...]:
        """Names of the states outside the envelope at the sample that stopped the run (empty when
        the run did not diverge)."""
        if not self.diverged:
            return ()
        lower, upper = self.envelope
        x = self.x[self.diverged_step]
        return tuple(n for n, v, lo, hi in zip(self.state_names, x, lower, upper) if not lo <= v <= hi)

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
        """The first time from which every ``|x_i - r_i| < tolerance_i`` until the end (inf where a
        state is not judged); ``inf`` when the run never settles.

        Parameters
        ----------
        tolerance : array_like, shape (nx,)
            The largest error per state; inf leaves a state unjudged.

        Returns
        -------
        float
            Seconds from the start.
        """
        inside = self._inside(tolerance)
        if not inside[-1]:
            return float("inf")
        outside = np.flatnonzero(~inside)
        return float(0.0 if outside.size == 0 else (outside[-1] + 1) * self.dt)

    def holds_over_last(self, tolerance, seconds: float) -> bool:
        """Whether every ``|x_i - r_i| < tolerance_i`` over the final ``seconds`` of the run.

        Parameters
        ----------
        tolerance : array_like, shape (nx,)
            The largest error per state; inf leaves a state unjudged.
        seconds : float
            How long before the end the errors must stay within ``tolerance``.

        Returns
        -------
        bool
        """
        n = int(round(seconds / self.dt)) + 1
        return bool(self._inside(tolerance)[-n:].all())


def closed_loop_metrics(result: ClosedLoopResult) -> dict:
    """Tracking errors (per state and overall), final error, solve-time percentiles, failures.

    Times are in milliseconds; errors in the states' units. ``mae`` is the mean absolute error
    over all states and samples, the figure the pass criteria use. A diverged run
    (``diverged`` true) is measured over the samples it ran, up to and including the first one
    outside its envelope (``diverged_step``, at ``diverged_time`` seconds), of the
    ``requested_steps`` it was asked for. A run with an estimator of the plant's state adds
    ``estimate_rmse_per_state``, the root mean square of x_hat_k - x_k (not one whose estimates
    are in coordinates of its own, as a delay vector).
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
        "requested_steps": int(result.requested_steps if result.requested_steps is not None
                               else result.x.shape[0] - 1),
        "diverged": result.diverged,
        "diverged_step": result.diverged_step,
        "diverged_time": None if result.diverged_step is None else float(result.diverged_step * result.dt),
        **_estimate_metrics(result),
    }


def _estimate_metrics(result: ClosedLoopResult) -> dict:
    """The estimator's error x_hat_k - x_k (angles wrapped), RMS over the run, per state."""
    if result.estimates is None or len(result.estimates) == 0 or result.estimate_names is not None:
        return {}
    n = len(result.estimates)
    err = tracking_error(result.estimates, result.x[:n], result.angles)
    return {"estimate_rmse_per_state": {name: float(v) for name, v in
                                        zip(result.state_names, np.sqrt((err**2).mean(axis=0)))}}


def reference_envelope(x0, reference, multiple: float = ENVELOPE_MULTIPLE,
                       floor: float = ENVELOPE_FLOOR) -> tuple[np.ndarray, np.ndarray]:
    """The default envelope of a closed-loop run: where its state may go before it counts as diverged.

    Each state's range over ``x0`` and the reference, ``[lo_i, hi_i]``, widened on both sides by
    ``multiple`` times the state's scale::

        scale_i = max(hi_i - lo_i, max(|lo_i|, |hi_i|), floor)
        envelope_i = [lo_i - multiple * scale_i, hi_i + multiple * scale_i]

    The magnitude term gives a state the reference holds constant (a velocity held at zero, a
    pressure held at its steady value) room in proportion to its size, and the floor gives room to
    a state held at zero. With the defaults (100 and 1) a tracking or set-point run that is merely
    poor stays inside by orders of magnitude, while a run on an unstable model, which grows
    geometrically, leaves it within a few dozen steps of going wrong.

    Parameters
    ----------
    x0 : array_like (nx,)
    reference : array_like (T, nx)
    multiple, floor : float
        Positive.

    Returns
    -------
    lower, upper : ndarray (nx,)

    Examples
    --------
    >>> lo, hi = reference_envelope([0.0, 5.0], [[1.0, 5.0], [3.0, 5.0]])
    >>> lo.tolist(), hi.tolist()
    ([-300.0, -495.0], [303.0, 505.0])
    """
    check_positive(multiple, "envelope multiple")
    check_positive(floor, "envelope floor")
    x0 = as_array(x0, "x0", (None,))
    ref = as_array(reference, "reference", (None, x0.shape[0]))
    both = np.vstack([x0[None, :], ref])
    lo, hi = both.min(axis=0), both.max(axis=0)
    scale = np.maximum.reduce([hi - lo, np.maximum(np.abs(lo), np.abs(hi)), np.full(lo.shape, float(floor))])
    return lo - multiple * scale, hi + multiple * scale


def _envelope(envelope, x0: np.ndarray, reference: np.ndarray):
    """The (lower, upper) envelope that ``simulate``'s ``envelope`` argument asks for, or None."""
    nx = x0.shape[0]
    if envelope is None:
        return None
    if isinstance(envelope, (bool, np.bool_)):
        raise ArgumentError(f"envelope: expected None, a positive multiple or a (lower, upper) pair, got {envelope!r}")
    if isinstance(envelope, (int, float, np.number)):
        return reference_envelope(x0, reference, multiple=envelope)
    if isinstance(envelope, str) or not hasattr(envelope, "__len__") or len(envelope) != 2:
        raise ArgumentError(f"envelope: expected None, a positive multiple or a (lower, upper) pair, got {envelope!r}")
    lower, upper = as_bounds(envelope[0], envelope[1], nx, "envelope")
    outside = np.flatnonzero((x0 < lower) | (x0 > upper))
    if outside.size:
        i = int(outside[0])
        raise ArgumentError(f"envelope: expected x0 inside it, got x0[{i}] = {x0[i]} outside "
                            f"[{lower[i]}, {upper[i]}]")
    return lower, upper


def _default_names(names, prefix: str) -> bool:
    """Whether ``names`` are koopoc's placeholders (x0, x1, ... / u0, u1, ...): no names given."""
    return all(re.fullmatch(f"{prefix}{i}", str(n)) for i, n in enumerate(names))


def check_consistent(plant, controller, *, whose: str = "the plant's") -> None:
    """Refuse a controller whose own model does not describe ``plant``.

    The controller's ``model`` (as :class:`koopoc.KoopmanMPC` keeps it) and its ``plant`` (as
    :class:`koopoc.NMPC` does) are compared with the plant, each where both sides say it: the
    sampling interval ``dt`` (relative tolerance 1e-9), and the state and input names, unless
    either side has only koopoc's placeholders (x0, x1, ... / u0, u1, ...). State names are not
    compared for a controller that reads the plant's state through a map of its own (a ``measure``
    that is not None, as :class:`koopoc.pipeline.ScheduleMPC` may).

    Parameters
    ----------
    plant : Plant or object with ``dt``, ``state_names``, ``input_names``
        What the controller acts on; any of the three may be missing (then not compared).
    controller : object
        A controller with ``model`` or ``plant`` (and optionally ``measure``); one with
        neither passes.
    whose : str
        Names the side whose state names are compared in the message (``"the plant's"``;
        ``simulate`` says ``"the estimator's"`` for a controller on an estimator's own
        coordinates).

    Raises
    ------
    KoopocError
        Naming the field (``dt``, ``state_names`` or ``input_names``), the plant's value
        (expected) and the controller's (got).
    """
    measured = getattr(controller, "measure", None) is not None
    for attr in ("model", "plant"):
        own = getattr(controller, attr, None)
        if own is None or own is plant:
            continue
        where = f"controller.{attr}"
        dt, plant_dt = getattr(own, "dt", None), getattr(plant, "dt", None)
        if dt is not None and plant_dt is not None and not math.isclose(float(dt), float(plant_dt), rel_tol=1e-9):
            raise ArgumentError(f"dt: expected {where} at the plant's sampling interval {float(plant_dt):g} s, got "
                                f"{float(dt):g} s (a model learned at one dt predicts wrongly at another; "
                                f"use a model learned at {float(plant_dt):g} s)")
        fields = (("input_names", "u"),) if measured else (("state_names", "x"), ("input_names", "u"))
        for name, prefix in fields:
            mine, theirs = getattr(own, name, None), getattr(plant, name, None)
            if mine is None or theirs is None or _default_names(mine, prefix) or _default_names(theirs, prefix):
                continue
            if tuple(map(str, mine)) != tuple(map(str, theirs)):
                raise ArgumentError(f"{name}: expected {where}'s to be {whose} {tuple(map(str, theirs))}, "
                                    f"got {tuple(map(str, mine))}")


def simulate(plant, controller, x0, reference, steps: int | None = None, *, u_reference=None,
             envelope=ENVELOPE_MULTIPLE, measurement=None, noise_std=0.0, seed: int = 0, estimator=None,
             progress: bool = False, single_blas_thread: bool = True) -> ClosedLoopResult:
    """Run ``controller`` in closed loop on ``plant`` from ``x0``.

    Parameters
    ----------
    plant : Plant or object with ``step(x, u) -> x_next``
        The true plant; an external simulator needs only ``step`` (and, optionally, ``dt``,
        ``state_names``, ``input_names``, ``angles``).
    controller : callable
        Follows the controller protocol: ``u = controller(x, reference_window, u_reference=...)``,
        ``reset()``, ``stats``, ``horizon``. A controller that exposes its own model (``model``,
        as KoopmanMPC, or ``plant``, as NMPC) is checked against ``plant`` first
        (:func:`check_consistent`): its ``dt``, and its state and input names.
    x0 : array_like (nx,)
    reference : array_like (T, nx)
        The reference, row k at time k dt. A reference shorter than ``steps + horizon + 1`` rows is
        padded with its last row.
    steps : int, optional
        Closed-loop steps; default ``len(reference) - 1``.
    u_reference : array_like (T - 1, nu), optional
        Inputs known to produce the reference (for controllers that weigh u - u_ref).
    envelope : float, (array_like, array_like) or None
        Where the state may go. A number is the ``multiple`` of :func:`reference_envelope`, built
        on ``x0`` and the rows of the reference the run covers (default
        :data:`ENVELOPE_MULTIPLE`, 100); a pair gives each state's (lower, upper) bounds (scalars
        or (nx,), +-inf for none, ``x0`` inside); None disables the check. The first state outside
        ends the run: the result keeps it, is ``diverged`` with ``diverged_step`` its sample
        index, and is measured over the samples it ran.
    measurement : None, sequence of int or str, or array_like (p, nx)
        What the controller's side sees of the state: o_k = H x_k + v_k, with H the measured
        states by index or name, or H itself (:func:`koopoc.koopman.estimate.measurement_matrix`).
        None (default): the state itself, and with ``noise_std`` 0 the loop is the plain one.
    noise_std : float or array_like (p,)
        Standard deviations of the Gaussian white noise v_k added to the measurements, >= 0.
    seed : int
        Seeds ``numpy.random.default_rng`` for the noise: a seed gives the same noise every run.
    estimator : object, optional
        Turns measurements into the state the controller acts on, as
        :class:`koopoc.KalmanFilter` does: ``reset()``, ``x_hat = update(o_k)`` before the
        controller's call, ``predict(u_k)`` after it. Required when fewer than all states are
        measured; without one, the controller gets the (noisy) measured state. An estimator
        whose state is in coordinates of its own, as :class:`koopoc.DelayObserver`'s delay
        vector, says so with ``state_names`` (its coordinates) and ``reference(window,
        u_reference)``: the controller then gets its state and each reference window mapped
        by it, and its model is checked against those names instead of the plant's; the
        result's reference and metrics stay in the plant's states.
    progress : bool
        Show a progress bar.
    single_blas_thread : bool
        Run the loop with numpy's and scipy's BLAS on one thread (default; :func:`koopoc.one_blas_thread`):
        a controller's per-step products are too small to gain from threads, and on a busy
        machine threads stall them. False leaves the libraries' own thread counts.

    Returns
    -------
    ClosedLoopResult
        x has ``steps + 1`` rows, or ``diverged_step + 1`` when the run diverged.

    Raises
    ------
    KoopocError
        On bad shapes or values, a controller whose model does not match the plant, or a plant
        that returns a non-finite state.

    Examples
    --------
    >>> import numpy as np, koopoc as kp
    >>> car = kp.plants.DubinsCar(dt=0.05)
    >>> nmpc = kp.NMPC(car, horizon=10, Q=[10, 10, 1, 1], R=0.01)
    >>> ref = np.column_stack([np.linspace(0, 1, 21), np.zeros((21, 2)), np.ones(21)])
    >>> res = kp.simulate(car, nmpc, ref[0], ref)
    >>> res.x.shape, res.metrics["failed_solves"], res.diverged
    ((21, 4), 0, False)
    """
    if not callable(getattr(plant, "step", None)):
        raise ArgumentError(f"plant: expected a koopoc Plant or an object with step(x, u) -> x_next, got "
                            f"{type(plant).__name__}")
    if not callable(controller):
        raise ArgumentError(f"controller: expected a callable u = controller(x, reference_window), got "
                            f"{type(controller).__name__}")
    horizon = getattr(controller, "horizon", None)
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 0:
        raise ArgumentError(f"controller: expected the controller protocol's horizon (an integer >= 0: the "
                            f"reference window is rows k .. k + horizon), got {horizon!r} on "
                            f"{type(controller).__name__}")
    x = as_array(x0, "x0", (None,))
    nx = x.shape[0]
    if hasattr(plant, "nx") and plant.nx != nx:
        raise ArgumentError(f"x0: expected {plant.nx} states (the plant's), got {nx}")
    ref = as_array(reference, "reference")
    if ref.ndim != 2 or ref.shape[1] != nx or ref.shape[0] == 0:
        raise ArgumentError(f"reference: expected shape (T, {nx}) (one column per state), got {ref.shape}")
    steps = ref.shape[0] - 1 if steps is None else steps
    check_positive(steps, "steps", integer=True)
    own = _own_coordinates(estimator)
    if own is None:
        check_consistent(plant, controller)
    else:
        check_consistent(_Coordinates(plant, own), controller, whose="the estimator's")
    horizon = int(horizon)
    ref = pad_rows(ref, steps + horizon + 1)
    bounds = _envelope(envelope, x, ref[: steps + 1])
    nu = getattr(plant, "nu", None)
    if u_reference is not None:
        u_reference = as_array(u_reference, "u_reference")
        if u_reference.ndim != 2 or (nu is not None and u_reference.shape[1] != nu):
            raise ArgumentError(f"u_reference: expected shape (T, {nu}), got {u_reference.shape}")
        u_reference = pad_rows(u_reference, steps + horizon)
    observe = _observer(plant, nx, measurement, noise_std, seed, estimator, own)
    if hasattr(controller, "reset"):
        controller.reset()
    if estimator is not None:
        estimator.reset()
    xs, us, stats, diverged_step = [x], [], [], None
    with one_blas_thread() if single_blas_thread else contextlib.nullcontext():
        for k in tqdm(range(steps), disable=not progress, desc="closed loop", leave=False):
            window = ref[k: k + horizon + 1]
            seen = x if observe is None else observe(x)
            u_window = None if u_reference is None else u_reference[k: k + max(horizon, 1)]
            if own is not None:
                window = np.asarray(estimator.reference(window, u_window), dtype=float)
            if u_window is None:
                u = controller(seen, window)
            else:
                u = controller(seen, window, u_reference=u_window)
            u = np.asarray(u, dtype=float).reshape(-1)
            if estimator is not None:
                estimator.predict(u)
            x = np.asarray(plant.step(x, u), dtype=float).reshape(nx)
            if not np.all(np.isfinite(x)):
                raise KoopocError(f"plant.step: returned a non-finite state {x} at step {k} (input {u})")
            xs.append(x)
            us.append(u)
            if getattr(controller, "stats", None) is not None:
                stats.append(controller.stats)
            if bounds is not None and not np.all((bounds[0] <= x) & (x <= bounds[1])):
                diverged_step = k + 1
                break
    n = len(xs) - 1
    return ClosedLoopResult(
        x=np.array(xs), u=np.array(us), reference=ref[: n + 1], dt=float(getattr(plant, "dt", 1.0)),
        stats=tuple(stats), state_names=tuple(getattr(plant, "state_names", [f"x{i}" for i in range(nx)])),
        input_names=tuple(getattr(plant, "input_names", [f"u{i}" for i in range(len(us[0]))])),
        angles=tuple(getattr(plant, "angles", ())),
        u_reference=None if u_reference is None else u_reference[:n],
        diverged_step=diverged_step, envelope=bounds, requested_steps=int(steps),
        measurements=None if observe is None else np.array(observe.measurements),
        estimates=None if estimator is None else np.array(observe.estimates), estimate_names=own)


class _Observer:
    """What the controller's side sees each step: o_k = H x_k + v_k, then the estimator's x_hat_k
    (or, without one, o_k itself, which is then the whole state)."""

    def __init__(self, H, std, seed, estimator, size):
        self.H, self.std, self.estimator, self.size = H, std, estimator, size
        self.rng = np.random.default_rng(seed)
        self.measurements, self.estimates = [], []

    def __call__(self, x):
        o = self.H @ x + self.std * self.rng.standard_normal(len(self.std))
        self.measurements.append(o)
        if self.estimator is None:
            return o
        x_hat = np.asarray(self.estimator.update(o), dtype=float).reshape(-1)
        if x_hat.shape != (self.size,) or not np.all(np.isfinite(x_hat)):
            raise KoopocError(f"estimator.update: expected a finite state estimate of {self.size} values, got "
                              f"{x_hat.tolist()}")
        self.estimates.append(x_hat)
        return x_hat


class _Coordinates:
    """The plant as a controller on an estimator's own coordinates sees it: the plant's ``dt`` and
    inputs, the estimator's state names (what :func:`check_consistent` compares)."""

    def __init__(self, plant, state_names):
        self.dt, self.input_names, self.state_names = getattr(plant, "dt", None), getattr(plant, "input_names", None), \
            state_names


def _own_coordinates(estimator) -> tuple[str, ...] | None:
    """The state names of an estimator whose state is not the plant's (one with ``reference``),
    else None."""
    if estimator is None or not callable(getattr(estimator, "reference", None)):
        return None
    names = getattr(estimator, "state_names", None)
    if names is None or isinstance(names, str) or len(names) == 0:
        raise ArgumentError(f"estimator: one with reference() gives the controller a state of its own and must name "
                            f"it in state_names, got {names!r} on {type(estimator).__name__}")
    return tuple(map(str, names))


def _observer(plant, nx: int, measurement, noise_std, seed, estimator, own=None) -> _Observer | None:
    """The measurement and estimation step ``simulate`` asks for, checked; None for the plain loop."""
    from .koopman.estimate import measurement_matrix

    std = np.asarray(noise_std, dtype=float) if np.ndim(noise_std) <= 1 else None
    if measurement is None and estimator is None and std is not None and std.ndim == 0 and std == 0:
        return None
    H = measurement_matrix(measurement, nx, getattr(plant, "state_names", None))
    p = H.shape[0]
    if std is None or (std.ndim == 1 and std.shape != (p,)) or not np.all(np.isfinite(std)) or np.any(std < 0):
        raise ArgumentError(f"noise_std: expected a number >= 0 or {p} of them (one per measured value), got {noise_std!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ArgumentError(f"seed: expected a non-negative integer, got {seed!r}")
    if estimator is None:
        if p != nx or not np.array_equal(H, np.eye(nx)):
            raise ArgumentError(f"estimator: a measurement of {p} values that is not the state itself needs an "
                                f"estimator (such as koopoc.KalmanFilter) to give the controller a state, got none")
    else:
        for name in ("reset", "update", "predict"):
            if not callable(getattr(estimator, name, None)):
                raise ArgumentError(f"estimator: expected reset(), update(o) -> x_hat and predict(u), got "
                                    f"{type(estimator).__name__} without {name}")
        its_H = getattr(estimator, "H", None)
        if its_H is not None and np.shape(its_H)[0] != p:
            raise ArgumentError(f"estimator: expected a filter of the {p} measured values, got one of "
                                f"{np.shape(its_H)[0]}")
        if own is not None and (np.shape(its_H) != H.shape or not np.allclose(its_H, H)):
            raise ArgumentError(f"estimator: expected one built on the measurement simulate is given, H = "
                                f"{H.tolist()}, got H = {None if its_H is None else np.asarray(its_H).tolist()}")
        if own is None:
            check_consistent(plant, estimator)
    return _Observer(H, np.broadcast_to(std, (p,)).astype(float), int(seed), estimator,
                     nx if own is None else len(own))
