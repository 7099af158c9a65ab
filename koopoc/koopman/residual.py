"""The one-step error of a lifted model in its own lifted space (thesis eq. 4.3).

The figure EDMD reports for its training and validation data and one of the figures of
:mod:`koopoc.koopman.evaluate` (which shows it as ``evaluate.one_step_mse``). It lives below both:
evaluating a model against EDMD baselines needs EDMD, and EDMD's fit needs this figure.
"""
from __future__ import annotations

import numpy as np

from ..data.trajectories import Trajectories
from ..errors import ArgumentError, check_choice
from .base import LiftedModel


def check_model_data(model, data) -> None:
    """Raise a koopoc error unless ``model`` is a LiftedModel and ``data`` Trajectories of its
    sizes: the check every figure of :mod:`koopoc.koopman.evaluate` starts with.

    Parameters
    ----------
    model : LiftedModel
        The model to be judged.
    data : Trajectories
        The data it is judged on.
    """
    if not isinstance(model, LiftedModel):
        raise ArgumentError(f"model: expected a koopoc LiftedModel, got {type(model).__name__}")
    if not isinstance(data, Trajectories):
        raise ArgumentError(f"data: expected koopoc Trajectories, got {type(data).__name__}")
    if (data.nx, data.nu) != (model.nx, model.nu):
        hint = " (for a time-delay model, pass its dictionary's embed(data))" if data.nx != model.nx else ""
        raise ArgumentError(f"data: expected nx={model.nx}, nu={model.nu} (the model's), got nx={data.nx}, "
                            f"nu={data.nu}{hint}")


def check_transitions(model, data) -> Trajectories:
    """``data`` after :func:`check_model_data`, refused where it holds no transition.

    Parameters
    ----------
    model : LiftedModel
        The model.
    data : Trajectories
        Its data.

    Returns
    -------
    Trajectories
        ``data``.
    """
    check_model_data(model, data)
    if data.n_samples == 0:
        raise ArgumentError("data: expected at least one transition (x_t, u_t, x_t+1), got none")
    return data


def _residual_blocks(model, data):
    """The one-step residuals of each trajectory with a transition, in order."""
    for x, u in check_transitions(model, data):
        if len(u):
            Y = model.lift(x)
            yield Y[1:] - model.advance(Y[:-1], u)


def one_step_residuals(model: LiftedModel, data: Trajectories) -> np.ndarray:
    """r_t = lift(x_{t+1}) - A lift(x_t) - B u_t [- sum_i u_t,i N_i lift(x_t)] for every
    transition of ``data``, trajectory after trajectory: (n_transitions, k).

    Parameters
    ----------
    model : LiftedModel
        The lifted model (a DeepKoopman's ``to_lifted()``); its ``advance`` gives the
        prediction, with the bilinear terms when it has them.
    data : Trajectories
        Transitions in the model's own states and inputs (``nx`` and ``nu`` the model's; for a
        time-delay model, its dictionary's ``embed(data)``), with at least one transition.

    Returns
    -------
    ndarray (n_transitions, k)
        One row r_t per transition, the rows of each trajectory in time order, trajectory after
        trajectory.

    Raises
    ------
    KoopocError
        When ``model`` is not a LiftedModel, ``data`` not Trajectories, their dimensions differ,
        or ``data`` holds no transition.

    Examples
    --------
    >>> one_step_residuals(model, data).shape                              # doctest: +SKIP
    (600, 2)
    """
    return np.concatenate(list(_residual_blocks(model, data)))


def one_step_mse(model: LiftedModel, data: Trajectories, *, reduction: str = "elements") -> float:
    """Squared one-step error in the lifted space, ||lift(x_{t+1}) - A lift(x_t) - B u_t||^2
    (with the bilinear term for a bilinear model).

    Over all transitions of ``data``: ``reduction="elements"`` averages over transitions and
    the k lifted components (the "mean squared error" of a regression library);
    ``"samples"`` sums over the components and averages over transitions, thesis eq. 4.3 read
    literally (k times the first). The value is in the model's lifted coordinates, so it
    compares models only with the same lift.

    Parameters
    ----------
    model : LiftedModel
        The model (a DeepKoopman through its ``to_lifted()``).
    data : Trajectories
        The data it is judged on.
    reduction : {"elements", "samples"}, default "elements"
        Average over transitions and lifted components, or sum over the components.

    Returns
    -------
    float

    Examples
    --------
    >>> one_step_mse(model, val)                                          # doctest: +SKIP
    """
    check_choice(reduction, "reduction", {"elements", "samples"})
    total, count = 0.0, 0
    for e in _residual_blocks(model, data):
        total, count = total + float(np.sum(e**2)), count + len(e)
    return total / count / (model.k if reduction == "elements" else 1)
