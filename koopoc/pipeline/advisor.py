"""``koopoc advise``: recommended speed set points for the next horizon, from a model learned from
the historian, the recent historian and the delivery schedule. Advisory only: it writes files and
prints a table, and talks to no control system.

The latest clean stretch of the historian gives the line's state and the set points in force; the
schedule MPC (:class:`koopoc.pipeline.ScheduleMPC`) plans the running stations' set points over its
horizon within the speed ranges, the MAOP and the minimum suction, and the model predicts the
flow, pressures and power that plan gives. A schedule above what the model says the line can
carry, a historian too stale or too short, a tag the model needs that the historian lacks, or a
line-up the model was not learned for, each stops it with a message saying what to do. Given a
model for each of several line-ups (``koopoc train pipeline`` writes them), it plans on the one
learned for the line-up in force.
"""
from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..defaults import PRESSURE_MARGIN
from ..errors import ArgumentError, FileError, KoopocError, SolverError, check_positive
from ..koopman import load
from .control.schedule_mpc import ScheduleMPC
from .names import DISCHARGE, SUCTION, StationNames, of_kind, pressure_rows, stations_of
from .schedule import Schedule


@dataclass(frozen=True)
class Advice:
    """The plan: ``times`` (ISO 8601, the start of each control interval), ``setpoints``
    (horizon, nu) in Hz, ``predicted`` {state name: (horizon + 1,) from now}, the flow targets, the
    highest flow the model says the running line-up carries, the time of the state it starts from,
    the folder of the model it planned on, and ``warnings``: one per schedule entry, inside the
    horizon or beyond it, whose target is above that flow (its time, target and the highest
    achievable flow). Made by :func:`advise`.

    Parameters
    ----------
    times : list of str
        The start of each control interval, ISO 8601.
    setpoints : ndarray (horizon, nu)
        The planned set points, Hz (0 for a stopped station).
    predicted : dict
        State name -> (horizon + 1,) values the model predicts from now under the plan.
    targets : ndarray (horizon,)
        The schedule's flow target in each interval, m^3/h.
    input_names : tuple of str
        The model's inputs, the columns of ``setpoints``.
    capacity : float
        The highest flow the model says the running line-up carries within the limits, m^3/h.
    as_of : str
        The time of the historian sample the plan starts from, ISO 8601.
    model_folder : str
        The model the plan was made on.
    warnings : tuple of dict
        The schedule entries above ``capacity``.
    """

    times: list
    setpoints: np.ndarray
    predicted: dict
    targets: np.ndarray
    input_names: tuple
    capacity: float
    as_of: str
    model_folder: str = ""
    warnings: tuple = ()

    def table(self) -> str:
        """A plain-text table, one row per control interval."""
        names = [n for n in self.predicted if n in ("delivery_flow", "power")]
        head = ["time", "target"] + [n for n in self.input_names] + [f"pred {n}" for n in names] + ["max Pd", "min Ps"]
        rows = [head]
        discharge, suction = of_kind(self.predicted, DISCHARGE), of_kind(self.predicted, SUCTION)
        for k, t in enumerate(self.times):
            row = [t, f"{self.targets[k]:.0f}"] + [f"{v:.2f}" for v in self.setpoints[k]]
            row += [f"{self.predicted[n][k + 1]:.1f}" for n in names]
            row += [f"{max(self.predicted[n][k + 1] for n in discharge):.0f}" if discharge else "-",
                    f"{min(self.predicted[n][k + 1] for n in suction):.0f}" if suction else "-"]
            rows.append(row)
        widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
        return "\n".join("  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows)

    def save(self, folder) -> list[Path]:
        """Write advice.csv, advice.json and advice.png.

        Parameters
        ----------
        folder : str or Path
            Made if missing.

        Returns
        -------
        list of Path
            The files written.
        """
        import pandas as pd

        from .plotting import plot_advice

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        frame = pd.DataFrame({"time": self.times, "target_flow": self.targets,
                              **{n: self.setpoints[:, j] for j, n in enumerate(self.input_names)},
                              **{f"predicted_{n}": v[1:] for n, v in self.predicted.items()}})
        paths = [folder / "advice.csv", folder / "advice.json", folder / "advice.png"]
        frame.to_csv(paths[0], index=False)
        paths[1].write_text(json.dumps({"as_of": self.as_of, "model_folder": self.model_folder, "capacity_m3h": self.capacity,
                                        "advisory_only": True, "warnings": list(self.warnings),
                                        "rows": frame.to_dict(orient="records")}, indent=2))
        fig = plot_advice(self)
        fig.savefig(paths[2], dpi=110)
        return paths


def model_capacity(model, z0, f_min, f_max, running, maop, min_suction, steps: int, margin: float = 0.0) -> float:
    """The highest delivery flow the model predicts ``steps`` intervals ahead from ``z0`` under
    constant set points within the speed ranges whose predicted pressures stay within the MAOP and
    the minimum suction all along, and ``margin`` (kPa) inside them at the end, where the flow is
    read (the line may start inside the margin): a linear programme on the lifted model."""
    from scipy.optimize import linprog

    names = list(model.state_names)
    # the first station's suction is its origin tank's: not bounded
    discharge, suction = pressure_rows(names, origin=stations_of(model.input_names, "model")[0])
    A, B, C = model.A, model.B, model.C
    y = np.asarray(model.lift(z0), dtype=float)
    gain = np.zeros((model.k, model.nu))
    rows_ub, rhs_ub = [], []
    for step in range(steps):
        y = A @ y
        gain = A @ gain + B
        inside = margin if step == steps - 1 else 0.0
        for i in sorted(discharge + suction):
            row = C[i] @ gain
            if i in discharge:
                rows_ub.append(row)
                rhs_ub.append(maop - inside - (C[i] @ y))
            else:
                rows_ub.append(-row)
                rhs_ub.append((C[i] @ y) - min_suction - inside)
    flow = names.index("delivery_flow")
    objective = -(C[flow] @ gain)
    bounds = [(lo, hi) if on else (0.0, 0.0) for lo, hi, on in zip(f_min, f_max, running)]
    result = linprog(objective, A_ub=np.array(rows_ub) if rows_ub else None, b_ub=np.array(rhs_ub) if rhs_ub else None,
                     bounds=bounds, method="highs")
    if not result.success:
        raise KoopocError(f"advice: no constant set points keep the model's predicted pressures within the MAOP "
                          f"({maop} kPa) and the minimum suction ({min_suction} kPa) over {steps} intervals "
                          f"({result.message}); the line is at or past a limit now")
    return float(C[flow] @ y - result.fun)


def models_by_lineup(model_folder) -> dict:
    """{running stations' inputs (sorted tuple): (folder, LiftedModel, card)} for one model folder or
    several; several must share states, inputs, dt and historian tags, one per line-up."""
    folders = [Path(model_folder)] if isinstance(model_folder, (str, os.PathLike)) else [Path(f) for f in model_folder]
    if not folders:
        raise ArgumentError("model_folder: expected a model folder or a list of them, got an empty list")
    out = {}
    for folder in folders:
        model = load(folder)
        card = json.loads((folder / "card.json").read_text()) if (folder / "card.json").exists() else {}
        if out:
            first_folder, first, first_card = next(iter(out.values()))
            for what in ("state_names", "input_names", "dt"):
                if getattr(model, what) != getattr(first, what):
                    raise ArgumentError(f"model_folder: {folder} has {what} {getattr(model, what)}, {first_folder} has "
                                        f"{getattr(first, what)}; models given together must differ only in their line-up")
            if card.get("tags") != first_card.get("tags"):
                raise ArgumentError(f"model_folder: {folder} reads other historian tags than {first_folder}; models "
                                    "given together must read the same historian")
        lineup = tuple(sorted(card.get("data", {}).get("historian", {}).get("lineup") or model.input_names))
        if lineup in out:
            raise ArgumentError(f"model_folder: {out[lineup][0]} and {folder} were both learned for running {list(lineup)}; "
                                "give one model per line-up")
        out[lineup] = (folder, model, card)
    return out


def advise(model_folder, historian, schedule, *, now=None, tags=None, limits=None, lineup=None, max_age: float = 300.0,
           min_history: int = 10, horizon: int | None = None, pressure_margin: float = PRESSURE_MARGIN,
           options: dict | None = None, time_column: str = "time", time_zone: str | None = None) -> Advice:
    """Recommended set points for the next horizon (see the module docstring).

    Parameters
    ----------
    model_folder : str, Path or a sequence of them
        A model learned from the historian, with its card (``koopoc train pipeline``): the card gives
        the historian tags and the operating limits unless ``tags`` / ``limits`` are passed. Several
        folders: models of the same states and inputs for different line-ups; the advice uses the
        one learned for the line-up in force.
    historian : str, Path or DataFrame
        The recent historian (CSV or Parquet), at least ``min_history`` clean control intervals.
    schedule : Schedule, str or Path
        Delivery flow targets; a file's times are ISO 8601 timestamps (or seconds from ``now``).
    now : str, optional
        The time the advice is for (ISO 8601); default the historian's last timestamp. The
        historian's newest clean sample must be at most ``max_age`` seconds older.
    tags : dict, optional
        Historian tag -> model name; default the model card's.
    limits : dict, optional
        ``f_min``, ``f_max`` (per station, Hz), ``maop`` and ``min_suction`` (kPa); default the
        model card's.
    lineup : sequence of str, optional
        Running stations; default those whose latest set point is not 0.
    max_age : float
        The oldest the historian's newest clean sample may be, seconds before ``now``.
    min_history : int
        The fewest clean control intervals the latest stretch of the historian must hold.
    time_column, time_zone : str, optional
        The historian's time column (default "time") and the zone of times written without one
        (see :func:`koopoc.data.historian.read`).
    pressure_margin : float
        kPa the plan keeps inside the MAOP and the minimum suction, and the capacity it reports is
        what the line carries within them (default :data:`PRESSURE_MARGIN`).
    horizon, options : optional
        The MPC's horizon (default 60) and further :class:`~koopoc.pipeline.ScheduleMPC` options.
    """
    import pandas as pd

    from ..data.historian import read

    check_positive(max_age, "max_age")
    check_positive(min_history, "min_history", integer=True)
    if not pressure_margin >= 0:
        raise ArgumentError(f"pressure_margin: expected kPa >= 0, got {pressure_margin}")
    by_lineup = models_by_lineup(model_folder)
    folder, model, card = next(iter(by_lineup.values()))
    tags = tags if tags is not None else card.get("tags")
    if tags is None:
        raise FileError(f"model: {folder} has no card with the historian tags; pass tags=")
    needed = set(model.state_names) | set(model.input_names)
    tags = {t: n for t, n in tags.items() if n in needed}
    missing = sorted(needed - set(tags.values()))
    if missing:
        raise ArgumentError(f"tags: no historian tag is mapped to {missing}, which the model needs")
    data = read(historian, states=list(model.state_names), inputs=list(model.input_names), tags=tags, dt=model.dt,
                min_steps=1, time=time_column, time_zone=time_zone)
    pieces = data.meta["historian"]["pieces"]
    last_piece = pieces[-1]
    steps = last_piece["steps"]
    if steps < min_history:
        raise KoopocError(f"historian: its latest clean stretch has {steps} intervals of {model.dt:g} s (from "
                          f"{last_piece['start']} to {last_piece['end']}); the advisor needs at least {min_history}")
    as_of = pd.Timestamp(last_piece["end"])
    now_ts = as_of if now is None else pd.Timestamp(now)
    if now_ts.tzinfo is None:
        now_ts = now_ts.tz_localize("UTC")
    age = (now_ts - as_of).total_seconds()
    if age < 0:
        raise KoopocError(f"now: {now_ts.isoformat()} is before the historian's newest clean sample "
                          f"({as_of.isoformat()}); expected a time at or after it")
    if age > max_age:
        raise KoopocError(f"historian: its newest clean sample is from {as_of.isoformat()}, {age:.0f} s before "
                          f"{now_ts.isoformat()}; the advisor needs one at most {max_age:.0f} s old")
    z0, last_u = data.x_list[-1][-1], data.u_list[-1][-1]  # set points in force: the last step's
    stations = [s.station for s in stations_of(model.input_names, "model")]
    running = [s for s, setpoint in zip(stations, last_u) if setpoint != 0] if lineup is None else list(lineup)
    in_force = tuple(sorted(StationNames(s).setpoint for s in running))
    if in_force not in by_lineup:
        known = "; ".join(f"{f}: {list(k)}" for k, (f, _, _) in by_lineup.items())
        raise KoopocError(f"lineup: the line runs {list(in_force)}; the models given were learned for running {known}. "
                          "Pass a model learned for this line-up (koopoc train pipeline writes one per line-up of "
                          "the problem), or --lineup if the historian's set points mislead")
    folder, model, card = by_lineup[in_force]
    limits = limits if limits is not None else card.get("limits")
    if limits is None:
        raise FileError(f"model: {folder} has no card with the operating limits; pass limits=")
    if not isinstance(schedule, Schedule):
        schedule = Schedule.from_csv(schedule, now=now_ts)
    N = 60 if horizon is None else int(horizon)
    on = np.array([s in running for s in stations])
    capacity = model_capacity(model, z0, limits["f_min"], limits["f_max"], on, limits["maop"], limits["min_suction"], N,
                              margin=pressure_margin)
    targets = schedule.at(np.arange(N + 1) * model.dt)
    # every change the schedule shows, also past the horizon, that the line-up cannot carry
    beyond = [{"time": (now_ts + pd.Timedelta(seconds=float(t))).strftime("%Y-%m-%dT%H:%M:%SZ"),
               "target_m3h": float(f), "achievable_m3h": float(capacity), "in_horizon": bool(t <= N * model.dt)}
              for t, f in zip(schedule.times, schedule.flows) if f > capacity * 1.001]
    for w in beyond:
        warnings.warn(f"schedule: the target of {w['target_m3h']:.0f} m3/h from {w['time']} is above what the "
                      f"line carries with stations {running} running: at most {w['achievable_m3h']:.0f} m3/h "
                      "(the model's estimate)", stacklevel=2)
    if np.max(targets) > capacity * 1.001:
        raise ArgumentError(f"schedule: a target of {np.max(targets):.0f} m3/h is above what the line carries within its "
                            f"limits, {pressure_margin:g} kPa inside them within the horizon, with stations {running} "
                            f"running: at most {capacity:.0f} m3/h (the model's estimate)")
    mpc = ScheduleMPC(model, N, f_min=limits["f_min"], f_max=limits["f_max"], maop=limits["maop"],
                      min_suction=limits["min_suction"], running=running, pressure_margin=pressure_margin,
                      **(options or {}))
    mpc.reset(setpoints=last_u)
    window = np.zeros((N + 1, model.nx))
    window[:, mpc.flow] = targets
    mpc(z0, window)
    if not mpc.stats.success:
        raise SolverError(f"advice: the MPC's QP failed ({mpc.stats.status}); no advice")
    plan = np.where(on, mpc.plan, 0.0)
    Z = model.predict(z0, plan)
    times = [(now_ts + pd.Timedelta(seconds=float(k * model.dt))).strftime("%Y-%m-%dT%H:%M:%SZ") for k in range(N)]
    return Advice(times=times, setpoints=plan, predicted={n: Z[:, i] for i, n in enumerate(model.state_names)},
                  targets=targets[:N], input_names=tuple(model.input_names), capacity=capacity,
                  as_of=as_of.strftime("%Y-%m-%dT%H:%M:%SZ"), model_folder=str(folder), warnings=tuple(beyond))
