"""``koopoc run``: data (cached), models (shipped or trained), Koopman MPC against NMPC and the
EDMD baselines in closed loop on the true plant, and one report."""
from __future__ import annotations

import hashlib
import inspect
import json
import logging
import tempfile
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from . import __version__, analysis
from .data import Trajectories
from .defaults import DATA_CACHE
from .errors import ArgumentError, FileError, as_array, as_bounds
from .files import new_run_folder, save_figure
from .koopman import EDMD, learner_class, load
from .koopman.ensemble import average
from .mpc import KoopmanMPC, NMPC
from .mpc.artifact import load_controller, save_controller
from .mpc.lqr import relifted_cost_to_go
from .plotting import TradeoffPoint, plot_tradeoff, save_figures
from .plant import Plant
from .problem import GoalTask, Problem, SetpointTask, TrackingTask, member_folder
from .report import Row, write_report
from .resources import cache_dir
from .simulate import simulate

log = logging.getLogger(__name__)
DEEP = "Deep Koopman"
def cached_data(problem: Problem, multiple: int, cache=None, progress: bool = False) -> Trajectories:
    """The problem's data at ``multiple`` times its dt, generated once and kept in ``cache``
    (default: the data cache, :func:`koopoc.resources.cache_dir`)."""
    cache = cache_dir() / DATA_CACHE if cache is None else cache
    params = problem.data_params(multiple)
    plant = problem.plant_at(multiple)
    key = json.dumps([problem.name, problem.data.generator.__name__, problem.dt * multiple, problem.data.seed,
                      sorted(params.items()), repr(plant), plant.u_min, plant.u_max, plant.x_min, plant.x_max,
                      __version__], default=str)
    path = Path(cache) / f"{problem.name}-x{multiple}-{hashlib.sha1(key.encode()).hexdigest()[:12]}"
    if path.with_suffix(".json").exists():
        return Trajectories.load(path)
    if "progress" in inspect.signature(problem.data.generator).parameters:
        params["progress"] = progress
    data = problem.data.generator(plant, seed=problem.data.seed, **params)
    path.parent.mkdir(parents=True, exist_ok=True)
    data.save(path)
    return data


def fit_models(problem: Problem, multiple: int, train, val, folder: Path, retrain: bool, progress: bool,
               skip=()) -> dict:
    """The Deep Koopman model (shipped, or trained now and saved under ``folder``), its bilinear
    refit when the problem asks for one (averaged over the ensemble's members when it has them),
    and the EDMD baselines, as LiftedModels keyed by label."""
    models = {}
    shipped = problem.model.shipped.get(multiple)
    if problem.model.deep:
        use_shipped = bool(shipped) and not retrain and Path(shipped, "model.json").exists()
        n_members = 1 + len(problem.model.ensemble_seeds)
        refit_label = f"{DEEP}, bilinear refit" + (f", average of {n_members}" if n_members > 1 else "")
        refitted = problem.model.bilinear_refit and refit_label not in skip   # not where its controller is shipped
        if refitted or not use_shipped:
            DeepKoopman = learner_class()   # torch only when a model is trained or refitted
        seeds = (None, *problem.model.ensemble_seeds)
        fit_train = problem.model.augmented(train)     # what the lifts train and refit on
        if use_shipped:
            folders = [Path(shipped if s is None else member_folder(shipped, s)) for s in seeds]
            for f in folders[1:]:
                if not (f / "model.json").exists():
                    raise FileError(f"{f}: the ensemble member is missing (expected it beside {shipped}; "
                                    f"`koopoc train {problem.name}` trains them all)")
        else:
            plant, folders = problem.plant_at(multiple), []
            for s in seeds:
                deep = DeepKoopman(plant.nx, plant.nu, **problem.model.deep_settings(s))
                deep.fit(fit_train, problem.model.augmented(val), progress=progress, **problem.training_at(multiple))
                if problem.model.refit:
                    deep = deep.refit(fit_train)
                main = folder / "models" / f"{problem.name}-x{multiple}"
                folders.append(deep.save(main if s is None else member_folder(main, s)))
        models[DEEP] = load(folders[0])
        if refitted:
            # dense A: with full N_i the eigenvalue form buys nothing, and on the cart-pole it let
            # A + 2 N reach a spectral radius of 2.5 (1.2 dense), which overflows a 60-step rollout
            equilibria = problem.model.equilibria or None
            refits = [DeepKoopman.load(f).refit(fit_train, input_form="bilinear", keep_eigen_form=False,
                                                equilibria=equilibria) for f in folders]
            if problem.model.rollout_refit is not None:
                from .koopman.rollout_refit import rollout_refit   # torch, as the refits above

                refits = rollout_refit(refits, fit_train, equilibria=equilibria, val=problem.model.augmented(val),
                                       **problem.model.rollout_refit)
                log.info("rollout refit: %s", refits[0].fit_info["rollout_refit"])
            refits = [r.to_lifted() for r in refits]
            models[refit_label] = refits[0] if len(refits) == 1 else average(refits)
    for label, dictionary, *options in problem.model.baselines:
        if label not in skip:
            models[label] = EDMD(dictionary(), **(options[0] if options else {})).fit(train)
    return models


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
    return dict(horizon=m.horizon, solver=m.solver, sqp_iterations=m.sqp_iterations, prediction=prediction,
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
    plant = problem.plant_at(multiple)
    train, val, _ = cached_data(problem, multiple, progress=progress).split(problem.data.split, seed=problem.data.seed)
    with tempfile.TemporaryDirectory() as scratch:
        models = fit_models(problem, multiple, train, val, Path(scratch), False, progress)
    if label not in models:
        raise ArgumentError(f"controllers: {problem.name} fits no model labelled {label!r}; it fits {sorted(models)}")
    command = f"koopoc ship-controller {problem.name} --interval {multiple}"
    save_controller(folder, models[label], description=f"{problem.name}, dt = {plant.dt:g} s: Koopman MPC on "
                    f"{label}. Rebuild: {command}", **koopman_mpc_settings(problem, plant, models[label]))
    (Path(folder) / "CARD.md").write_text(
        f"# Controller card: {problem.name}, dt = {plant.dt:g} s\n\nKoopman MPC on the model {label!r}, with the "
        f"problem's settings (`problems/{problem.name}.py`), loaded by `kp.load_controller` without torch or data.\n\n"
        f"Rebuild: `{command}`\n\nIts closed-loop figures: `koopoc run {problem.name}`.\n")
    return Path(folder)


def _controllers(problem: Problem, plant, models: dict, shipped: dict | None = None) -> dict:
    """Koopman MPC on every model (the shipped controllers as loaded), NMPC on the true model
    where the plant has equations (a black-box plant has none), and the problem's baseline
    controllers."""
    m, bounds = problem.mpc, _bounds(problem, plant)
    out = {f"KoopmanMPC ({label})": koopman_mpc(problem, plant, model) for label, model in models.items()}
    out.update({f"KoopmanMPC ({label})": controller for label, controller in (shipped or {}).items()})
    if isinstance(plant, Plant):
        out["NMPC (true model)"] = NMPC(plant, m.horizon, initial_guess=m.nmpc_initial_guess, **_weights(problem),
                                        **bounds)
    for label, factory in problem.baseline_controllers:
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
        deep = by_controller.get(f"KoopmanMPC ({DEEP})")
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
            if deep_mae is not None and controller != f"KoopmanMPC ({DEEP})":
                text += f" ({mae / deep_mae:.2g} times the Deep Koopman model's)"
            lines.append(text + ".")
    return "\n".join(lines)


def run(problem: Problem, out="runs", *, retrain: bool = False, progress: bool = True):
    """Run ``problem``'s task; write ``runs/<name>-<timestamp>/report.md``; return (path, rows)."""
    folder = new_run_folder(out, problem.name)
    (folder / "figures").mkdir()
    rows, figures = [], []
    for multiple in problem.task.intervals:
        plant = problem.plant_at(multiple)
        data = cached_data(problem, multiple, progress=progress)
        train, val, test = data.split(problem.data.split, seed=problem.data.seed)
        shipped = shipped_controllers(problem, multiple, retrain)
        models = fit_models(problem, multiple, train, val, folder, retrain, progress, skip=set(shipped))
        tag = f"dt={plant.dt:g}"
        for label, model in [*models.items(), *((label, c.model) for label, c in shipped.items())]:
            fig = analysis.plot_eigenvalues(model)
            slug = "".join(c if c.isalnum() else "_" for c in label.lower())
            path = folder / "figures" / f"{tag}_eigenvalues_{slug}.png"
            save_figure(fig, path)
            figures.append(path)
        controllers = _controllers(problem, plant, models, shipped)
        cases = list(task_cases(problem, test, plant, multiple))
        for ci, (case, x0, ref, u_ref, steps) in enumerate(tqdm(cases, desc=f"{problem.name} {tag}", disable=not progress)):
            results = {}
            for label, controller in controllers.items():
                res = simulate(plant, controller, x0, ref, steps=steps, u_reference=u_ref)
                results[label] = res
                rows.append(Row(f"{tag}, {case}", label, res, task_passed(problem, res)))
            if ci == 0 or isinstance(problem.task, (SetpointTask, GoalTask)):
                xy = (0, 1) if plant.state_names[:2] == ("x", "y") else None
                figures += save_figures(results, folder / "figures", prefix=f"{tag}_{case.replace(' ', '_')}_", xy=xy)
    settings = {"problem": problem.name, "description": problem.description, "mpc": asdict(problem.mpc),
                "task": asdict(problem.task), "data": {"generator": problem.data.generator.__name__,
                                                       "params": dict(problem.data.params), "seed": problem.data.seed}}
    tradeoff = tradeoff_figure(problem, rows, folder / "figures" / "tradeoff.png").relative_to(folder).as_posix()
    bound = ", below the dashed line within the task's bound" if isinstance(problem.task, TrackingTask) else ""
    summary = (f"{problem.description}\n\n## Summary\n\n{summary_table(rows)}\n\n"
               f"![accuracy against speed]({tradeoff})\n\n"
               f"Tracking error against median step time, one point per controller and interval "
               f"([{tradeoff}]({tradeoff})): lower is more accurate, further left faster{bound}; open markers "
               f"failed a case, red crosses diverged in one.\n\n"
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

