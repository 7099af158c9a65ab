"""Accuracy of any LiftedModel (EDMD or deep alike) on held-out Trajectories, in numpy.

- :func:`prediction_errors`: open-loop multi-step errors in physical units at chosen horizons;
- :func:`koopman_loss`: the thesis eq. 3.26 loss terms without the weight penalty, on the
  standardised state;
- :func:`one_step_mse`: the next-lifted-state error of thesis eq. 4.3 (the EDMD figure).
"""
from __future__ import annotations

import operator

import numpy as np

from ..data.trajectories import Trajectories
from ..errors import KoopocError, check_choice, check_positive
from ..mpc.base import wrap_angle
from .base import LiftedModel

__all__ = ["errors_table", "koopman_loss", "one_step_mse", "prediction_errors"]


def _check(model, data) -> None:
    if not isinstance(model, LiftedModel):
        raise KoopocError(f"model: expected a koopoc LiftedModel, got {type(model).__name__}")
    if not isinstance(data, Trajectories):
        raise KoopocError(f"data: expected koopoc Trajectories, got {type(data).__name__}")
    if (data.nx, data.nu) != (model.nx, model.nu):
        raise KoopocError(f"data: expected nx={model.nx}, nu={model.nu} (as the model), got nx={data.nx}, nu={data.nu}")


def _lift_windows(model: LiftedModel, X: np.ndarray) -> np.ndarray:
    """lift of every state of windows X (n, m, nx) -> (n, m, k)."""
    n, m, nx = X.shape
    return model.lift(X.reshape(-1, nx)).reshape(n, m, model.k)


def prediction_errors(model: LiftedModel, data: Trajectories, horizons=(1, 5, 10, 20, 50), *, stride: int = 1,
                      wrap_angles: bool = True) -> dict:
    """Open-loop prediction errors at each horizon over all windows of ``data``.

    From every window start x_k (k = 0, stride, 2 stride, ... of each trajectory, one batched
    ``model.predict`` with that window's inputs) the prediction x_hat_{k+h} is compared with
    x_{k+h} for each h in ``horizons``: e = x_hat - x, in physical units, with angle errors
    (``model.angles``) wrapped to [-pi, pi) when ``wrap_angles``. Every horizon uses the same
    windows, those of length max(horizons); trajectories shorter than that are skipped.

    Returns
    -------
    dict of lists, one entry per horizon (and ``n_windows``):
        ``mae``: mean |e| over windows and states; ``rmse``: sqrt(mean e^2);
        ``relative``: sqrt(sum_w ||e_w||^2) / sqrt(sum_w ||x_w||^2), the Frobenius norm of all
        errors over that of the true states at that horizon (2-norm over states, pooled over
        windows); ``rmse_standardized``: the rmse of e / model.x_std;
        ``rmse_per_state``: (n_horizons, nx) rmse of each state.

    Example
    -------
    >>> errs = prediction_errors(model, test, horizons=(1, 10, 50))      # doctest: +SKIP
    >>> print(errors_table(errs))                                         # doctest: +SKIP
    """
    _check(model, data)
    check_positive(stride, "stride", integer=True)
    try:
        hs = [operator.index(h) for h in np.atleast_1d(np.asarray(horizons, dtype=object))]
    except TypeError:
        hs = []
    if not hs or any(h < 1 for h in hs):
        raise KoopocError(f"horizons: expected a sequence of positive integers, got {horizons!r}")
    X, U = data.windows(max(hs), stride)
    X_hat = model.predict(X[:, 0], U)
    out = {"horizon": hs, "n_windows": int(X.shape[0]), "mae": [], "rmse": [], "relative": [],
           "rmse_standardized": [], "rmse_per_state": []}
    for h in hs:
        e = X_hat[:, h] - X[:, h]
        if wrap_angles and model.angles:
            idx = list(model.angles)
            e[:, idx] = wrap_angle(e[:, idx])
        out["mae"].append(float(np.mean(np.abs(e))))
        out["rmse"].append(float(np.sqrt(np.mean(e**2))))
        out["relative"].append(float(np.linalg.norm(e) / max(np.linalg.norm(X[:, h]), np.finfo(float).tiny)))
        out["rmse_standardized"].append(float(np.sqrt(np.mean((e / model.x_std) ** 2))))
        out["rmse_per_state"].append(np.sqrt(np.mean(e**2, axis=0)).tolist())
    return out


def errors_table(errors: dict) -> str:
    """A markdown table of :func:`prediction_errors` (horizon, MAE, RMSE, relative).

    Example
    -------
    >>> print(errors_table({"horizon": [1], "mae": [0.1], "rmse": [0.2], "relative": [0.01]}))
    | horizon | MAE | RMSE | relative |
    |---|---|---|---|
    | 1 | 0.1 | 0.2 | 0.01 |
    """
    rows = ["| horizon | MAE | RMSE | relative |", "|---|---|---|---|"]
    rows += [f"| {h} | {a:.3g} | {r:.3g} | {q:.3g} |"
             for h, a, r, q in zip(errors["horizon"], errors["mae"], errors["rmse"], errors["relative"])]
    return "\n".join(rows)


def koopman_loss(model: LiftedModel, data: Trajectories, num_shifts: int, num_shifts_middle: int,
                 a1: float = 1.0, a2: float = 0.0, *, stride: int = 1) -> dict:
    """The thesis eq. 3.26 loss (without the a3 ||W||^2 weight penalty) of ``model`` on ``data``.

    With Sp = ``num_shifts``, T = ``num_shifts_middle``, the windows x_1..x_{M+1}, u_1..u_M of
    every trajectory (M = max(Sp, T) transitions, starts k = 0, stride, ...),
    s(x) = (x - model.x_mean) / model.x_std, and the open-loop lifted rollout
    y_0 = lift(x_1), y_m = A y_{m-1} + B u_m:

    - L_recon = mean over windows and states of (s(x_1) - s(decode(lift(x_1))))^2;
    - L_pred = (1 / Sp) sum_{m=1..Sp} mean (s(x_{m+1}) - s(decode(y_m)))^2;
    - L_lin = (1 / T) sum_{m=1..T} mean (lift(x_{m+1}) - y_m)^2, in the model's own lifted
      coordinates (whatever scaling its lift contains), mean over lifted components;
    - L_inf = max |s(x_1) - s(decode(lift(x_1)))| + max |s(x_2) - s(decode(y_1))|, each max
      over all windows and states (Lusch et al. 2018);
    - total = a1 (L_recon + L_pred) + L_lin + a2 L_inf.

    T counts the one-step-apart linearity comparisons, as Lusch et al.'s ``num_shifts_middle``
    and koopoc's training losses (``koopoc.koopman.losses``) do, so the deep model's
    unregularised training figure and this one agree; eq. 3.29 as printed, 1/(T-1) sum to T-1,
    is ``num_shifts_middle=T - 1``. Angles are not wrapped (as in training). Returns a dict
    with ``recon``, ``pred``, ``lin``, ``inf``, ``total`` and ``n_windows``.

    Example
    -------
    >>> koopman_loss(model, test, num_shifts=7, num_shifts_middle=7)["total"]    # doctest: +SKIP
    """
    _check(model, data)
    check_positive(num_shifts, "num_shifts", integer=True)
    check_positive(num_shifts_middle, "num_shifts_middle", integer=True)
    check_positive(stride, "stride", integer=True)
    for name, a in (("a1", a1), ("a2", a2)):
        if not isinstance(a, (int, float, np.number)) or not np.isfinite(a) or a < 0:
            raise KoopocError(f"{name}: expected a finite weight >= 0, got {a!r}")
    Sp, T = int(num_shifts), int(num_shifts_middle)
    X, U = data.windows(max(Sp, T), stride)
    n = X.shape[0]

    def s(x):
        return (x - model.x_mean) / model.x_std

    lifted = _lift_windows(model, X[:, : T + 1])  # lift(x_1) .. lift(x_{T+1})
    recon_err = s(X[:, 0]) - s(model.decode(lifted[:, 0]))
    y, pred_terms, lin_terms, first_pred_err = lifted[:, 0], [], [], None
    for m in range(1, max(Sp, T) + 1):
        y = model.advance(y, U[:, m - 1])
        if m <= Sp:
            err = s(X[:, m]) - s(model.decode(y))
            pred_terms.append(np.mean(err**2))
            first_pred_err = err if m == 1 else first_pred_err
        if m <= T:
            lin_terms.append(np.mean((lifted[:, m] - y) ** 2))
    recon, pred, lin = float(np.mean(recon_err**2)), float(np.mean(pred_terms)), float(np.mean(lin_terms))
    inf = float(np.max(np.abs(recon_err)) + np.max(np.abs(first_pred_err)))
    return {"recon": recon, "pred": pred, "lin": lin, "inf": inf,
            "total": float(a1 * (recon + pred) + lin + a2 * inf), "n_windows": int(n)}


def one_step_mse(model: LiftedModel, data: Trajectories, *, reduction: str = "elements") -> float:
    """Squared one-step error in the lifted space, ||lift(x_{t+1}) - A lift(x_t) - B u_t||^2
    (with the bilinear term for a bilinear model).

    Over all transitions of ``data``: ``reduction="elements"`` averages over transitions and
    the k lifted components (the "mean squared error" of a regression library);
    ``"samples"`` sums over the components and averages over transitions, thesis eq. 4.3 read
    literally (k times the first). The value is in the model's lifted coordinates, so it
    compares models only with the same lift.

    Example
    -------
    >>> one_step_mse(model, val)                                          # doctest: +SKIP
    """
    _check(model, data)
    check_choice(reduction, "reduction", {"elements", "samples"})
    if data.n_samples == 0:
        raise KoopocError("data: expected at least one transition, got none")
    total, count = 0.0, 0
    for x, u in data:
        if len(u) == 0:
            continue
        Y = model.lift(x)
        e = Y[1:] - model.advance(Y[:-1], u)
        total, count = total + float(np.sum(e**2)), count + len(u)
    return total / count / (model.k if reduction == "elements" else 1)
