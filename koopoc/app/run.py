"""``koopoc run``: data (cached), models (shipped or trained), Koopman MPC against NMPC and the
EDMD baselines in closed loop on the true plant, and one report."""
from __future__ import annotations

import json
import logging
import tempfile
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from .. import analysis
from ..errors import ArgumentError, KoopocError, as_array, as_bounds
from ..files import save_figure
from ..koopman import EDMD
from ..mpc import NMPC, KoopmanMPC
from ..mpc.artifact import load_controller, save_controller
from ..mpc.lqr import relifted_cost_to_go
from ..mpc.kernel import kernel_library
from ..mpc.prediction import NetworkReliftedPrediction
from ..plant import Plant
from ..plotting import TradeoffPoint, plot_tradeoff, save_figures
from ..problem import GoalTask, Problem, SetpointTask, TrackingTask
from ..simulate import simulate
from .cache import cached_data
from .cards import controller_card
from .folders import run_folder
from .report import Row, load_average, machine_note, write_report
from .selection import PROBLEM_GROUPS, choose
from .training import DEEP, deep_labels, deep_models

log = logging.getLogger(__name__)
NMPC_LABEL = "NMPC (true model)"


def koopman_label(model_label: str) -> str:
    """The report's label of Koopman MPC on the model ``model_label``."""
    return f"KoopmanMPC ({model_label})"


def fit_models(problem: Problem, multiple: int, train, val, folder: Path, retrain: bool, progress: bool,
               skip=(), only=None) -> dict:
    """The Deep Koopman model (shipped, or trained now and saved under ``folder``), its bilinear
    refit when the problem asks for one (averaged over the ensemble's members when it has them),
    both from :mod:`koopoc.app.training`, and the EDMD baselines, as LiftedModels keyed by label.
    A label in ``skip`` (a shipped controller's) is not fitted; with ``only`` (a collection of
    labels), only those are."""
    wanted = [label for label in model_labels(problem) if label not in skip and (only is None or label in only)]
    models = {}
    deep = [label for label in deep_labels(problem.model) if label in wanted]
    if deep:
        fitted = deep_models(problem, multiple, train, val, folder, retrain=retrain, progress=progress,
                             skip=set(deep_labels(problem.model)) - set(deep))
        models.update({label: fitted[label] for label in deep})
    for label, dictionary, *options in problem.model.baselines:
        if label in wanted:
            models[label] = EDMD(dictionary(), **(options[0] if options else {})).fit(train)
    return models


def model_labels(problem: Problem) -> list[str]:
    """The labels of every model the problem's Koopman MPCs plan on: the Deep Koopman models,
    then the EDMD baselines."""
    return [*deep_labels(problem.model), *(label for label, *_ in problem.model.baselines)]


def controller_labels(problem: Problem, plant) -> dict:
    """{label: kind} of the controllers a run of ``problem`` compares on ``plant``: Koopman MPC on
    each model (kind ``deep`` or ``edmd``), NMPC on the true model where the plant has equations
    (``nmpc``), and the problem's baseline controllers (``model-free``)."""
    labels = {koopman_label(label): "deep" for label in deep_labels(problem.model)}
    labels.update({koopman_label(label): "edmd" for label, *_ in problem.model.baselines})
    if isinstance(plant, Plant):
        labels[NMPC_LABEL] = "nmpc"
    labels.update({label: "model-free" for label, _ in problem.baseline_controllers})
    return labels


def select_controllers(problem: Problem, names=None) -> list[str] | None:
    """The controller labels that ``names`` (``--controllers``) select for a run of ``problem``
    (:func:`koopoc.app.selection.choose`); None (every controller) without names."""
    if not names:
        return None
    return choose(names, controller_labels(problem, problem.plant_at(problem.task.intervals[0])), PROBLEM_GROUPS,
                  problem.name)


def _bounds(problem: Problem, plant) -> dict:
    """One set of bounds for every controller: the problem's, else the plant's own."""
    m = problem.mpc
    return {k: (v if v is not None else getattr(plant, k)) for k, v in
            dict(u_min=m.u_min, u_max=m.u_max, x_min=m.x_min, x_max=m.x_max).items()}


def _weights(problem: Problem) -> dict:
    """Q, R and the optional terminal and rate weights of the problem, as matrices."""
    m = problem.mpc
    return {"Q": np.diag(m.Q), "R": np.diag(m.R), "Q_terminal": None if m.Q_terminal is None else np.diag(m.Q_terminal),
            "R_delta": None if m.R_delta is None else np.diag(m.R_delta)}


def koopman_mpc(problem: Problem, plant, model) -> KoopmanMPC:
    """The problem's Koopman MPC on ``model``: one QP a step on a linear model; on a bilinear one,
    the problem's sequence of QPs, its prediction, and its terminal LQR weight where it has one."""
    return KoopmanMPC(model, **koopman_mpc_settings(problem, plant, model))


def koopman_mpc_settings(problem: Problem, plant, model) -> dict:
    """What :func:`koopman_mpc` passes to ``KoopmanMPC`` after the model (what a shipped
    controller folder records)."""
    m, weights, bounds = problem.mpc, _weights(problem), _bounds(problem, plant)
    prediction = m.bilinear_prediction if model.bilinear else "lifted"
    if prediction == "relifted" and m.terminal_lqr_at is not None:
        weights["Q_terminal"] = relifted_cost_to_go(model, *m.terminal_lqr_at, weights["Q"], weights["R"])
    if m.koopman_state_margin is not None:
        margin = as_array(m.koopman_state_margin, "koopman_state_margin", (plant.nx,))
        if np.any(margin < 0):
            raise ArgumentError(f"koopman_state_margin: expected margins >= 0, got {margin}")
        low, high = as_bounds(bounds["x_min"], bounds["x_max"], plant.nx, "state")
        bounds["x_min"], bounds["x_max"] = low + margin, high - margin
    sqp = {name: value for name, value in (("sqp_relinearise_above", m.sqp_relinearise_above),
                                           ("sqp_tolerance", m.sqp_tolerance)) if value is not None}
    return dict(horizon=m.horizon, solver=m.solver, sqp_iterations=m.sqp_iterations, **sqp, prediction=prediction,
                jit=m.jit, **weights, **bounds)


def shipped_controllers(problem: Problem, multiple: int, retrain: bool = False) -> dict:
    """{model label: KoopmanMPC} of the problem's controllers of record at ``multiple`` whose
    folders are shipped (``ModelSpec.controllers``), loaded without training or data; empty with
    ``retrain``."""
    label, folder = problem.model.controllers.get(multiple, (None, None))
    if retrain or folder is None or not Path(folder, "controller.json").exists():
        return {}
    return {label: load_controller(folder)}


def ship_controller(problem: Problem, multiple: int, *, progress: bool = False) -> Path:
    """Fit the problem's models at ``multiple`` as ``koopoc run`` does, and save the Koopman
    controller of record there (``ModelSpec.controllers[multiple]``) with its card."""
    if multiple not in problem.model.controllers:
        raise ArgumentError(f"interval: {problem.name} ships controllers at multiples {sorted(problem.model.controllers)}, "
                            f"not {multiple}")
    label, folder = problem.model.controllers[multiple]
    if label not in model_labels(problem):
        raise ArgumentError(f"controllers: {problem.name} fits no model labelled {label!r}; it fits "
                            f"{sorted(model_labels(problem))}")
    plant = problem.plant_at(multiple)
    train, val, _ = cached_data(problem, multiple, progress=progress).split(problem.data.split, seed=problem.data.seed)
    with tempfile.TemporaryDirectory() as scratch:
        model = fit_models(problem, multiple, train, val, Path(scratch), False, progress, only={label})[label]
    command = f"koopoc ship-controller {problem.name} --interval {multiple}"
    save_controller(folder, model, description=f"{problem.name}, dt = {plant.dt:g} s: Koopman MPC on "
                    f"{label}. Rebuild: {command}", **koopman_mpc_settings(problem, plant, model))
    (Path(folder) / "CARD.md").write_text(controller_card(problem, plant.dt, label, command))
    return Path(folder)


def _controllers(problem: Problem, plant, models: dict, shipped: dict | None = None, selected=None) -> dict:
    """Koopman MPC on every model (the shipped controllers as loaded), NMPC on the true model
    where the plant has equations (a black-box plant has none), and the problem's baseline
    controllers; only those in ``selected`` (labels) when given."""
    m, bounds = problem.mpc, _bounds(problem, plant)
    wanted = lambda label: selected is None or label in selected  # noqa: E731
    out = {koopman_label(label): koopman_mpc(problem, plant, model) for label, model in models.items()}
    out.update({koopman_label(label): controller for label, controller in (shipped or {}).items()})
    if isinstance(plant, Plant) and wanted(NMPC_LABEL):
        out[NMPC_LABEL] = NMPC(plant, m.horizon, initial_guess=m.nmpc_initial_guess, **_weights(problem), **bounds)
    for label, factory in problem.baseline_controllers:
        if wanted(label):
            out[label] = factory(plant)
    return out


def task_cases(problem: Problem, test, plant, multiple: int):
    """(label, x0, reference, u_reference, steps) for each closed-loop run of the task."""
    task, N = problem.task, problem.mpc.horizon
    if isinstance(task, TrackingTask):
        for i in range(min(task.n_references, len(test))):
            x_ref, u_ref = test[i]
            yield (f"ref {i}", x_ref[0], x_ref, u_ref if problem.mpc.use_input_reference else None,
                   len(u_ref) - N)
    elif isinstance(task, GoalTask):
        starts = list(task.cases)
        if task.seeds and not callable(getattr(plant, "reset", None)):
            raise ArgumentError(f"seeds: a start by seed needs a plant with reset(seed) (kp.plants.Gymnasium), "
                                f"got {type(plant).__name__}; give the starts as cases=(label, x0)")
        starts += [(f"seed {s}", plant.reset(s)) for s in task.seeds]
        ref = np.tile(np.asarray(task.target, float), (task.max_steps + 1, 1))
        for label, x0 in starts:
            yield label, np.asarray(x0, float), ref, None, task.max_steps
    else:
        steps = int(round(task.duration / plant.dt))
        for label, x0, target in task.cases:
            yield label, np.asarray(x0, float), np.tile(np.asarray(target, float), (steps + 1, 1)), None, steps


def task_passed(problem: Problem, result) -> bool:
    """Whether ``result`` meets the task's pass criterion; a diverged run never does."""
    task = problem.task
    if result.diverged:
        return False
    if isinstance(task, TrackingTask):
        return result.metrics["mae"] <= task.mae_max and result.metrics["failed_solves"] == 0
    if isinstance(task, GoalTask):
        k = task.reached(result.x)
        return k is not None and all(s.success for s in result.stats[:k])
    last = int(round(task.hold_seconds / result.dt))     # the steps whose states holds_over_last judges
    return result.holds_over_last(task.tolerance, task.hold_seconds) and \
        all(s.success for s in result.stats[len(result.stats) - last:])


def closed_loop_error(problem: Problem, model, references) -> tuple[float, int, int]:
    """(mean MAE over the task's cases, cases passed, cases) of the problem's Koopman MPC on
    ``model``, on the true plant at the data's dt; tracking tasks take ``references``."""
    plant = problem.plant_at(1)
    controller = koopman_mpc(problem, plant, model)
    maes, n_passed, n = [], 0, 0
    for _, x0, ref, u_ref, steps in task_cases(problem, references, plant, 1):
        result = simulate(plant, controller, x0, ref, steps=steps, u_reference=u_ref)
        maes.append(result.metrics["mae"])
        n_passed += bool(task_passed(problem, result))
        n += 1
    if not n:
        raise KoopocError("task: no closed-loop case to run (too few references?)")
    return float(np.mean(maes)), n_passed, n


def goal_metrics(task: GoalTask, result) -> dict:
    """Steps to the goal (None when the run never entered it) and the energy, the sum of u^T u
    over those steps (over the whole run when it never got there)."""
    k = task.reached(result.x)
    u = result.u if k is None else result.u[:k]
    return {"steps_to_goal": k, "energy": float(np.sum(u**2)), "steps_run": int(len(result.u))}


def goal_tables(task: GoalTask, rows: list[Row]) -> str:
    """Markdown: per interval and controller, the cases that reached the goal, the steps it took
    and the energy spent; then the same per case."""
    lines = ["| interval | controller | reached the goal | mean steps to goal | worst steps | mean energy (sum u^2) | passed |",
             "|---|---|---|---|---|---|---|"]
    for (interval, controller), rs in _by_interval_and_controller(rows).items():
        ms = [goal_metrics(task, r.result) for r in rs]
        hit = [m for m in ms if m["steps_to_goal"] is not None]
        mean = lambda key: f"{np.mean([m[key] for m in hit]):.1f}" if hit else "-"  # noqa: E731
        worst = str(max(m["steps_to_goal"] for m in hit)) if hit else "-"
        lines.append(f"| {interval} | {controller} | {len(hit)} of {len(rs)} | {mean('steps_to_goal')} | {worst} | "
                     f"{mean('energy')} | {sum(bool(r.passed) for r in rs)} of {len(rs)} |")
    lines += ["", "| case | controller | steps to goal | energy (sum u^2) | pass |", "|---|---|---|---|---|"]
    for r in rows:
        m = goal_metrics(task, r.result)
        steps = "not reached" if m["steps_to_goal"] is None else str(m["steps_to_goal"])
        lines.append(f"| {r.case} | {r.controller} | {steps} (of {task.max_steps}) | {m['energy']:.2f} | "
                     f"{'yes' if r.passed else 'NO'} |")
    return "\n".join(lines)


def _by_interval_and_controller(rows: list[Row]) -> dict:
    groups: dict = {}
    for r in rows:
        groups.setdefault((r.case.split(", ")[0], r.controller), []).append(r)
    return groups


def _median_step_ms(rs: list[Row]) -> float:
    times = [s.time for r in rs for s in r.result.stats]
    return float(np.median(times)) * 1e3 if times else float("nan")


def summary_table(rows: list[Row]) -> str:
    """Markdown: per control interval and controller, mean MAE over the cases, runs diverged and
    passed."""
    lines = ["| interval | controller | mean MAE | worst MAE | solve p50 [ms] | failed solves | diverged | passed |",
             "|---|---|---|---|---|---|---|---|"]
    for (interval, controller), rs in _by_interval_and_controller(rows).items():
        maes = [r.result.metrics["mae"] for r in rs]
        failed = sum(r.result.metrics["failed_solves"] for r in rs)
        diverged = sum(r.result.diverged for r in rs)
        lines.append(f"| {interval} | {controller} | {np.mean(maes):.3e} | {max(maes):.3e} | {_median_step_ms(rs):.3f} | "
                     f"{failed} | {diverged} of {len(rs)} | {sum(bool(r.passed) for r in rs)} of {len(rs)} |")
    return "\n".join(lines)


def tradeoff_points(rows: list[Row]) -> list[TradeoffPoint]:
    """One :class:`~koopoc.plotting.TradeoffPoint` per (control interval, controller): the mean
    MAE over its cases, its median step time over all of their steps, the cases passed and diverged."""
    return [TradeoffPoint(controller=controller, interval=interval,
                          mae=float(np.mean([r.result.metrics["mae"] for r in rs])), step_ms=_median_step_ms(rs),
                          cases=len(rs), passed=sum(bool(r.passed) for r in rs),
                          diverged=sum(r.result.diverged for r in rs))
            for (interval, controller), rs in _by_interval_and_controller(rows).items()]


def tradeoff_figure(problem: Problem, rows: list[Row], path: Path) -> Path:
    """Write the accuracy-against-speed figure of ``rows`` (:func:`koopoc.plotting.plot_tradeoff`)
    to ``path``, with the task's MAE bound where it has one; return ``path``."""
    task = problem.task
    threshold = task.mae_max if isinstance(task, TrackingTask) else None
    title = f"{problem.name}: tracking error against step time"
    if threshold is None:
        title += (" (no MAE bound: the task judges reaching the goal)" if isinstance(task, GoalTask)
                  else " (no MAE bound: the task judges the final hold)")
    save_figure(plot_tradeoff(tradeoff_points(rows), threshold, title=title), path)
    return path


def verdicts(rows: list[Row]) -> str:
    """Plain sentences: where each controller succeeds or fails, against the Deep Koopman model."""
    groups: dict = {}
    for r in rows:
        groups.setdefault(r.case.split(", ")[0], {}).setdefault(r.controller, []).append(r)
    lines = []
    for interval, by_controller in groups.items():
        deep = by_controller.get(koopman_label(DEEP))
        deep_mae = np.mean([r.result.metrics["mae"] for r in deep]) if deep else None
        for controller, rs in by_controller.items():
            n_pass, mae = sum(bool(r.passed) for r in rs), np.mean([r.result.metrics["mae"] for r in rs])
            failed = sum(r.result.metrics["failed_solves"] for r in rs)
            diverged = [r.result.metrics["diverged_time"] for r in rs if r.result.diverged]
            verdict = f"fails all {len(rs)} cases" if n_pass == 0 else f"passes {n_pass} of {len(rs)} cases"
            text = f"- {interval}: {controller} {verdict}, mean MAE {mae:.2e}"
            if failed:
                text += f", {failed} failed solves"
            if diverged:
                text += (f", diverged in {len(diverged)} of {len(rs)} cases (first at t = {min(diverged):.2f} s; "
                         f"MAE over the steps it ran)")
            if deep_mae is not None and controller != koopman_label(DEEP):
                text += f" ({mae / deep_mae:.2g} times the Deep Koopman model's)"
            lines.append(text + ".")
    return "\n".join(lines)


def network_path(controller) -> str | None:
    """Where ``controller`` re-lifts a network lift: "kernel" (the compiled C kernel), "fallback"
    (``koopoc.mpc.fallback``), or None where it does not (another prediction or controller)."""
    dynamics = getattr(getattr(getattr(controller, "engine", None), "sqp", None), "dynamics", None)
    if not isinstance(dynamics, NetworkReliftedPrediction):
        return None
    return "kernel" if dynamics.compiled else "fallback"


def run(problem: Problem, out="runs", *, retrain: bool = False, progress: bool = True, controllers=None):
    """Run ``problem``'s task; write ``runs/<name>-<timestamp>/report.md``; return (path, rows).
    ``controllers``: the names of the controllers to compare (``--controllers``,
    :func:`select_controllers`; default every one); a model no chosen controller plans on is not
    fitted, and data are generated only where a model is fitted or the task tracks references."""
    selected = select_controllers(problem, controllers)
    folder = run_folder(out, problem.name, figures=True)
    rows, figures, load_before, network_paths = [], [], load_average(), set()
    for multiple in problem.task.intervals:
        plant = problem.plant_at(multiple)
        shipped = {label: c for label, c in shipped_controllers(problem, multiple, retrain).items()
                   if selected is None or koopman_label(label) in selected}
        to_fit = [label for label in model_labels(problem) if label not in shipped
                  and (selected is None or koopman_label(label) in selected)]
        train = val = test = None
        if to_fit or isinstance(problem.task, TrackingTask):
            data = cached_data(problem, multiple, progress=progress)
            train, val, test = data.split(problem.data.split, seed=problem.data.seed)
        models = fit_models(problem, multiple, train, val, folder, retrain, progress, skip=set(shipped),
                            only=to_fit) if to_fit else {}
        tag = f"dt={plant.dt:g}"
        for label, model in [*models.items(), *((label, c.model) for label, c in shipped.items())]:
            fig = analysis.plot_eigenvalues(model)
            slug = "".join(c if c.isalnum() else "_" for c in label.lower())
            path = folder / "figures" / f"{tag}_eigenvalues_{slug}.png"
            save_figure(fig, path)
            figures.append(path)
        compared = _controllers(problem, plant, models, shipped, selected)
        network_paths |= {network_path(c) for c in compared.values()} - {None}
        cases = list(task_cases(problem, test, plant, multiple))
        for ci, (case, x0, ref, u_ref, steps) in enumerate(tqdm(cases, desc=f"{problem.name} {tag}", disable=not progress)):
            results = {}
            for label, controller in compared.items():
                res = simulate(plant, controller, x0, ref, steps=steps, u_reference=u_ref)
                results[label] = res
                rows.append(Row(f"{tag}, {case}", label, res, task_passed(problem, res)))
            if ci == 0 or isinstance(problem.task, (SetpointTask, GoalTask)):
                xy = (0, 1) if plant.state_names[:2] == ("x", "y") else None
                figures += save_figures(results, folder / "figures", prefix=f"{tag}_{case.replace(' ', '_')}_", xy=xy)
    settings = {"problem": problem.name, "description": problem.description, "mpc": asdict(problem.mpc),
                "task": asdict(problem.task), "data": {"generator": problem.data.generator.__name__,
                                                       "params": dict(problem.data.params), "seed": problem.data.seed}}
    if selected is not None:
        settings["controllers"] = selected
    tradeoff = tradeoff_figure(problem, rows, folder / "figures" / "tradeoff.png").relative_to(folder).as_posix()
    bound = ", below the dashed line within the task's bound" if isinstance(problem.task, TrackingTask) else ""
    summary = (f"{problem.description}\n\n## Summary\n\n{summary_table(rows)}\n\n"
               f"![accuracy against speed]({tradeoff})\n\n"
               f"Tracking error against median step time, one point per controller and interval "
               f"([{tradeoff}]({tradeoff})): lower is more accurate, further left faster{bound}; open markers "
               f"failed a case, red crosses diverged in one.\n\n"
               f"{machine_note(load_before, network_paths, kernel_library()[1])}\n\n"
               f"## Where each controller succeeds or fails\n\n{verdicts(rows)}")
    if isinstance(problem.task, GoalTask):
        summary += (f"\n\n## Reaching the goal\n\nA case passes when the state enters the goal set "
                    f"[{', '.join(f'{a:g}' for a in problem.task.goal_low)}] to "
                    f"[{', '.join(f'{b:g}' for b in problem.task.goal_high)}] within {problem.task.max_steps} steps "
                    f"with no failed solve before it; energy is the sum of u^2 over the steps to the goal (over "
                    f"all steps where it was not reached). MAE above is to the target "
                    f"{list(problem.task.target)} the MPCs track.\n\n{goal_tables(problem.task, rows)}")
        goal = [{"case": r.case, "controller": r.controller, "passed": bool(r.passed),
                 **goal_metrics(problem.task, r.result)} for r in rows]
        (folder / "goal.json").write_text(json.dumps(goal, indent=2))
    if not all(isinstance(problem.plant_at(m), Plant) for m in problem.task.intervals):
        summary += ("\n\nNMPC on the true model did not run: the plant is a black box (a step function), "
                    "without the equations NMPC needs.")
    path = write_report(folder, f"{problem.name}: Koopman MPC against NMPC and EDMD", rows, settings=settings,
                        figures=figures, summary=summary)
    return path, rows

