"""Synthetic pipeline historian: what a SCADA historian records from a line run by its operators.

The simulator stands in for the line (the real SCADA data is not public). Operators follow a
delivery schedule with the common-frequency PI rule, trim single stations now and then, and answer
a station trip by cutting the flow to what the remaining line-up carries safely and running it on
the dispatch plan for that line-up until the station restarts. The record then gets what real
historians have: sensor noise, dropouts, stuck sensors, an outage with no rows, repeated rows and
rows out of order. Every injected fault is listed in :attr:`Historian.faults`, so that tests and
users can check what :func:`koopoc.data.historian.read` made of each one.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ArgumentError, KoopocError, check_positive
from .control.rule import CommonFrequencyPI
from .dispatch import common_frequency, deliverable_range, optimal
from .line import Pipeline
from .names import DISCHARGE, FLOW, POWER, SETPOINT, SUCTION, pipeline_tags, signal

SYNTHESIS_VERSION = 4  # bumped whenever the same seed would give another record (cache keys use it)


NOISE = {FLOW: 1.5, SUCTION: 4.0, DISCHARGE: 6.0, POWER: 8.0}  # sensor standard deviations


@dataclass(frozen=True)
class Historian:
    """A synthesized historian: ``frame`` as written (with faults), ``clean`` the noise- and
    fault-free record on the same 1 s grid, ``faults`` the injected faults (dicts with ``kind``,
    ``tag`` where one, ``start`` and ``end`` timestamps or ``rows``), ``tags`` the tag map.

    Parameters
    ----------
    frame : pandas.DataFrame
        The record as written, with faults.
    clean : pandas.DataFrame
        The record without noise and faults, on the same 1 s grid.
    faults : list of dict
        The injected faults.
    tags : dict
        Tag -> model name.
    """

    frame: object
    clean: object
    faults: tuple
    tags: dict

    def write(self, path) -> Path:
        """Write ``frame`` as CSV or Parquet, chosen by the suffix (.csv, .parquet).

        Parameters
        ----------
        path : str or Path
            A ``.csv`` or ``.parquet`` file.

        Returns
        -------
        Path
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix == ".csv":
            self.frame.to_csv(path, index=False)
        elif path.suffix == ".parquet":
            self.frame.to_parquet(path, index=False)
        else:
            raise ArgumentError(f"path: expected a .csv or .parquet file name, got {path.name!r}")
        return path


def synthesize(line=None, *, hours: float = 24.0, seed: int = 0, start="2026-03-01T00:00:00Z",
               schedule_hours=(2.0, 6.0), flow_range=None, decision_interval: int = 10,
               trims_per_hour: float = 1.0, trips_per_day: float = 1.5, lineup_table: bool = False,
               faults: bool = True, path=None) -> Historian:
    """Run the line under operators for ``hours`` and record it at 1 Hz.

    Parameters
    ----------
    line : koopoc.pipeline.Pipeline, optional
        Default the five-station line. Sampled at 1 s whatever its own dt.
    hours : float
        Hours to record.
    seed : int
        Every random choice (schedule, trims, trips, noise, faults) follows it.
    start : str
        The first timestamp (ISO 8601, UTC).
    schedule_hours : (float, float)
        Each schedule target holds for a uniform draw from this range.
    flow_range : (float, float), optional
        Schedule targets (m^3/h); default the range the common-frequency rule covers with all
        stations running, less 3 % at each end.
    decision_interval : int
        Seconds between the operators' (and their PI loop's) set-point updates.
    trims_per_hour, trips_per_day : float
        Poisson rates of single-station trims (+-1..3 Hz about the common frequency, for 10-60 min)
        and of trips (10-40 min down). Only stations whose outage leaves a safe flow trip.
    lineup_table : bool
        Operators who, at each schedule change, look up the cheapest line-up for the new target
        (:func:`koopoc.pipeline.dispatch.optimal`) and, when it stops stations, run its speeds with one PI
        correction on all running stations and the same single-station trims (no trips then); with
        every station in the line-up they run the rule. Without it (default) every station always runs.
    faults : bool
        Add noise, dropouts, stuck sensors, an outage, repeated and out-of-order rows.
    path : str or Path, optional
        Also write the record there (.csv or .parquet).

    Examples
    --------
    >>> import koopoc as kp
    >>> record = kp.pipeline.synthesize(hours=0.5, seed=1)
    >>> record.frame.shape[1], sorted({f["kind"] for f in record.faults})[:2]
    (24, ['dropout', 'duplicate'])
    """
    import pandas as pd


    check_positive(hours, "hours")
    check_positive(decision_interval, "decision_interval", integer=True)
    line = Pipeline(1.0) if line is None else line.with_dt(1.0)
    rng = np.random.default_rng(seed)
    names = [s.name for s in line.stations]
    n, steps = line.n_stations, int(round(decision_interval))
    chunks = int(np.ceil(hours * 3600 / steps))
    if flow_range is None:
        flow_range = (_common_flow(line, max) * 1.03, _common_flow(line, min) * 0.97)
    outage_ranges = {}
    for j, name in enumerate(names):
        try:
            outage_ranges[j] = deliverable_range(line, [m for m in names if m != name])
        except KoopocError:
            pass  # losing this station leaves no safe flow: the line would shut down, not simulated

    rule = CommonFrequencyPI(line, dt=decision_interval)
    target = rng.uniform(*flow_range)
    plan, plan_rule = None, None  # a partial line-up's speeds from the table, and its PI correction

    def look_up(flow):
        """The table's line-up for ``flow``: (speeds, PI) when it stops stations, else (None, None)."""
        best = optimal(line, flow).f
        if np.all(best > 0):
            return None, None
        running = [m for m, f in zip(names, best) if f > 0]
        return best, CommonFrequencyPI(line, dt=decision_interval, running=running,
                                       initial_frequency=float(np.mean(best[best > 0])))

    if lineup_table:
        plan, plan_rule = look_up(target)
    x = line.steady_state(common_frequency(line, target).f if plan is None else plan)
    next_change = rng.uniform(*schedule_hours) * 3600
    trim = np.zeros(n)
    trim_end = trip_end = -1.0
    tripped, trip_plan = None, None
    events = []
    def trims(t, running, start=True):
        """Single-station trims: Poisson starts (where ``start``) on one of ``running`` (indices),
        +-1..3 Hz for 10-60 min."""
        nonlocal trim, trim_end
        if start and t >= trim_end and rng.random() < trims_per_hour * steps / 3600:
            trim = np.zeros(n)
            trim[rng.integers(n) if len(running) == n else rng.choice(running)] = rng.choice([-3, -2, -1, 1, 2, 3])
            trim_end = t + rng.uniform(600, 3600)
        if t >= trim_end:
            trim = np.zeros(n)
        return trim

    def operators(t, x):
        """Every station in the line-up: trips, trims and the common-frequency rule."""
        nonlocal tripped, trip_end, trip_plan
        if tripped is None and outage_ranges and rng.random() < trips_per_day * steps / 86400:
            tripped = int(rng.choice(list(outage_ranges)))
            trip_end = t + rng.uniform(600, 2400)
            lo, hi = outage_ranges[tripped]
            safe = float(np.clip(target, lo * 1.02, hi * 0.98))
            others = [m for m in names if m != names[tripped]]
            trip_plan = optimal(line, safe, lineups=[others]).f
            events.append({"kind": "trip", "station": names[tripped], "start": t, "end": trip_end})
        if tripped is not None and t >= trip_end:
            running = np.flatnonzero(trip_plan)
            tripped = None
            # back on the rule from where the other stations run: the restarted one joins them
            rule.reset(frequency=float(np.clip(trip_plan[running].mean(), rule.f_low, rule.f_high)))
        trims(t, range(n), start=tripped is None)
        if tripped is not None:
            u = trip_plan
        else:
            reference = x.copy()
            reference[line.flow_index] = target
            common = rule(x, reference)
            u = np.clip(common + trim, [s.f_min for s in line.stations], [s.f_max for s in line.stations])
        return u

    simulate = _chunk_simulator(line, steps)
    X, U, targets = [], [], []
    for c in range(chunks):
        t = c * steps
        if t >= next_change:
            target = rng.uniform(*flow_range)
            next_change = t + rng.uniform(*schedule_hours) * 3600
            if lineup_table and tripped is None:
                was = plan
                plan, plan_rule = look_up(target)
                if plan is None and was is not None:   # back to every station: the rule, bumplessly
                    rule.reset(frequency=float(np.clip(np.mean(was[was > 0]), rule.f_low, rule.f_high)))
                if (plan is None) != (was is None) or (plan is not None and np.any((plan > 0) != (was > 0))):
                    events.append({"kind": "lineup", "running": [m for m, f in zip(names, plan if plan is not None
                                                                                   else np.ones(n)) if f > 0],
                                   "start": t, "end": t})
        if plan is not None:
            reference = x.copy()
            reference[line.flow_index] = target
            correction = plan_rule(x, reference) - plan_rule.initial_frequency + trims(t, np.flatnonzero(plan > 0))
            u = np.where(plan > 0, np.clip(plan + correction, [s.f_min for s in line.stations],
                                           [s.f_max for s in line.stations]), 0.0)
        else:
            u = operators(t, x)
        U_chunk = np.tile(u, (steps, 1))
        X_chunk = simulate(x, U_chunk)
        X.append(X_chunk[:-1])
        U.append(U_chunk)
        targets.append(np.full(steps, target))
        x = X_chunk[-1]
    X, U = np.concatenate(X)[: int(hours * 3600)], np.concatenate(U)[: int(hours * 3600)]
    outputs = line.outputs(X)
    tags = pipeline_tags(line)
    times = pd.Timestamp(start) + pd.to_timedelta(np.arange(len(X)), unit="s")
    clean = pd.DataFrame({"time": times})
    for tag, name in tags.items():
        what = signal(name)
        clean[tag] = U[:, names.index(what.station)] if what.kind == SETPOINT else outputs[name]
    clean["SCHEDULE_FLOW"] = np.concatenate(targets)[: len(X)]
    fault_list = [dict(e, start=times[int(e["start"])] if e["start"] < len(X) else times[-1],
                       end=times[min(int(e["end"]), len(X) - 1)]) for e in events]
    frame = clean.copy()
    if faults:
        frame, injected = _inject_faults(frame, tags, rng)
        fault_list += injected
    frame["time"] = frame["time"].dt.strftime("%Y-%m-%dT%H:%M:%SZ")
    record = Historian(frame=frame, clean=clean, faults=tuple(fault_list), tags=tags)
    if path is not None:
        record.write(path)
    return record


def _chunk_simulator(line, steps: int):
    """``line.simulate(x, U)`` for U (steps, nu), the same rollout Function evaluated in place on
    fixed arrays (a third of the time of a call that converts its arguments and result)."""
    buffer, evaluate = line.rollout_function(steps).buffer()
    x_in, u_in, x_out = np.zeros(line.nx), np.zeros((steps, line.nu)), np.zeros((steps, line.nx))
    for i, a in enumerate((x_in, u_in)):   # row-major (steps, n) is CasADi's column-major (n, steps)
        buffer.set_arg(i, memoryview(a))
    buffer.set_res(0, memoryview(x_out))

    def simulate(x, U, buffer=buffer):   # the buffer lives as long as this function
        x_in[:], u_in[:] = x, U
        evaluate()
        return np.vstack([x_in, x_out])
    return simulate


def _common_flow(line, pick) -> float:
    """The flow with every station at one speed: ``pick`` (max, min) of their f_min (f_max) values."""
    speed = pick(s.f_min for s in line.stations) if pick is max else pick(s.f_max for s in line.stations)
    return float(line.outputs(line.steady_state([speed] * line.n_stations))["delivery_flow"])


def _inject_faults(frame, tags, rng):
    """Noise on every measurement, then the faults; returns the faulty frame and the fault list."""
    measured = [t for t, name in tags.items() if signal(name).kind != SETPOINT]
    rows = len(frame)
    out = frame.copy()
    for tag in measured:
        out[tag] = out[tag] + rng.normal(0.0, NOISE[signal(tags[tag]).kind], rows)
    faults = []
    hours = rows / 3600
    # dropouts: a few seconds of NaN in one tag
    for _ in range(max(1, int(round(20 * hours)))):
        tag, k = rng.choice(measured), int(rng.integers(0, rows - 5))
        length = int(rng.integers(1, 5))
        out.loc[k:k + length - 1, tag] = np.nan
        faults.append({"kind": "dropout", "tag": tag, "start": frame["time"][k],
                       "end": frame["time"][k + length - 1]})
    # stuck sensors: one tag frozen at its last reading for 5-20 min
    for _ in range(max(1, int(round(hours / 12)))):
        tag, length = rng.choice(measured), int(rng.integers(300, 1200))
        k = int(rng.integers(1, max(2, rows - length)))
        length = min(length, rows - k)
        out.loc[k:k + length - 1, tag] = out.loc[k - 1, tag]
        faults.append({"kind": "stuck", "tag": tag, "start": frame["time"][k],
                       "end": frame["time"][k + length - 1]})
    # an outage: the historian wrote no rows for 2-10 min
    if rows > 3600:
        length = int(rng.integers(120, 600))
        k = int(rng.integers(600, rows - length - 600))
        faults.append({"kind": "outage", "start": frame["time"][k], "end": frame["time"][k + length - 1]})
        out = out.drop(index=range(k, k + length))
    out = out.reset_index(drop=True)
    # repeated rows (re-sent), then neighbouring rows swapped (late arrivals)
    repeat = rng.choice(len(out), size=max(1, len(out) // 500), replace=False)
    faults.append({"kind": "duplicate", "rows": len(repeat)})
    out = out.loc[np.sort(np.concatenate([np.arange(len(out)), repeat]))].reset_index(drop=True)
    swap = 2 * rng.choice((len(out) - 1) // 2, size=max(1, len(out) // 1000), replace=False)  # disjoint pairs
    order = np.arange(len(out))
    order[swap], order[swap + 1] = order[swap + 1], order[swap]
    faults.append({"kind": "out_of_order", "rows": len(swap)})
    return out.iloc[order].reset_index(drop=True), faults
