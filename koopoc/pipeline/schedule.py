"""A pipeline against its delivery schedule: the schedule, the closed loop at 1 s, and its metrics.

Any controller that follows koopoc's protocol runs here; it is called every ``control_interval``
seconds with the line's state and a window of its reference rows (the flow target in the delivery
flow's column), and its set points are held while the line is simulated second by second, so that
energy, pressures and settling are judged on the true line at the historian's own resolution.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import ArgumentError, FileError, KoopocError, as_array, check_positive
from ..mpc.base import SolveStats
from .names import DISCHARGE, SUCTION, of_kind, pressure_rows, signal


@dataclass(frozen=True)
class Schedule:
    """Piecewise-constant delivery flow targets: ``flows[i]`` (m^3/h) from ``times[i]`` (s, the first
    0, increasing) until the next time.

    Parameters
    ----------
    times : array_like (n,)
        Change times in seconds, starting at 0, increasing.
    flows : array_like (n,)
        The delivery flow target from each change on, m^3/h, positive.

    Examples
    --------
    >>> s = Schedule([0, 3600], [800.0, 950.0])
    >>> float(s.at(10.0)), float(s.at(3600.0))
    (800.0, 950.0)
    """

    times: np.ndarray
    flows: np.ndarray

    def __post_init__(self):
        times = as_array(self.times, "times", (None,))
        flows = as_array(self.flows, "flows", (len(times),))
        if len(times) == 0 or times[0] != 0 or np.any(np.diff(times) <= 0):
            raise ArgumentError(f"times: expected increasing change times starting at 0, got {times.tolist()}")
        if np.any(flows <= 0):
            raise ArgumentError(f"flows: expected positive flows (m3/h), got {flows.tolist()}")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "flows", flows)

    def at(self, t):
        """The target at time(s) ``t``.

        Parameters
        ----------
        t : float or array_like
            Seconds from the schedule's start.

        Returns
        -------
        float or ndarray
            The flow target(s) in force, m^3/h.
        """
        return self.flows[np.searchsorted(self.times, np.asarray(t, dtype=float), side="right") - 1]

    @classmethod
    def from_csv(cls, path, *, time="time", flow="flow", now=None) -> "Schedule":
        """Read a schedule: a time column (ISO 8601 timestamps, or seconds) and a flow column
        (m^3/h), one row per change. Times count from the first row, or, given ``now`` (a
        timestamp), from ``now``: the schedule then starts with the row in force at ``now``.

        Parameters
        ----------
        path : str or Path
            The CSV file.
        time, flow : str
            The names of the time and flow columns.
        now : str or pandas.Timestamp, optional
            The time the schedule is for; times without a zone are read as UTC.

        Returns
        -------
        Schedule
        """
        import pandas as pd

        try:
            df = pd.read_csv(path)
        except Exception as exc:
            raise FileError(f"{path}: could not read the schedule ({type(exc).__name__}: {exc})") from None
        for col in (time, flow):
            if col not in df.columns:
                raise FileError(f"{path}: expected a column {col!r}, got columns {list(df.columns)}")
        if len(df) == 0:
            raise FileError(f"{path}: expected at least one row (time, flow), got only the header")
        raw = df[time]
        seconds = pd.to_numeric(raw, errors="coerce")
        if seconds.isna().any():
            stamps = pd.to_datetime(raw, utc=True, errors="coerce", format="ISO8601")
            if stamps.isna().any():
                row = int(np.flatnonzero(stamps.isna().to_numpy())[0])
                raise FileError(f"{path}: column {time!r}, row {row}: expected seconds or an ISO 8601 "
                                f"timestamp, got {raw.iloc[row]!r}")
            origin = stamps.iloc[0] if now is None else pd.Timestamp(now)
            if origin.tzinfo is None:
                origin = origin.tz_localize("UTC")
            seconds = (stamps - origin).dt.total_seconds()
        elif now is None:
            seconds = seconds - float(seconds.iloc[0])
        flows = pd.to_numeric(df[flow], errors="coerce")
        if flows.isna().any():
            row = int(np.flatnonzero(flows.isna().to_numpy())[0])
            raise FileError(f"{path}: column {flow!r}, row {row}: expected a flow in m3/h, got {df[flow].iloc[row]!r}")
        seconds, flows = seconds.to_numpy(dtype=float), flows.to_numpy(dtype=float)
        back = np.flatnonzero(np.diff(seconds) <= 0)
        if back.size:    # sorting would guess which of two rows the planner meant; say where instead
            row = int(back[0]) + 1
            raise FileError(f"{path}: column {time!r}, row {row}: expected the changes in time order, got "
                            f"{raw.iloc[row]!r} at or before the row above ({raw.iloc[row - 1]!r})")
        if now is None:
            return cls(seconds, flows)
        current = np.flatnonzero(seconds <= 0)
        if current.size == 0:
            raise FileError(f"{path}: the schedule starts at {raw.iloc[0]}, after now ({now}); it must say "
                            "what flow holds now")
        first = int(current[-1])
        return cls(np.concatenate([[0.0], seconds[first + 1:]]), flows[first:])


@dataclass(frozen=True)
class ScheduleRun:
    """One run at 1 s: ``t`` (s), ``outputs`` (dict of the line's outputs over t), ``target``, the
    set points ``u`` (one row per control step), ``stats`` per control step, ``line_pack`` (m^3
    over t, where the line reports it) and :attr:`metrics` (:func:`schedule_metrics`, computed on
    construction). Made by :func:`run_schedule`.

    Parameters
    ----------
    t : ndarray (T,)
        Seconds from the start, one per 1 s sample.
    outputs : dict
        The line's outputs over ``t`` (:meth:`koopoc.pipeline.Pipeline.outputs`).
    target : ndarray (T,)
        The schedule's flow target over ``t``, m^3/h.
    u : ndarray (calls, nu)
        The set points applied at each control step, Hz.
    stats : tuple of SolveStats
        The controller's solve record per control step.
    schedule : Schedule
    control_interval : float
        Seconds between the controller's calls.
    maop, min_suction : float
        The limits the pressures are judged against, kPa.
    tolerance : float
        The settling band about each target, relative.
    lead_s : float
        The early start allowed before a change, s, when ``preview``.
    preview : bool
        Whether the controller saw the schedule ahead.
    min_hold_s : float
        The shortest stretch inside the band that counts as holding a target, s.
    line_pack : ndarray (T,), optional
        The volume the line holds by its pressure, m^3 (None where the line does not report it).
    """

    t: np.ndarray
    outputs: dict
    target: np.ndarray
    u: np.ndarray
    stats: tuple
    schedule: Schedule
    control_interval: float
    maop: float
    min_suction: float
    tolerance: float
    lead_s: float
    preview: bool = False
    min_hold_s: float = 600.0
    line_pack: np.ndarray | None = None
    metrics: dict = field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "metrics", schedule_metrics(self))


def schedule_metrics(run: ScheduleRun) -> dict:
    """Per schedule period: the hold (the longest stretch with the delivery flow inside the band of
    ``tolerance`` about the target; shorter than ``min_hold_s`` it is a pass through the band and
    the period is not settled), its start after the change (the settling time), whether it
    lasts until at most ``lead_s`` before the next change (a controller that sees the schedule
    ahead starts the next change early: that lead is reported, and not counted against it when the
    run had ``preview``; without it, and for the last period, the hold must reach the change or the
    end), the largest error while held, the mean flow and power over the hold's last 30 minutes (nearest steady: the figures compared with the steady dispatch), and
    the period's energy. Over the run: energy, the volume delivered, the line pack's change from
    the start to the end (oil pumped in but not yet delivered; None without ``line_pack``), pressure violations (beyond MAOP at any discharge,
    below the minimum at any suction but the origin's), solve times and failed solves."""
    flow, t = run.outputs["delivery_flow"], run.t
    ends = np.append(run.schedule.times[1:], t[-1] + 1)
    periods = []
    for start, end, goal in zip(run.schedule.times, ends, run.schedule.flows):
        inside = (t >= start) & (t < end)
        if not inside.any():
            continue
        ok = np.abs(flow[inside] - goal) <= run.tolerance * goal
        times = t[inside]
        edges = np.diff(np.concatenate([[0], ok.astype(np.int8), [0]]))
        runs = list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)))
        # the hold is the longest stretch; passing through the band is not holding it
        a, b = max(runs, key=lambda r: r[1] - r[0]) if runs else (0, 0)
        if b - a == 0 or b - a < min(run.min_hold_s, len(times)):
            periods.append({"start": float(start), "flow": float(goal), "settling_s": float("inf"), "settled": False,
                            "lead_s": None, "error_held_pct": None, "power_held_kw": None, "flow_held": None,
                            "energy_kwh": float(run.outputs["power"][inside].sum() / 3600)})
            continue
        held_until = float(end) if b == len(times) else float(times[b])
        lead = float(end - held_until)
        last_period = end > t[-1]
        periods.append({"start": float(start), "flow": float(goal), "settling_s": float(times[a] - start),
                        "settled": bool(lead == 0 if last_period else lead <= (run.lead_s if run.preview else 0.0)),
                        "lead_s": lead,
                        "error_held_pct": float(100 * np.max(np.abs(flow[inside][a:b] - goal)) / goal),
                        "power_held_kw": float(np.mean(run.outputs["power"][inside][max(a, b - 1800):b])),
                        "flow_held": float(np.mean(flow[inside][max(a, b - 1800):b])),
                        "energy_kwh": float(run.outputs["power"][inside].sum() / 3600)})
    names = list(run.outputs)
    origin = signal(of_kind(names, DISCHARGE)[0]).station    # the line's first station: its suction is its tank's
    bounded_above, bounded_below = pressure_rows(names, origin)
    discharge = np.stack([run.outputs[names[i]] for i in bounded_above], axis=1)
    suction = np.stack([run.outputs[names[i]] for i in bounded_below], axis=1)
    over, under = discharge - run.maop, run.min_suction - suction
    times = np.array([s.time for s in run.stats]) * 1e3 if run.stats else np.zeros(1)
    return {
        "periods": periods,
        "all_settled": all(p["settled"] for p in periods),
        "mean_abs_error_pct": float(100 * np.mean(np.abs(flow - run.target) / run.target)),
        "energy_kwh": float(run.outputs["power"][:-1].sum() / 3600),  # each 1 s sample for the second after it
        "volume_m3": float(flow[:-1].sum() / 3600),
        "line_pack_change_m3": None if run.line_pack is None else float(run.line_pack[-1] - run.line_pack[0]),
        "maop_violation_s": int(np.sum(np.any(over > 0, axis=1))),
        "maop_worst_kpa": float(max(over.max(), 0.0)),
        "suction_violation_s": int(np.sum(np.any(under > 0, axis=1))),
        "suction_worst_kpa": float(max(under.max(), 0.0)),
        "solve_ms_p50": float(np.percentile(times, 50)),
        "solve_ms_p95": float(np.percentile(times, 95)),
        "failed_solves": int(sum(not s.success for s in run.stats)),
    }


def run_schedule(line, controller, schedule: Schedule, x0, duration: float, *, control_interval: int = 60,
                 tolerance: float = 0.01, lead_s: float = 600.0, preview: bool = False,
                 progress: bool = False) -> ScheduleRun:
    """Run ``controller`` on ``line`` (simulated at 1 s) over ``duration`` seconds of ``schedule``.

    The controller is called every ``control_interval`` seconds with the state and its reference
    window: ``controller.horizon + 1`` rows, one per control interval ahead, each the state ``x0``
    with the target flow in the delivery flow's column (a controller reads only that column).
    Without ``preview`` (the default) every row holds the current target: the controller learns of
    a change when it comes, as the operators' PI loop does; with it, the rows follow the schedule
    ahead and a controller may start a change early (its lead is reported). ``tolerance`` (relative) and ``lead_s`` are the
    settling band and the early start allowed before a change (see :func:`schedule_metrics`).

    Parameters
    ----------
    line : koopoc.pipeline.Pipeline
        The true line, simulated at 1 s whatever its own dt.
    controller : callable
        ``u = controller(x, reference)``, with ``horizon`` and, optionally, ``dt``, ``reset`` and
        ``stats`` (the protocol of :mod:`koopoc.mpc.base`).
    schedule : Schedule
    x0 : array_like (nx,)
        The line's state at the start.
    duration : float
        Seconds to run.
    control_interval : int
        Seconds between the controller's calls; equal to its ``dt`` where it has one.
    tolerance : float
        The settling band, relative to the target.
    lead_s : float
        The early start allowed before a change with ``preview``, s.
    preview : bool
        Show the controller the schedule ahead.
    progress : bool
        A progress bar over the control steps.

    Returns
    -------
    ScheduleRun
    """
    from tqdm.auto import tqdm

    check_positive(duration, "duration")
    check_positive(control_interval, "control_interval", integer=True)
    dt = getattr(controller, "dt", None)
    if dt is not None and abs(float(dt) - control_interval) > 1e-9:
        raise ArgumentError(f"control_interval: the controller works at {dt:g} s (its model's dt), got {control_interval} s")
    fine = line.with_dt(1.0)
    x = as_array(x0, "x0", (line.nx,))
    steps = int(round(control_interval))
    calls = int(np.ceil(duration / steps))
    horizon = int(getattr(controller, "horizon", 0))
    if hasattr(controller, "reset"):
        controller.reset()
    X, U, stats = [x[None, :]], [], []
    for c in tqdm(range(calls), disable=not progress, desc="schedule", leave=False):
        ahead = schedule.at(c * steps + steps * np.arange(horizon + 1) * preview)
        window = np.tile(x0, (horizon + 1, 1))
        window[:, line.flow_index] = ahead
        u = np.asarray(controller(x, window), dtype=float).reshape(-1)
        stats.append(getattr(controller, "stats", None) or SolveStats(0.0, 0, "ok", True))
        chunk = fine.simulate(x, np.tile(u, (steps, 1)))
        if not np.all(np.isfinite(chunk)):
            raise KoopocError(f"line: non-finite state at control step {c} under set points {u}")
        X.append(chunk[1:])
        U.append(u)
        x = chunk[-1]
    X = np.concatenate(X)[: int(duration) + 1]
    t = np.arange(len(X), dtype=float)
    return ScheduleRun(t=t, outputs=line.outputs(X), target=schedule.at(t), u=np.array(U), stats=tuple(stats),
                       schedule=schedule, control_interval=float(steps), maop=line.maop,
                       min_suction=line.min_suction, tolerance=tolerance, lead_s=float(lead_s), preview=bool(preview),
                       line_pack=line.line_pack(X) if hasattr(line, "line_pack") else None)
