"""The jobs' one model-card writer: beside a shipped model, ``card.json`` (data, settings, seed,
metrics, training time and the command that rebuilds it) and ``CARD.md``, its text, both recorded
in the folder's file hashes. A problem's model is judged on its held-out test trajectories
(:func:`problem_card`), a pipeline model on its historian's held-out days (the pipeline job
builds that card); a shipped controller folder gets a short card of its own
(:func:`controller_card`)."""
from __future__ import annotations

import json
from pathlib import Path

from ..defaults import NUM_SHIFTS, NUM_SHIFTS_MIDDLE
from ..koopman import load
from ..koopman.evaluate import koopman_loss, prediction_errors
from ..koopman.folder import record_files

CARD_JSON, CARD_MD = "card.json", "CARD.md"
HORIZONS = (1, 10, 50)


def model_metrics(model, test, num_shifts: int, num_shifts_middle: int) -> dict:
    """The figures a card states: the eq. 3.26 test loss without the weight penalty, its terms,
    and open-loop prediction errors at a few horizons, all on the held-out test split.

    Parameters
    ----------
    model : LiftedModel
    test : Trajectories
        The held-out test split.
    num_shifts, num_shifts_middle : int
        The loss's windows (the model's training settings).

    Returns
    -------
    dict
    """
    loss = koopman_loss(model, test, num_shifts, num_shifts_middle)
    errors = prediction_errors(model, test, horizons=HORIZONS)
    return {"test_loss": loss["total"], "test_loss_terms": {k: loss[k] for k in ("recon", "pred", "lin", "inf")},
            "prediction_mae": dict(zip(map(str, errors["horizon"]), errors["mae"])),
            "prediction_rmse": dict(zip(map(str, errors["horizon"]), errors["rmse"]))}


def shifts(training: dict) -> tuple[int, int]:
    """(num_shifts, num_shifts_middle) of fit settings, the defaults where they have none."""
    return training.get("num_shifts", NUM_SHIFTS), training.get("num_shifts_middle", NUM_SHIFTS_MIDDLE)


def training_record(wall_time_s, fit_info: dict) -> dict:
    """A card's ``training`` entry: the wall time, then the scalar items of the fit's record and
    whether (and how) its runs were extended by joins (``extended``)."""
    record = {"wall_time_s": wall_time_s, **{k: v for k, v in fit_info.items() if isinstance(v, (int, float, str))}}
    if isinstance(fit_info.get("extended"), dict):
        record["extended"] = fit_info["extended"]
    return record


def problem_card(folder, problem, multiple: int, splits, *, settings: dict, training: dict, command: str,
                 before_refit: dict | None = None, extra: dict | None = None) -> dict:
    """The card of the model saved in ``folder`` for ``problem`` at ``multiple`` times its dt; the
    metrics are computed here on the test split of ``splits`` (train, val, test).

    Parameters
    ----------
    folder : path-like
        The model folder.
    problem : Problem
    multiple : int
    splits : tuple of Trajectories
        (train, val, test).
    settings : dict
        {"model": ..., "training": ..., ...}: what the model was trained with.
    training : dict
        The ``training`` entry (:func:`training_record`).
    command : str
        The command that rebuilds the model.
    before_refit : dict, optional
        The metrics before the least-squares refit.
    extra : dict, optional
        More entries (``baselines``, ``sweep``).

    Returns
    -------
    dict
    """
    train, val, test = splits
    return {
        "problem": problem.name, "dt": problem.dt * multiple, "interval_multiple": multiple,
        "data": {"generator": problem.data.generator.__name__, "params": problem.data_params(multiple),
                 "seed": problem.data.seed, "split": list(problem.data.split),
                 "n_train": len(train), "n_val": len(val), "n_test": len(test)},
        "settings": settings,
        "training": training,
        "metrics": model_metrics(load(folder), test, *shifts(settings["training"])),
        "metrics_before_refit": before_refit,
        "rebuild": command,
        **(extra or {}),
    }


def write_card(folder, card: dict) -> dict:
    """Write ``card`` as card.json and its text as CARD.md into the model folder ``folder``, and
    record both in the folder's hashes; return the card.

    Parameters
    ----------
    folder : path-like
        The model folder.
    card : dict
        A problem's card (:func:`problem_card`) or a pipeline model's (a ``data.historian`` entry).

    Returns
    -------
    dict
    """
    folder = Path(folder)
    (folder / CARD_JSON).write_text(json.dumps(card, indent=2, default=str))
    (folder / CARD_MD).write_text(markdown(card))
    record_files(folder, [CARD_JSON, CARD_MD])
    return card


def markdown(card: dict) -> str:
    """CARD.md of ``card``: a pipeline model's (learned from a historian) or a problem's."""
    return _historian_markdown(card) if "historian" in card["data"] else _problem_markdown(card)


def _settings_lines(card: dict) -> list[str]:
    return ["## Settings", "", f"model: `{card['settings']['model']}`", "", f"training: `{card['settings']['training']}`"]


def _training_line(card: dict) -> str:
    t = card["training"]
    return (f"- training: {t['wall_time_s']:.0f} s wall time on this machine, stopped by {t.get('stopped')}, "
            f"best epoch {t.get('best_epoch')}")


def _problem_markdown(card: dict) -> str:
    m, d = card["metrics"], card["data"]
    lines = [f"# Model card: {card['problem']} Deep Koopman, dt = {card['dt']:g} s", "",
             f"Rebuild: `{card['rebuild']}`", "",
             "## Data", "", f"`{d['generator']}` with {d['params']}, seed {d['seed']}, "
             f"split {d['split']} by trajectory: {d['n_train']} train, "
             f"{d['n_val']} validation, {d['n_test']} test trajectories.", "",
             *_settings_lines(card), "",
             "## Metrics (held-out test split)", "",
             f"- test loss (eq. 3.26 without the weight penalty, standardised states): {m['test_loss']:.3e}",
             "- its terms: " + ", ".join(f"{k} {v:.2e}" for k, v in m["test_loss_terms"].items()),
             "- open-loop prediction MAE by horizon (steps): " + ", ".join(f"{h}: {v:.2e}" for h, v in m["prediction_mae"].items()),
             _training_line(card)]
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


def _historian_markdown(card: dict) -> str:
    m, t = card["metrics"], card["metrics_as_trained"]
    h = card["data"]["historian"]
    fmt = lambda d: f"{d['total']:.4f} (pred {d['pred']:.4f}, lin {d['lin']:.4f})"  # noqa: E731
    settings = _settings_lines(card) + [f"; least-squares refit of A and B (dense) on the learned lift: "
                                        f"{card['settings']['refit']}"]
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
        *settings, "",
        "## Metrics (eq. 3.26 without the weight penalty; " + card["scaling"] + ")", "",
        f"- validation days: {fmt(m['val'])}; test days: {fmt(m['test'])}",
        f"- the network as trained, before the refit: validation {fmt(t['val'])}, test {fmt(t['test'])}",
        _training_line(card), ""])


def controller_card(problem, dt: float, label: str, command: str) -> str:
    """CARD.md of a shipped controller folder: Koopman MPC on the model ``label`` of ``problem``
    at ``dt``, with the problem's settings, and the command that rebuilds it.

    Parameters
    ----------
    problem : Problem
    dt : float
        The controller's interval in seconds.
    label : str
        The model it plans on.
    command : str
        The command that rebuilds it.

    Returns
    -------
    str
    """
    return (f"# Controller card: {problem.name}, dt = {dt:g} s\n\nKoopman MPC on the model {label!r}, with the "
            f"problem's settings (`problems/{problem.name}.py`), loaded by `kp.load_controller` without torch or data.\n\n"
            f"Rebuild: `{command}`\n\nIts closed-loop figures: `koopoc run {problem.name}`.\n")
