"""What a sweep shows: the trials table, the Pareto set of (closed-loop error, training error),
their Spearman rank correlation, 3-D figures like thesis figs. 4.6 and 4.7, and the best model
exported to a models/ folder with its card."""
from __future__ import annotations

import json
import logging
import math
import shutil
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from scipy import stats

from ..errors import ArgumentError, FileError
from ..files import moved_aside, replaced_folder, save_figure
from ..koopman.folder import is_model_folder
from ..problem import member_folder
from .cache import cached_data
from .cards import problem_card, shifts, training_record, write_card
from .run import closed_loop_error
from .training import DEEP, judged_label, lifted_models

log = logging.getLogger(__name__)

AXES = ("num_shifts", "num_shifts_middle", "latent_size")


def trial_rows(study, problem) -> list[dict]:
    """One dict a trial: number, state, drawn parameters, errors, pass/fail, wall time."""
    rows = []
    for t in study.get_trials(deepcopy=False):
        a = t.user_attrs
        settings = a.get("settings", {})
        merged = {**problem.model.training, **problem.sweep_training, **settings.get("training", {})}
        num_shifts, num_shifts_middle = shifts(merged)
        rows.append({"number": t.number, "state": t.state.name, "params": dict(t.params),
                     "training_error": a.get("training_error", math.nan),
                     "control_error": a.get("control_error", math.nan),
                     "passed": a.get("passed"), "cases_passed": a.get("cases_passed", ""),
                     "num_shifts": num_shifts, "num_shifts_middle": num_shifts_middle,
                     "latent_size": a.get("latent_size", math.nan), "wall_time_s": a.get("wall_time_s", math.nan),
                     "note": _note(t)})
    return rows


def _note(trial) -> str:
    if trial.state.name == "PRUNED":
        return f"pruned after epoch {trial.last_step}"
    if trial.state.name == "FAIL":
        return trial.system_attrs.get("fail_reason", "failed (worker lost or error)").splitlines()[0][:80]
    return ""


def complete(rows: list[dict]) -> list[dict]:
    return [r for r in rows if r["state"] == "COMPLETE" and math.isfinite(r["control_error"])
            and math.isfinite(r["training_error"])]


def pareto_set(rows: list[dict]) -> list[dict]:
    """The complete trials that no other trial beats on both errors (lower is better)."""
    done = complete(rows)
    front = []
    for r in done:
        dominated = any(o["control_error"] <= r["control_error"] and o["training_error"] <= r["training_error"]
                        and (o["control_error"] < r["control_error"] or o["training_error"] < r["training_error"])
                        for o in done)
        if not dominated:
            front.append(r)
    return sorted(front, key=lambda r: r["control_error"])


def rank_correlation(rows: list[dict]) -> tuple[float, float, int]:
    """Spearman's rho between training and closed-loop error over the complete trials, its
    p-value and the number of trials (nan below 3 trials)."""
    done = complete(rows)
    if len(done) < 3:
        return math.nan, math.nan, len(done)
    rho, p = stats.spearmanr([r["training_error"] for r in done], [r["control_error"] for r in done])
    return float(rho), float(p), len(done)


def best_trial(rows: list[dict]) -> dict | None:
    """The lowest closed-loop error among the trials that pass the task, else among all complete."""
    done = complete(rows)
    passing = [r for r in done if r["passed"]]
    pool = passing or done
    return min(pool, key=lambda r: r["control_error"]) if pool else None


def plot_errors_3d(rows: list[dict], error: str, title: str):
    """Error against num_shifts, num_shifts_middle and latent size (figs. 4.6, 4.7): colour is
    log10 of the error, the marker says whether the trial passed the task."""
    done = complete(rows)
    fig = Figure(figsize=(7, 5.5))
    ax = fig.add_subplot(projection="3d")
    if done:
        values = np.log10([r[error] for r in done])
        for passed, marker in ((True, "o"), (False, "x")):
            sel = [i for i, r in enumerate(done) if bool(r["passed"]) == passed]
            if sel:
                pts = np.array([[done[i][a] for a in AXES] for i in sel], dtype=float)
                sc = ax.scatter(*pts.T, c=values[sel], cmap="viridis", marker=marker, s=40,
                                vmin=values.min(), vmax=values.max(), label="passes the task" if passed else "fails the task")
        fig.colorbar(sc, ax=ax, shrink=0.7, label=f"log10 {error.replace('_', ' ')}")
        ax.legend(loc="upper left", fontsize=8)
    ax.set_xlabel("num_shifts (Sp)")
    ax.set_ylabel("num_shifts_middle (T)")
    ax.set_zlabel("latent size")
    ax.set_title(title)
    fig.tight_layout()
    return fig


def _fmt(v) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else (f"{v:.3e}" if isinstance(v, float) else str(v))


def trials_table(rows: list[dict], names: list[str]) -> str:
    head = ["trial", "state", *names, "training error", "closed-loop error", "task", "wall [s]", "note"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["number"], r["state"], *[r["params"].get(n, "") for n in names], _fmt(r["training_error"]),
                 _fmt(r["control_error"]), r["cases_passed"], f"{r['wall_time_s']:.0f}" if math.isfinite(r["wall_time_s"]) else "",
                 r["note"]]
        lines.append("| " + " | ".join(_fmt(c) if isinstance(c, float) else str(c) for c in cells) + " |")
    return "\n".join(lines)


def export_best(config, problem, study, row: dict, folder: Path) -> tuple[Path, dict]:
    """Copy the best trial's model (and its ensemble members beside it) to ``config.export``
    (default models/<problem>-sweep), judge it on the task's *test* references as the trials were
    judged, and write its card."""
    shipped = problem.model.shipped.get(1)      # beside the problem's shipped model, not in the working directory
    target = Path(config.export or Path(shipped or "models/x").parent / f"{problem.name}-sweep")
    if target.resolve().is_relative_to(folder.resolve()) or folder.resolve().is_relative_to(target.resolve()):
        raise ArgumentError(f"--export: {target} lies inside the sweep's own folder {folder} (or holds it); "
                            "export to a folder outside it")
    trial_folder = folder / "trials" / f"{row['number']:04d}"
    pairs = [(trial_folder, target)] + [(Path(member_folder(trial_folder, s)), Path(member_folder(target, s)))
                                        for s in problem.model.ensemble_seeds]
    for _, copy in pairs:
        if copy.exists() and (not copy.is_dir() or not is_model_folder(copy)):
            raise FileError(f"--export: {copy} exists and is not a koopoc model folder; not overwriting it")
    for source, copy in pairs:
        if copy.exists():    # an earlier model is kept, moved aside; anything else is not touched
            aside = moved_aside(copy)
            log.warning("--export: the earlier model in %s was moved aside to %s", copy, aside)
        with replaced_folder(copy) as tmp:
            for file in source.iterdir():
                shutil.copy2(file, tmp / file.name)
    data = cached_data(problem, 1)
    splits = data.split(problem.data.split, seed=problem.data.seed)
    judged = judged_label(problem)
    model = lifted_models(problem, [copy for _, copy in pairs], splits[0], splits[1], bilinear=judged != DEEP)
    error, n_passed, n = closed_loop_error(problem, model[judged], splits[2])
    trial = study.trials[row["number"]]
    settings = trial.user_attrs["settings"]
    options = "".join(f" --{flag} {value}" for flag, value in (("storage", config.storage),
                      ("objectives", ",".join(config.objectives) if len(config.objectives) > 1 else None)) if value)
    command = (f"koopoc sweep {config.problem} --trials {config.trials} --workers {config.workers} "
               f"--study {study.study_name} --seed {config.seed}{options}, trial {row['number']}")
    fit_info = json.loads((target / "config.json").read_text()).get("fit_info", {})
    card = write_card(target, problem_card(
        target, problem, 1, splits, command=command, settings={**settings, "refit": problem.model.refit},
        training=training_record(trial.user_attrs.get("training_time_s"), fit_info),
        extra={"sweep": {"study": study.study_name, "trial": row["number"],
                         "validation_closed_loop_error": row["control_error"],
                         "test_closed_loop_error": error, "test_cases_passed": f"{n_passed} of {n}"}}))
    return target, card


def write(config, problem, study, folder: Path):
    """The sweep report (report.md, trials.json, figures); returns (report path, results)."""
    rows = trial_rows(study, problem)
    names = list(problem.search_space)
    rho, p, n = rank_correlation(rows)
    front, best = pareto_set(rows), best_trial(rows)
    figures = []
    for error, title in (("control_error", "closed-loop tracking error (validation references)"),
                         ("training_error", "training error (eq. 3.26, validation split)")):
        fig = plot_errors_3d(rows, error, title)
        path = folder / f"{error}_3d.png"
        save_figure(fig, path)
        figures.append(path)
    exported = card = None
    if best is not None:
        exported, card = export_best(config, problem, study, best, folder)
    counts = {s: sum(r["state"] == s for r in rows) for s in ("COMPLETE", "PRUNED", "FAIL", "RUNNING")}
    lines = [f"# Sweep {study.study_name}: {problem.name}", "",
             f"Objectives: {', '.join(config.objectives)} (minimised). Trials: " +
             ", ".join(f"{v} {k.lower()}" for k, v in counts.items()) + ".", "",
             "Closed-loop error: mean tracking MAE of the problem's Koopman MPC over the task's cases on the "
             "validation references; training error: the eq. 3.26 loss without the weight penalty on the "
             "validation split at the problem's own num_shifts and num_shifts_middle (one yardstick for "
             "every trial).", "",
             f"Spearman rank correlation between training and closed-loop error: rho = {rho:.3f} "
             f"(p = {p:.3g}, {n} complete trials)." if n >= 3 else
             f"Spearman rank correlation: needs at least 3 complete trials, got {n}.", "",
             "## Trials", "", trials_table(rows, names), "",
             "## Pareto set (closed-loop error, training error)", "", trials_table(front, names), ""]
    if best is not None:
        sweep_card = card["sweep"]
        lines += ["## Best model", "",
                  f"Trial {best['number']} ({'passes' if best['passed'] else 'fails'} the task on the validation "
                  f"references, error {best['control_error']:.3e}); on the test references it passes "
                  f"{sweep_card['test_cases_passed']} cases, error {sweep_card['test_closed_loop_error']:.3e}. "
                  f"Exported to `{exported}` with its card.", ""]
    lines += ["## Figures", ""] + [f"![{f.stem}]({f.name})" for f in figures] + [""]
    report = folder / "report.md"
    report.write_text("\n".join(lines))
    results = {"trials": rows, "pareto": front, "spearman": {"rho": rho, "p": p, "n": n},
               "best": best, "exported": None if exported is None else str(exported), "card": card}
    (folder / "results.json").write_text(json.dumps(results, indent=2, default=str))
    return report, results
