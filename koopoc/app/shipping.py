"""Train a problem's Deep Koopman model and ship it: the model folder plus a model card (data,
settings, seed, metrics, training time and the command that rebuilds it)."""
from __future__ import annotations

import json
import time
from pathlib import Path

from .defaults import NUM_SHIFTS, NUM_SHIFTS_MIDDLE
from .koopman import load
from .koopman.folder import record_files
from .koopman.evaluate import baseline_comparison, koopman_loss, prediction_errors
from .problem import Problem

CARD_JSON, CARD_MD = "card.json", "CARD.md"
HORIZONS = (1, 10, 50)
BASELINE_HORIZONS = (1, 10, 100, 300)   # issue 21's horizons; those past the test runs are dropped


def model_metrics(model, test, num_shifts: int, num_shifts_middle: int) -> dict:
    """The figures a card states: the eq. 3.26 test loss without the weight penalty, its terms,
    and open-loop prediction errors at a few horizons, all on the held-out test split."""
    loss = koopman_loss(model, test, num_shifts, num_shifts_middle)
    errors = prediction_errors(model, test, horizons=HORIZONS)
    return {"test_loss": loss["total"], "test_loss_terms": {k: loss[k] for k in ("recon", "pred", "lin", "inf")},
            "prediction_mae": dict(zip(map(str, errors["horizon"]), errors["mae"])),
            "prediction_rmse": dict(zip(map(str, errors["horizon"]), errors["rmse"]))}


def train_and_ship(problem: Problem, multiple: int, folder, *, seed: int | None = None, progress: bool = True,
                   command: str = "") -> dict:
    """Train the Deep Koopman model of ``problem`` at ``multiple`` times its dt (from ``seed``
    instead of the problem's, for an ensemble member), save it to ``folder`` with its card, and
    return the card."""
    from .koopman import learner_class

    DeepKoopman = learner_class()
    from .run import cached_data

    plant = problem.plant_at(multiple)
    data = cached_data(problem, multiple, progress=progress)
    train, val, test = data.split(problem.data.split, seed=problem.data.seed)
    training = problem.training_at(multiple)
    start = time.perf_counter()
    settings = problem.model.deep_settings(seed)
    fit_train, fit_val = problem.model.augmented(train), problem.model.augmented(val)
    deep = DeepKoopman(plant.nx, plant.nu, **settings).fit(fit_train, fit_val, progress=progress, **training)
    wall = time.perf_counter() - start
    before_refit = None
    if problem.model.refit:
        before_refit = model_metrics(deep.to_lifted(), test, training.get("num_shifts", NUM_SHIFTS),
                                     training.get("num_shifts_middle", NUM_SHIFTS_MIDDLE))
        deep = deep.refit(fit_train)
    folder = Path(deep.save(folder))
    comparison = baseline_comparison(load(folder), train, test, horizons=BASELINE_HORIZONS, label="Deep Koopman")
    baselines = {k: comparison[k] for k in ("horizons", "dropped_horizons", "n_windows", "errors", "loses_to",
                                            "verdict", "table")}
    return write_card(folder, problem, multiple, (train, val, test),
                      settings={"model": settings, "training": training, "refit": problem.model.refit,
                                "symmetry": problem.model.symmetry},
                      training_info={"wall_time_s": wall, **{k: v for k, v in deep.fit_info.items()
                                                             if isinstance(v, (int, float, str))}},
                      command=command or f"koopoc train {problem.name} --interval {multiple} --out {folder}",
                      before_refit=before_refit, extra={"baselines": baselines})


def write_card(folder, problem: Problem, multiple: int, splits, *, settings: dict, training_info: dict,
               command: str, before_refit: dict | None = None, extra: dict | None = None) -> dict:
    """Write card.json and CARD.md for the model saved in ``folder``; return the card. The
    metrics are recomputed here on the test split of ``splits`` (train, val, test)."""
    folder = Path(folder)
    train, val, test = splits
    training = settings["training"]
    Sp, T = training.get("num_shifts", NUM_SHIFTS), training.get("num_shifts_middle", NUM_SHIFTS_MIDDLE)
    card = {
        "problem": problem.name, "dt": problem.dt * multiple, "interval_multiple": multiple,
        "data": {"generator": problem.data.generator.__name__, "params": problem.data_params(multiple),
                 "seed": problem.data.seed, "split": list(problem.data.split),
                 "n_train": len(train), "n_val": len(val), "n_test": len(test)},
        "settings": settings,
        "training": training_info,
        "metrics": model_metrics(load(folder), test, Sp, T),
        "metrics_before_refit": before_refit,
        "rebuild": command,
        **(extra or {}),
    }
    (folder / CARD_JSON).write_text(json.dumps(card, indent=2, default=str))
    (folder / CARD_MD).write_text(card_markdown(card))
    record_files(folder, [CARD_JSON, CARD_MD])
    return card


def card_markdown(card: dict) -> str:
    m = card["metrics"]
    lines = [f"# Model card: {card['problem']} Deep Koopman, dt = {card['dt']:g} s", "",
             f"Rebuild: `{card['rebuild']}`", "",
             "## Data", "", f"`{card['data']['generator']}` with {card['data']['params']}, seed {card['data']['seed']}, "
             f"split {card['data']['split']} by trajectory: {card['data']['n_train']} train, "
             f"{card['data']['n_val']} validation, {card['data']['n_test']} test trajectories.", "",
             "## Settings", "", f"model: `{card['settings']['model']}`", "", f"training: `{card['settings']['training']}`", "",
             "## Metrics (held-out test split)", "",
             f"- test loss (eq. 3.26 without the weight penalty, standardised states): {m['test_loss']:.3e}",
             "- its terms: " + ", ".join(f"{k} {v:.2e}" for k, v in m["test_loss_terms"].items()),
             "- open-loop prediction MAE by horizon (steps): " + ", ".join(f"{h}: {v:.2e}" for h, v in m["prediction_mae"].items()),
             f"- training: {card['training']['wall_time_s']:.0f} s wall time on this machine, stopped by "
             f"{card['training'].get('stopped')}, best epoch {card['training'].get('best_epoch')}"]
    before = card.get("metrics_before_refit")
    if before:
        lines += [f"- before the least-squares refit of A and B on the learned lift: test loss {before['test_loss']:.3e}, "
                  "prediction MAE " + ", ".join(f"{h}: {v:.2e}" for h, v in before["prediction_mae"].items())]
    baselines = card.get("baselines")
    if baselines:
        lines += ["", "## Beside the baselines (held-out test split, open loop)", "",
                  "DMDc and a thin-plate RBF EDMD fitted on the same training data; relative error (the norm of "
                  "the errors over that of the true states) by horizon in steps.", "",
                  baselines["table"].rstrip(), "", baselines["verdict"]]
    lines.append("")
    return "\n".join(lines)
