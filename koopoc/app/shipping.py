"""``koopoc train``: train a problem's Deep Koopman model (the lift and its ensemble members, on the
one training path, :mod:`koopoc.app.training`) and ship it: each model folder with its model card
(data, settings, seed, metrics, training time and the command that rebuilds it)."""
from __future__ import annotations

from pathlib import Path

from ..koopman import load
from ..koopman.evaluate import baseline_comparison
from .cache import cached_data
from .cards import model_metrics, problem_card, shifts, training_record, write_card
from .training import DEEP, lift_settings, train_lifts

BASELINE_HORIZONS = (1, 10, 100, 300)   # issue 21's horizons; those past the test runs are dropped


def train_and_ship(problem, multiple: int, folder, *, progress: bool = True,
                   command: str = "") -> list[tuple[Path, dict]]:
    """Train the Deep Koopman model of ``problem`` at ``multiple`` times its dt and each of its
    ensemble members, save the model to ``folder`` and each member beside it with its card, and
    return (folder, card) of each (the model's first).

    Parameters
    ----------
    problem : Problem
    multiple : int
        Control interval multiple.
    folder : path-like
        The model's folder (the members': :func:`koopoc.problem.member_folder`).
    progress : bool, default True
    command : str, optional
        The command the cards name as rebuilding them (default: ``koopoc train`` with these
        arguments).

    Returns
    -------
    list of tuple
    """
    data = cached_data(problem, multiple, progress=progress)
    train, val, test = data.split(problem.data.split, seed=problem.data.seed)
    deep, training = lift_settings(problem, multiple)
    lifts = train_lifts(problem.model, train, val, folder, deep=deep, training=training, progress=progress,
                        keep_as_trained=problem.model.refit)
    command = command or f"koopoc train {problem.name} --interval {multiple} --out {folder}"
    cards = []
    for lift in lifts:
        before_refit = model_metrics(lift.as_trained, test, *shifts(training)) if problem.model.refit else None
        comparison = baseline_comparison(load(lift.folder), train, test, horizons=BASELINE_HORIZONS, label=DEEP)
        baselines = {k: comparison[k] for k in ("horizons", "dropped_horizons", "n_windows", "errors", "loses_to",
                                                "verdict", "table")}
        settings = {"model": problem.model.deep_settings(lift.seed), "training": training,
                    "refit": problem.model.refit, "symmetry": problem.model.symmetry}
        cards.append((lift.folder, write_card(lift.folder, problem_card(
            lift.folder, problem, multiple, (train, val, test), settings=settings,
            training=training_record(lift.wall_time_s, lift.model.fit_info), command=command,
            before_refit=before_refit, extra={"baselines": baselines}))))
    return cards
