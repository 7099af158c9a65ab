"""``koopoc run pipeline`` and ``koopoc train pipeline``: the historian (cached), its held-out days,
the model learned from it (shipped or trained), and the operator rule against Koopman MPC on the
true line for each schedule, beside the steady dispatch optimum, in one report."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..data.historian import by_lineup, read, timestamps
from ..errors import KoopocError
from ..koopman import load
from ..koopman.evaluate import koopman_loss
from ..pipeline.control.lineups import LineupScheduleMPC, dispatch_lineups
from ..pipeline.control.rule import CommonFrequencyPI
from ..pipeline.control.schedule_mpc import ScheduleMPC
from ..pipeline.control.schedule_nmpc import ScheduleNMPC
from ..pipeline.dispatch import common_frequency, optimal, optimal_energy
from ..pipeline.names import pipeline_tags, stations_of
from ..pipeline.schedule import Schedule, run_schedule
from ..problem import PipelineProblem
from .cache import historian_frame
from .cards import shifts, training_record, write_card
from .folders import run_folder
from .selection import PIPELINE_GROUPS, choose
from .training import train_lifts

RULE, KOOPMAN, NMPC_LABEL = "operator rule (common-frequency PI)", "Koopman MPC", "NMPC (the line's equations)"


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
    """Train the problem's Deep Koopman model on the historian's training days (the one training
    path, :func:`koopoc.app.training.train_lifts`), refit it (dense) if the problem says so, save
    it to ``folder`` with a model card; return the card."""
    train, val, test = historian_splits(problem)
    spec = problem.model
    training = dict(spec.training)
    Sp, T = shifts(training)
    lift, = train_lifts(spec, train, val, folder, training=training, refit_options={"keep_eigen_form": False},
                        progress=progress, keep_as_trained=True)
    as_trained = {name: koopman_loss(lift.as_trained, d, Sp, T) for name, d in (("val", val), ("test", test))}
    model = load(lift.folder)
    card = {
        "problem": problem.name, "dt": problem.historian.dt,
        "data": {"historian": {k: v for k, v in vars(problem.historian).items()},
                 "samples": {"train": train.n_samples, "val": val.n_samples, "test": test.n_samples}},
        "settings": {"model": dict(spec.deep), "training": training, "refit": spec.refit},
        "training": training_record(lift.wall_time_s, lift.model.fit_info),
        "metrics": {name: koopman_loss(model, d, Sp, T) for name, d in (("val", val), ("test", test))},
        "metrics_as_trained": as_trained,
        "scaling": "states standardised by the training days' mean and standard deviation, as in training",
        "limits": operating_limits(problem.line(1.0)),
        "tags": historian_tags(problem),
        "rebuild": command or f"koopoc train {problem.name} --out {folder}",
    }
    return write_card(lift.folder, card)


def controller_labels(nmpc: bool = True) -> dict:
    """{label: kind} of the controllers a pipeline run can compare (NMPC only with ``nmpc``)."""
    return {RULE: "rule", KOOPMAN: "koopman", **({NMPC_LABEL: "nmpc"} if nmpc else {})}


def schedule_controllers(problem: PipelineProblem, models: dict, line, *, nmpc: bool = False, selected=None) -> dict:
    """The operator rule and the Koopman schedule MPC, both at the model's dt: on the one model, or,
    with models for several line-ups ({running stations: model}), across line-ups from the
    dispatch table; with ``nmpc``, also NMPC on the line's own equations at the same interval,
    horizon and weights (every station running). With ``selected`` (labels), only those
    (:func:`select_controllers`)."""
    wanted = (lambda label: label != NMPC_LABEL or nmpc) if selected is None else (lambda label: label in selected)
    dt = int(round(problem.historian.dt))
    options = dict(problem.mpc)
    horizon = options.pop("horizon")
    out = {}
    if wanted(RULE):
        out[RULE] = CommonFrequencyPI(line.with_dt(float(dt)), dt=float(dt), **problem.rule)
    if wanted(KOOPMAN):
        if len(models) == 1:
            out[KOOPMAN] = ScheduleMPC.for_line(next(iter(models.values())), line, horizon, **options)
        else:
            table = dispatch_lineups(line, margin=options.get("pressure_margin", 0.0))
            out[KOOPMAN] = LineupScheduleMPC.for_line(models, line, horizon, table, **options)
    if wanted(NMPC_LABEL):
        weights = {k: options[k] for k in ("flow_weight", "move_weight", "spread_weight") if k in options}
        out[NMPC_LABEL] = ScheduleNMPC(line, horizon, dt=float(dt), **weights)
    return out


def select_controllers(problem: PipelineProblem, names=None, *, nmpc: bool = False) -> list[str] | None:
    """The controller labels that ``names`` (``--controllers``: ``rule``, ``koopman``, ``nmpc`` or
    labels) select, with NMPC added by ``nmpc``; None (the rule and Koopman MPC, and NMPC with
    ``nmpc``) without names."""
    if not names:
        return None
    chosen = choose(names, controller_labels(), PIPELINE_GROUPS, problem.name)
    return [label for label in controller_labels() if label in chosen or (nmpc and label == NMPC_LABEL)]


def steady_references(line, flow: float) -> dict:
    """The dispatch optimum and the operator rule at steady state for ``flow``: power (kW) of each."""
    out = {"optimum_kw": optimal(line, flow).power}
    try:
        out["rule_kw"] = common_frequency(line, flow).power
    except KoopocError:
        out["rule_kw"] = None
    return out


def run(problem: PipelineProblem, out="runs", *, retrain: bool = False, nmpc: bool = False, progress: bool = True,
        controllers=None):
    """The whole job; returns (report path, results {scenario: {controller: ScheduleRun}}).
    ``nmpc`` adds NMPC on the line's equations (about a second per step at a 60-step horizon);
    ``controllers`` names the controllers to compare instead (:func:`select_controllers`), and the
    models are loaded or trained only where Koopman MPC is among them."""
    from ..pipeline.plotting import schedule_figures

    selected = select_controllers(problem, controllers, nmpc=nmpc)
    folder = run_folder(out, problem.name)
    models, cards = {}, {}
    for i, (lineup_problem, shipped) in enumerate(problem.models() if selected is None or KOOPMAN in selected else ()):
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
                                   for name, c in schedule_controllers(problem, models, line, nmpc=nmpc, selected=selected).items()}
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
