"""The one training path of a problem's Deep Koopman model, which ``koopoc run``, ``koopoc train``,
``koopoc sweep`` and the pipeline job all call, so that each of them trains the same models from
the same problem, settings and seeds:

1. :func:`lift_settings`: the DeepKoopman and fit settings at a control interval, with a sweep
   trial's drawn settings over them;
2. :func:`train_lifts`: the lift and each ensemble member (``ModelSpec.ensemble_seeds``), trained
   alike on the data and its mirror image (``ModelSpec.symmetry``), A and B refitted by least
   squares where the problem says so (``ModelSpec.refit``), each saved to its folder;
3. :func:`lifted_models`: from those folders (trained now or shipped), the models a problem's
   Koopman MPCs run on: the lift as saved and, with ``ModelSpec.bilinear_refit``, the bilinear
   refits of every lift, refitted on their rollouts (``ModelSpec.rollout_refit``) and averaged.
"""
from __future__ import annotations

import inspect
import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Mapping

from ..errors import ArgumentError, FileError
from ..koopman import learner_class, load
from ..koopman.ensemble import average
from ..problem import member_folder

log = logging.getLogger(__name__)

#: The label of the Deep Koopman model (the first lift as saved) in reports and model tables.
DEEP = "Deep Koopman"


def refit_label(spec) -> str:
    """The label of the bilinear refit of ``spec``'s lifts (their average when it has members).

    Parameters
    ----------
    spec : ModelSpec

    Returns
    -------
    str
    """
    n = 1 + len(spec.ensemble_seeds)
    return f"{DEEP}, bilinear refit" + (f", average of {n}" if n > 1 else "")


def deep_labels(spec) -> tuple:
    """The labels of ``spec``'s Deep Koopman models: the lift, and its bilinear refit where it
    has one; none without Deep Koopman settings.

    Parameters
    ----------
    spec : ModelSpec

    Returns
    -------
    tuple of str
    """
    if not spec.deep:
        return ()
    return (DEEP, refit_label(spec)) if spec.bilinear_refit else (DEEP,)


def judged_label(problem, multiple: int = 1) -> str:
    """The Deep Koopman model a sweep judges: the one the problem's controller of record at
    ``multiple`` plans on when that is a Deep Koopman model (its bilinear refit), else the lift.

    Parameters
    ----------
    problem : Problem
    multiple : int, default 1

    Returns
    -------
    str
    """
    label = problem.model.controllers.get(multiple, (None, None))[0]
    return label if problem.model.bilinear_refit and label == refit_label(problem.model) else DEEP


def lift_settings(problem, multiple: int = 1, overrides: Mapping | None = None, *,
                  training: Mapping | None = None) -> tuple[dict, dict]:
    """(DeepKoopman settings, fit settings) of ``problem`` at ``multiple`` times its dt: the
    problem's (:meth:`koopoc.Problem.training_at`), then ``training`` over the fit settings (a
    sweep's budget), then each of ``overrides`` (a sweep trial's drawn settings) sent where its
    name belongs.

    Parameters
    ----------
    problem : Problem
    multiple : int, default 1
        Control interval multiple.
    overrides : mapping, optional
        {name: value}, each a parameter of :class:`koopoc.DeepKoopman` or of its ``fit``.
    training : mapping, optional
        Fit settings over the problem's, before ``overrides``.

    Returns
    -------
    tuple of dict
    """
    deep, fit = dict(problem.model.deep), {**problem.training_at(multiple), **(training or {})}
    if overrides:
        deep_names, fit_names = setting_names()
        for name, value in overrides.items():
            if name in deep_names:
                deep[name] = value
            elif name in fit_names:
                fit[name] = value
            else:
                raise ArgumentError(f"search_space: {name!r} is neither a DeepKoopman nor a fit setting")
    return deep, fit


def setting_names() -> tuple[set, set]:
    """(the parameters of :class:`koopoc.DeepKoopman`, those of its ``fit``), as name sets."""
    from ..koopman.train import fit

    deep = set(inspect.signature(learner_class().__init__).parameters) - {"self", "nx", "nu"}
    return deep, set(inspect.signature(fit).parameters) - {"model", "train", "val"}


@dataclass(frozen=True)
class Lift:
    """One trained lift: its seed (None: the model's own; else an ensemble member's), the folder
    it was saved to, the model as saved, its training's wall time and, where asked for, the lift
    as trained before the least-squares refit (a LiftedModel)."""

    seed: int | None
    folder: Path
    model: object
    wall_time_s: float
    as_trained: object = None


def train_lifts(spec, train, val, folder, *, deep: Mapping | None = None, training: Mapping | None = None,
                refit_options: Mapping | None = None, callback: Callable | None = None, progress: bool = False,
                keep_as_trained: bool = False) -> list[Lift]:
    """Train the Deep Koopman lift of ``spec`` and each of its ensemble members, on ``train`` and
    ``val`` and, under ``spec.symmetry``, their mirror images; refit A and B by least squares on
    each learned lift when ``spec.refit``; save the lift to ``folder`` and each member beside it
    (:func:`koopoc.problem.member_folder`).

    Parameters
    ----------
    spec : ModelSpec
        The model's settings, refit, symmetry and ensemble seeds.
    train, val : Trajectories
        Training and validation data (as the problem splits them, before the mirror image).
    folder : path-like
        The lift's model folder.
    deep, training : mapping, optional
        DeepKoopman and fit settings (default ``spec.deep`` and ``spec.training``; a problem's
        at a control interval or with a sweep trial's drawn settings: :func:`lift_settings`).
    refit_options : mapping, optional
        Keyword arguments of ``DeepKoopman.refit`` for the least-squares refit.
    callback : callable, optional
        ``callback(model, record)`` after each epoch of the first lift's training, with the
        DeepKoopman being trained and the epoch's history record (a sweep's pruner); the members
        train without it.
    progress : bool, default False
        Show training progress.
    keep_as_trained : bool, default False
        Keep each lift as trained before the refit (:attr:`Lift.as_trained`), for a model card.

    Returns
    -------
    list of Lift
        The lift, then each member.
    """
    DeepKoopman = learner_class()
    deep = dict(spec.deep if deep is None else deep)
    training = dict(spec.training if training is None else training)
    fit_train, fit_val = spec.augmented(train), spec.augmented(val)
    lifts = []
    for seed in (None, *spec.ensemble_seeds):
        model = DeepKoopman(train.nx, train.nu, **(deep if seed is None else {**deep, "seed": seed}))
        hook = None if callback is None or seed is not None else (lambda record, m=model: callback(m, record))
        start = time.perf_counter()
        model.fit(fit_train, fit_val, progress=progress, **({"callback": hook} if hook else {}), **training)
        wall = time.perf_counter() - start
        as_trained = model.to_lifted() if keep_as_trained else None
        if spec.refit:
            model = model.refit(fit_train, **(refit_options or {}))
        path = Path(model.save(folder if seed is None else member_folder(folder, seed)))
        lifts.append(Lift(seed, path, model, wall, as_trained))
    return lifts


def shipped_lifts(problem, multiple: int) -> list[Path] | None:
    """The folders of the problem's shipped lift at ``multiple`` and of its ensemble members, or
    None when the problem ships none there; a missing member is an error.

    Parameters
    ----------
    problem : Problem
    multiple : int

    Returns
    -------
    list of Path or None
    """
    shipped = problem.model.shipped.get(multiple)
    if not shipped or not Path(shipped, "model.json").exists():
        return None
    folders = [Path(shipped)] + [Path(member_folder(shipped, s)) for s in problem.model.ensemble_seeds]
    for f in folders[1:]:
        if not (f / "model.json").exists():
            raise FileError(f"{f}: the ensemble member is missing (expected it beside {shipped}; "
                            f"`koopoc train {problem.name}` trains them all)")
    return folders


def lifted_models(problem, folders, train, val, *, bilinear: bool = True) -> dict:
    """The models a problem's Koopman MPCs run on, from its lifts' folders (the lift, then its
    members): {``DEEP``: the lift as saved, :func:`refit_label`: the bilinear refits of every
    lift on ``train``'s (mirrored) data, rollout-refitted where the problem says so, averaged}.
    The refit is left out without ``bilinear`` or ``ModelSpec.bilinear_refit``.

    Parameters
    ----------
    problem : Problem
    folders : sequence of path-like
        The lift's folder, then each member's (:func:`train_lifts`, :func:`shipped_lifts`).
    train, val : Trajectories
        Training and validation data, before the mirror image.
    bilinear : bool, default True
        Fit the bilinear refit (False where its controller is shipped).

    Returns
    -------
    dict
        {label: LiftedModel}
    """
    spec = problem.model
    models = {DEEP: load(folders[0])}
    if spec.bilinear_refit and bilinear:
        DeepKoopman = learner_class()   # torch only when a model is refitted
        fit_train = spec.augmented(train)
        # dense A: with full N_i the eigenvalue form buys nothing, and on the cart-pole it let
        # A + 2 N reach a spectral radius of 2.5 (1.2 dense), which overflows a 60-step rollout
        equilibria = spec.equilibria or None
        refits = [DeepKoopman.load(f).refit(fit_train, input_form="bilinear", keep_eigen_form=False,
                                            equilibria=equilibria) for f in folders]
        if spec.rollout_refit is not None:
            from ..koopman.rollout_refit import (
                rollout_refit,  # torch, as the refits above
            )

            refits = rollout_refit(refits, fit_train, equilibria=equilibria, val=spec.augmented(val),
                                   **spec.rollout_refit)
            log.info("rollout refit: %s", refits[0].fit_info["rollout_refit"])
        refits = [r.to_lifted() for r in refits]
        models[refit_label(spec)] = refits[0] if len(refits) == 1 else average(refits)
    return models


def deep_models(problem, multiple: int, train, val, folder, *, retrain: bool = False, skip=(),
                progress: bool = False) -> dict:
    """The Deep Koopman models of ``problem`` at ``multiple`` (:func:`lifted_models`): on its
    shipped lifts, or, with ``retrain`` or none shipped, on lifts trained now
    (:func:`train_lifts`) and saved under ``folder/models/<name>-x<multiple>``; empty when the
    problem has no Deep Koopman model. A label in ``skip`` (a shipped controller's, or one not
    asked for) is not fitted; where that is the bilinear refit, the ensemble's members, which only
    it averages, are not trained either.

    Parameters
    ----------
    problem : Problem
    multiple : int
    train, val : Trajectories
    folder : path-like
        The run's folder.
    retrain : bool, default False
    skip : collection of str, optional
    progress : bool, default False

    Returns
    -------
    dict
        {label: LiftedModel}
    """
    if not problem.model.deep:
        return {}
    bilinear = refit_label(problem.model) not in skip
    folders = None if retrain else shipped_lifts(problem, multiple)
    if folders is None:
        deep, training = lift_settings(problem, multiple)
        spec = problem.model if bilinear else replace(problem.model, ensemble_seeds=())
        lifts = train_lifts(spec, train, val, Path(folder) / "models" / f"{problem.name}-x{multiple}",
                            deep=deep, training=training, progress=progress)
        folders = [lift.folder for lift in lifts]
    return lifted_models(problem, folders, train, val, bilinear=bilinear)
