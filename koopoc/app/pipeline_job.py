"""``koopoc run pipeline`` and ``koopoc train pipeline``: the historian (cached), its held-out days,
the model learned from it (shipped or trained), and the operator rule against Koopman MPC on the
true line for each schedule, beside the steady dispatch optimum, in one report."""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np

from typing import TYPE_CHECKING

from .. import __version__
from ..data.historian import by_lineup, read, timestamps
from ..defaults import DATA_CACHE, NUM_SHIFTS, NUM_SHIFTS_MIDDLE
from ..errors import KoopocError
from ..files import new_run_folder
from ..koopman import load
from ..koopman.evaluate import koopman_loss
from ..koopman.folder import record_files
from ..resources import cache_dir
from .control.lineups import LineupScheduleMPC, dispatch_lineups
from .control.rule import CommonFrequencyPI
from .control.schedule_mpc import ScheduleMPC
from .control.schedule_nmpc import ScheduleNMPC
from .dispatch import common_frequency, optimal, optimal_energy
from .names import pipeline_tags, stations_of
from .schedule import Schedule, run_schedule
from .synthesis import SYNTHESIS_VERSION, synthesize

if TYPE_CHECKING:      # the problem specs are the application's; the job only reads their fields
    from ..problem import PipelineProblem



def historian_frame(problem: PipelineProblem, cache=None):
    """The problem's historian as a frame: read from its path, or synthesized once and kept in
    ``cache`` (default: the data cache, :func:`koopoc.resources.cache_dir`)."""
    import pandas as pd

    cache = cache_dir() / DATA_CACHE if cache is None else cache
    spec = problem.historian
    if spec.path is not None:
        path = Path(spec.path)
        return pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path, dtype=str, keep_default_na=False)
    line = problem.line(1.0)
    key = json.dumps([problem.name, spec.hours, spec.seed, sorted(spec.synthesize.items()), repr(line),
                      [repr(s) for s in line.stations], line.params, __version__, SYNTHESIS_VERSION], default=str)
    path = Path(cache) / f"{problem.name}-historian-{hashlib.sha1(key.encode()).hexdigest()[:12]}.parquet"
    if path.exists():
        return pd.read_parquet(path)
    record = synthesize(line, hours=spec.hours, seed=spec.seed, **spec.synthesize)
    record.write(path)
    return record.frame


def historian_splits(problem: PipelineProblem, cache=None):
    """(train, validation, test) Trajectories of the problem's line-up: whole days of the
    historian in time order, each read (validated, repaired, resampled) on its own."""
    spec = problem.historian
    frame = historian_frame(problem, cache)
    tags = historian_tags(problem)
    day = timestamps(frame, spec.path or "historian", "time").dt.floor("D")  # refuses a bad timestamp
    days = sorted(day.dropna().unique())
    needed = sum(spec.days)
    if len(days) < needed:
        raise KoopocError(f"historian: expected at least {needed} days for the split {spec.days}, got {len(days)}")
    bounds = np.cumsum([0, *spec.days])
    lineup = tuple(spec.lineup or spec.inputs)
    splits = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        data = read(frame[day.isin(days[a:b])], states=list(spec.states), inputs=list(spec.inputs), tags=tags, dt=spec.dt)
        parts = by_lineup(data)
        if lineup not in parts:
            raise KoopocError(f"historian: no stretch of days {a}..{b - 1} runs the line-up {lineup}; "
                              f"found {sorted(parts)}")
        splits.append(parts[lineup])
    return tuple(splits)


def historian_tags(problem: PipelineProblem) -> dict:
    """The historian tag of each model state and input: the problem's, else the synthesizer's."""
    if problem.historian.tags is not None:
        return dict(problem.historian.tags)
    wanted = set(problem.historian.states) | set(problem.historian.inputs)
    return {tag: name for tag, name in pipeline_tags(problem.line(1.0)).items() if name in wanted}


def operating_limits(line) -> dict:
    """What operators know of their line and an advisor needs beside the model: each station's
    speed range, the MAOP and the minimum suction pressure."""
    return {"f_min": [s.f_min for s in line.stations], "f_max": [s.f_max for s in line.stations],
            "maop": line.maop, "min_suction": line.min_suction, "stations": [s.name for s in line.stations]}


def train_model(problem: PipelineProblem, folder, *, progress: bool = True, command: str = "") -> dict:
    """Train the problem's Deep Koopman model on the historian's training days, refit it if the
    problem says so, save it to ``folder`` with a model card; return the card."""
    from ..koopman import learner_class

    DeepKoopman = learner_class()

    train, val, test = historian_splits(problem)
    spec = problem.model
    training = dict(spec.training)
    Sp, T = training.get("num_shifts", NUM_SHIFTS), training.get("num_shifts_middle", NUM_SHIFTS_MIDDLE)
    start = time.perf_counter()
    deep = DeepKoopman(train.nx, train.nu, **spec.deep).fit(train, val, progress=progress, **training)
    wall = time.perf_counter() - start
    as_trained = {name: koopman_loss(deep.to_lifted(), d, Sp, T) for name, d in (("val", val), ("test", test))}
    if spec.refit:
        deep = deep.refit(train, keep_eigen_form=False)
    folder = Path(deep.save(folder))
    model = load(folder)
    card = {
        "problem": problem.name, "dt": problem.historian.dt,
        "data": {"historian": {k: v for k, v in vars(problem.historian).items()},
                 "samples": {"train": train.n_samples, "val": val.n_samples, "test": test.n_samples}},
        "settings": {"model": dict(spec.deep), "training": training, "refit": spec.refit},
        "training": {"wall_time_s": wall, **{k: v for k, v in deep.fit_info.items() if isinstance(v, (int, float, str))}},
        "metrics": {name: koopman_loss(model, d, Sp, T) for name, d in (("val", val), ("test", test))},
        "metrics_as_trained": as_trained,
        "scaling": "states standardised by the training days' mean and standard deviation, as in training",
        "limits": operating_limits(problem.line(1.0)),
        "tags": historian_tags(problem),
        "rebuild": command or f"koopoc train {problem.name} --out {folder}",
    }
    (folder / "card.json").write_text(json.dumps(card, indent=2, default=str))
    (folder / "CARD.md").write_text(_card_markdown(card))
    record_files(folder, ["card.json", "CARD.md"])
    return card


def _card_markdown(card: dict) -> str:
    m, t = card["metrics"], card["metrics_as_trained"]
    h = card["data"]["historian"]
    fmt = lambda d: f"{d['total']:.4f} (pred {d['pred']:.4f}, lin {d['lin']:.4f})"  # noqa: E731
    return "\n".join([
        f"# Model card: {card['problem']} Deep Koopman from the historian, dt = {card['dt']:g} s", "",
        f"Rebuild: `{card['rebuild']}`", "",
        "## Data", "",
        f"A {h['hours']:g} h historian synthesized with seed {h['seed']} (`kp.pipeline.synthesize`"
        + "".join(f", {k}={v!r}" for k, v in sorted((h.get("synthesize") or {}).items())) + "), read with "
        f"`kp.data.historian.read` at {h['dt']:g} s; whole days in time order: {h['days'][0]} train, {h['days'][1]} "
        f"validation, {h['days'][2]} test; only the stretches running line-up {h['lineup'] or h['inputs']}. "
        f"Samples: {card['data']['samples']}.", "",
        f"States: {h['states']}; inputs: {h['inputs']}.", "",
        "## Settings", "", f"model: `{card['settings']['model']}`", "", f"training: `{card['settings']['training']}`",
        f"; least-squares refit of A and B (dense) on the learned lift: {card['settings']['refit']}", "",
        "## Metrics (eq. 3.26 without the weight penalty; " + card["scaling"] + ")", "",
        f"- validation days: {fmt(m['val'])}; test days: {fmt(m['test'])}",
        f"- the network as trained, before the refit: validation {fmt(t['val'])}, test {fmt(t['test'])}",
        f"- training: {card['training']['wall_time_s']:.0f} s wall time on this machine, stopped by "
        f"{card['training'].get('stopped')}, best epoch {card['training'].get('best_epoch')}", ""])


def controllers(problem: PipelineProblem, models: dict, line, *, nmpc: bool = False) -> dict:
    """The operator rule and the Koopman schedule MPC, both at the model's dt: on the one model, or,
    with models for several line-ups ({running stations: model}), across line-ups from the
    dispatch table; with ``nmpc``, also NMPC on the line's own equations at the same interval,
    horizon and weights (every station running)."""
    dt = int(round(problem.historian.dt))
    options = dict(problem.mpc)
    horizon = options.pop("horizon")
    if len(models) == 1:
        koopman = ScheduleMPC.for_line(next(iter(models.values())), line, horizon, **options)
    else:
        table = dispatch_lineups(line, margin=options.get("pressure_margin", 0.0))
        koopman = LineupScheduleMPC.for_line(models, line, horizon, table, **options)
    out = {"operator rule (common-frequency PI)": CommonFrequencyPI(line.with_dt(float(dt)), dt=float(dt), **problem.rule),
           "Koopman MPC": koopman}
    if nmpc:
        weights = {k: options[k] for k in ("flow_weight", "move_weight", "spread_weight") if k in options}
        out["NMPC (the line's equations)"] = ScheduleNMPC(line, horizon, dt=float(dt), **weights)
    return out


def steady_references(line, flow: float) -> dict:
    """The dispatch optimum and the operator rule at steady state for ``flow``: power (kW) of each."""
    out = {"optimum_kw": optimal(line, flow).power}
    try:
        out["rule_kw"] = common_frequency(line, flow).power
    except KoopocError:
        out["rule_kw"] = None
    return out


def run(problem: PipelineProblem, out="runs", *, retrain: bool = False, nmpc: bool = False, progress: bool = True):
    """The whole job; returns (report path, results {scenario: {controller: ScheduleRun}}).
    ``nmpc`` adds NMPC on the line's equations (about a second per step at a 60-step horizon)."""
    from .plotting import schedule_figures

    folder = new_run_folder(out, problem.name)
    models, cards = {}, {}
    for i, (lineup_problem, shipped) in enumerate(problem.models()):
        if retrain or not shipped or not Path(shipped, "model.json").exists():
            model_folder = folder / ("model" if i == 0 else f"model-{i}")
            train_model(lineup_problem, model_folder, progress=progress)
        else:
            model_folder = Path(shipped)
        models[lineup_problem.running] = load(model_folder)
        card_path = Path(model_folder, "card.json")
        cards[model_folder] = json.loads(card_path.read_text()) if card_path.exists() else {}
    results, figures = {}, []
    for scenario in problem.scenarios:
        line = problem.line(1.0) if scenario.maop is None else problem.line(1.0, maop=scenario.maop)
        schedule = Schedule(scenario.times, scenario.flows)
        x0 = line.steady_state(common_frequency(line, scenario.start_flow).f)
        results[scenario.label] = {name: run_schedule(line, c, schedule, x0, scenario.duration,
                                                      control_interval=int(round(problem.historian.dt)),
                                                      preview=scenario.preview, progress=progress)
                                   for name, c in controllers(problem, models, line, nmpc=nmpc).items()}
        figures += schedule_figures(folder, scenario.label, results[scenario.label], line)
    report = _report(problem, cards, results, figures)
    (folder / "report.md").write_text(report)
    (folder / "metrics.json").write_text(json.dumps(
        {s: {c: r.metrics for c, r in runs.items()} for s, runs in results.items()}, indent=2, default=str))
    return folder / "report.md", results


def _signed(value) -> str:
    """A change to one decimal with its sign, +0.0 for what rounds to zero; "-" where there is none."""
    return "-" if value is None else f"{round(value, 1) + 0.0:+.1f}"


def _report(problem, cards, results, figures) -> str:
    lines = [f"# {problem.name}: operator rule against Koopman MPC on the true line", "", problem.description, ""]
    for model_folder, card in cards.items():
        lineup = card.get("data", {}).get("historian", {}).get("lineup") or problem.historian.inputs
        entry = f"- model `{model_folder}`, line-up {', '.join(s.station for s in stations_of(lineup, 'lineup'))}"
        if card:
            m = card["metrics"]
            entry += f": eq. 3.26 on held-out historian days, validation {m['val']['total']:.4f}, test {m['test']['total']:.4f}"
        lines.append(entry)
    restricted = [f"{s.label}: MAOP {s.maop:g} kPa" for s in problem.scenarios if s.maop is not None]
    if restricted:
        lines += ["", "Pressure restrictions: " + "; ".join(restricted) + "."]
    lines += ["", "Energy against the optimum at the same flows: the run's energy over what the steady dispatch "
              "optimum uses for the flow the run delivered, second by second (`kp.pipeline.dispatch.optimal_energy`: "
              "transients count). The steady optimum never changes the line pack; a run that ends on a line-up "
              "with higher pressures than it started on has oil pumped in and not yet delivered (line pack "
              "change), whose energy comes back when the pressures fall. A schedule that returns to its start "
              "compares like with like.", "",
              "| schedule | controller | all settled | settling per change (s) | mean error % | energy kWh | "
              "delivered m3 | line pack change m3 | above optimum at the same flows % | MAOP s | suction s | "
              "solve p50 / p95 ms | failed |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    lines_of = {label: problem.line(1.0, maop=next(iter(runs.values())).maop) for label, runs in results.items()}
    for label, runs in results.items():
        line, optima = lines_of[label], {}
        for name, run in runs.items():
            m = run.metrics
            settle = ", ".join(f"{p['settling_s']:.0f}" for p in m["periods"])
            try:
                above = f"{100 * (m['energy_kwh'] / optimal_energy(line, run.outputs['delivery_flow'][:-1], cache=optima) - 1):.2f}"
            except KoopocError:     # the run delivered a flow no line-up carries within the limits
                above = "-"
            lines.append(f"| {label} | {name} | {m['all_settled']} | {settle} | {m['mean_abs_error_pct']:.3f} | "
                         f"{m['energy_kwh']:.0f} | {m['volume_m3']:.0f} | {_signed(m['line_pack_change_m3'])} | {above} | "
                         f"{m['maop_violation_s']} | {m['suction_violation_s']} | "
                         f"{m['solve_ms_p50']:.2f} / {m['solve_ms_p95']:.2f} | {m['failed_solves']} |")
    lines += ["", "Power over the last 30 minutes of each target's hold, against the steady dispatch at the flow held "
              "then (kW; the optimum may stop stations, the rule runs them all at one speed):", "",
              "| schedule | controller | target | held flow | held power | optimum | rule | above optimum % | below rule % |",
              "|---|---|---|---|---|---|---|---|---|"]
    for label, runs in results.items():
        line = lines_of[label]
        for name, run in runs.items():
            for p in run.metrics["periods"]:
                if p["flow_held"] is None:
                    continue
                ref = steady_references(line, p["flow_held"])
                rule, held = ref["rule_kw"], p["power_held_kw"]
                rule_cell = "-" if rule is None else f"{rule:.0f}"
                below_rule = "-" if rule is None else f"{100 * (1 - held / rule):.2f}"
                lines.append(f"| {label} | {name} | {p['flow']:.0f} | {p['flow_held']:.1f} | {held:.0f} | "
                             f"{ref['optimum_kw']:.0f} | {rule_cell} | {100 * (held / ref['optimum_kw'] - 1):.2f} | "
                             f"{below_rule} |")
    lines += [""] + [f"![{f.stem}]({f.name})" for f in figures] + [""]
    return "\n".join(lines)
