"""Accuracy of any LiftedModel (EDMD or deep alike) on held-out Trajectories, in numpy.

- :func:`prediction_errors`: open-loop multi-step errors in physical units at chosen horizons;
- :func:`koopman_loss`: the thesis eq. 3.26 loss terms without the weight penalty, on the
  standardised state;
- :func:`one_step_mse`: the next-lifted-state error of thesis eq. 4.3 (the EDMD figure);
- :func:`rollout_error`: the open-loop rollout error Deep Koopman training selects by;
- :func:`open_loop_errors`: :func:`prediction_errors`' figures with a diverging model counted, not raised;
- :func:`baseline_comparison`: a model's errors beside DMDc's and an RBF EDMD's on the same data,
  with a verdict that says when it loses.
"""
from __future__ import annotations

import operator

import numpy as np

from ..data.trajectories import Trajectories
from ..errors import ArgumentError, check_positive
from ..mpc.base import wrap_angle
from .base import LiftedModel
from .dictionaries import Identity, ThinPlateRBF
from .edmd import EDMD
from .residual import check_model_data, one_step_mse

__all__ = ["MAX_ROLLOUT_HORIZON", "baseline_comparison", "errors_table", "koopman_loss", "one_step_mse",
           "open_loop_errors", "prediction_errors", "rollout_error", "rollout_horizon", "rollout_windows"]


#: The longest validation rollout run by default (steps). Longer trajectories (a historian of
#: days) are cut into windows this long: one open-loop prediction over thousands of steps says
#: more about the drift of the data than about the model.
MAX_ROLLOUT_HORIZON = 1000


def rollout_horizon(data, horizon=None) -> int:
    """The rollout horizon H for ``data``: ``horizon`` if given, else the longest trajectory's
    number of steps, at most :data:`MAX_ROLLOUT_HORIZON`.

    Parameters
    ----------
    data : Trajectories
        The data to be rolled out.
    horizon : int, optional
        The horizon to use instead.

    Returns
    -------
    int
    """
    if not isinstance(data, Trajectories):
        raise ArgumentError(f"data: expected koopoc Trajectories, got {type(data).__name__}")
    longest = int(np.max(data.lengths)) if len(data) else 0
    if longest < 1:
        raise ArgumentError("data: expected a trajectory with at least one step for the rollout error, got none")
    if horizon is None:
        return min(longest, MAX_ROLLOUT_HORIZON)
    check_positive(horizon, "rollout_horizon", integer=True)
    return int(horizon)


def rollout_windows(data, horizon: int):
    """Every trajectory of ``data`` cut into consecutive windows of ``horizon`` steps (the last
    piece, and a trajectory shorter than ``horizon``, is a shorter window of its own).

    Returns
    -------
    X0 : ndarray (n, nx)
        The first state of each window.
    U : ndarray (n, horizon, nu)
        Its inputs, zero-padded past its end.
    X : ndarray (n, horizon, nx)
        The states after each input, padded with the last one.
    mask : ndarray (n, horizon)
        1 where a step belongs to the window, 0 on the padding.

    Parameters
    ----------
    data : Trajectories
        The data to cut.
    horizon : int
        Steps per window.
    """
    check_positive(horizon, "rollout_horizon", integer=True)
    starts = [(i, s) for i, T in enumerate(data.lengths) for s in range(0, int(T), horizon)]
    if not starts:
        raise ArgumentError("data: expected a trajectory with at least one step for the rollout error, got none")
    n, nx, nu = len(starts), data.nx, data.nu
    X0, U, X, mask = np.zeros((n, nx)), np.zeros((n, horizon, nu)), np.zeros((n, horizon, nx)), np.zeros((n, horizon))
    xs, us = data.x_list, data.u_list
    for w, (i, s) in enumerate(starts):
        steps = min(horizon, len(us[i]) - s)
        X0[w] = xs[i][s]
        U[w, :steps], X[w, :steps], mask[w, :steps] = us[i][s:s + steps], xs[i][s + 1:s + 1 + steps], 1.0
        X[w, steps:] = xs[i][s + steps]
    return X0, U, X, mask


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

    Parameters
    ----------
    model : LiftedModel
        The model (a DeepKoopman through its ``to_lifted()``).
    data : Trajectories
        The data it is judged on.
    horizons : sequence of int, default (1, 5, 10, 20, 50)
        Steps ahead.
    stride : int, default 1
        Steps between window starts.
    wrap_angles : bool, default True
        Wrap angle errors to [-pi, pi).

    Returns
    -------
    dict of lists, one entry per horizon (and ``n_windows``):
        ``mae``: mean ``|e|`` over windows and states; ``rmse``: sqrt(mean e^2);
        ``relative``: sqrt(sum_w ||e_w||^2) / sqrt(sum_w ||x_w||^2), the Frobenius norm of all
        errors over that of the true states at that horizon (2-norm over states, pooled over
        windows); ``rmse_standardized``: the rmse of e / model.x_std;
        ``rmse_per_state``: (n_horizons, nx) rmse of each state.

    Examples
    --------
    >>> errs = prediction_errors(model, test, horizons=(1, 10, 50))      # doctest: +SKIP
    >>> print(errors_table(errs))                                         # doctest: +SKIP
    """
    check_model_data(model, data)
    check_positive(stride, "stride", integer=True)
    try:
        hs = [operator.index(h) for h in np.atleast_1d(np.asarray(horizons, dtype=object))]
    except TypeError:
        hs = []
    if not hs or any(h < 1 for h in hs):
        raise ArgumentError(f"horizons: expected a sequence of positive integers, got {horizons!r}")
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

    Parameters
    ----------
    errors : dict
        What :func:`prediction_errors` returned.

    Returns
    -------
    str

    Examples
    --------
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
    """The thesis eq. 3.26 loss (without the a3 ``||W||^2`` weight penalty) of ``model`` on ``data``.

    With Sp = ``num_shifts``, T = ``num_shifts_middle``, the windows x_1..x_{M+1}, u_1..u_M of
    every trajectory (M = max(Sp, T) transitions, starts k = 0, stride, ...),
    s(x) = (x - model.x_mean) / model.x_std, and the open-loop lifted rollout
    y_0 = lift(x_1), y_m = A y_{m-1} + B u_m:

    - L_recon = mean over windows and states of (s(x_1) - s(decode(lift(x_1))))^2;
    - L_pred = (1 / Sp) sum_{m=1..Sp} mean (s(x_{m+1}) - s(decode(y_m)))^2;
    - L_lin = (1 / T) sum_{m=1..T} mean (lift(x_{m+1}) - y_m)^2, in the model's own lifted
      coordinates (whatever scaling its lift contains), mean over lifted components;
    - L_inf = ``max |s(x_1) - s(decode(lift(x_1)))| + max |s(x_2) - s(decode(y_1))|``, each max
      over all windows and states (Lusch et al. 2018);
    - total = a1 (L_recon + L_pred) + L_lin + a2 L_inf.

    T counts the one-step-apart linearity comparisons, as Lusch et al.'s ``num_shifts_middle``
    and koopoc's training losses (``koopoc.koopman.losses``) do, so the deep model's
    unregularised training figure and this one agree; eq. 3.29 as printed, 1/(T-1) sum to T-1,
    is ``num_shifts_middle=T - 1``. Angles are not wrapped (as in training). Returns a dict
    with ``recon``, ``pred``, ``lin``, ``inf``, ``total`` and ``n_windows``.

    Parameters
    ----------
    model : LiftedModel
        The model (a DeepKoopman through its ``to_lifted()``).
    data : Trajectories
        The data it is judged on.
    num_shifts, num_shifts_middle : int
        Sp and T.
    a1, a2 : float
        Weights of the reconstruction and prediction terms and of L_inf.
    stride : int, default 1
        Steps between window starts.

    Returns
    -------
    dict

    Examples
    --------
    >>> koopman_loss(model, test, num_shifts=7, num_shifts_middle=7)["total"]    # doctest: +SKIP
    """
    check_model_data(model, data)
    check_positive(num_shifts, "num_shifts", integer=True)
    check_positive(num_shifts_middle, "num_shifts_middle", integer=True)
    check_positive(stride, "stride", integer=True)
    for name, a in (("a1", a1), ("a2", a2)):
        if not isinstance(a, (int, float, np.number)) or not np.isfinite(a) or a < 0:
            raise ArgumentError(f"{name}: expected a finite weight >= 0, got {a!r}")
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


def rollout_error(model: LiftedModel, data: Trajectories, horizon: int | None = None) -> dict:
    """The open-loop rollout error that ``DeepKoopman.fit(select="rollout")`` selects by, for
    any LiftedModel, in numpy.

    Each trajectory of ``data`` is cut into consecutive windows of H steps
    (:func:`rollout_windows`; a trajectory or last piece shorter than H is a window of its own
    length); each window is predicted open loop from its first state with its inputs (lift,
    ``advance``, decode); the error e = x_hat - x (angles ``model.angles`` wrapped to
    (-pi, pi]) is divided by ``model.x_std`` and squared, and ``mse`` is its mean over every
    predicted step and state of every window. H is ``horizon``, or the longest trajectory's
    number of steps (at most :data:`MAX_ROLLOUT_HORIZON`). A prediction that overflows gives inf.

    Parameters
    ----------
    model : LiftedModel
        The model (a DeepKoopman through its ``to_lifted()``).
    data : Trajectories
        The data it is judged on.
    horizon : int, optional
        Steps per rollout window (default :func:`rollout_horizon` of ``data``).

    Returns
    -------
    dict
        ``mse``, ``horizon``, ``n_windows``.

    Examples
    --------
    >>> rollout_error(model, val)["mse"]                                  # doctest: +SKIP
    """
    check_model_data(model, data)
    H = rollout_horizon(data, horizon)
    X0, U, X, mask = rollout_windows(data, H)
    Y, total = model.lift(X0), 0.0
    for t in range(H):
        with np.errstate(over="ignore", invalid="ignore"):
            Y = model.advance(Y, U[:, t])
        if not np.all(np.isfinite(Y)):
            return {"mse": float("inf"), "horizon": H, "n_windows": int(len(X0))}
        e = model.decode(Y) - X[:, t]
        if model.angles:
            idx = list(model.angles)
            e[:, idx] = wrap_angle(e[:, idx])
        total += float(np.sum(((e / model.x_std) ** 2) * mask[:, t, None]))
    mse = total / (mask.sum() * model.nx)
    return {"mse": float(mse) if np.isfinite(mse) else float("inf"), "horizon": H, "n_windows": int(len(X0))}


def open_loop_errors(model: LiftedModel, data: Trajectories, horizons, stride: int = 1) -> dict:
    """:func:`prediction_errors`' ``relative`` and ``rmse`` at ``horizons`` (ascending), with a
    prediction that overflows counted as inf from the step it does instead of raising: the
    figures for comparing models some of which may diverge.

    Parameters
    ----------
    model : LiftedModel
        The model (a DeepKoopman through its ``to_lifted()``).
    data : Trajectories
        The data it is judged on.
    horizons : sequence of int
        Steps ahead, ascending.
    stride : int, default 1
        Steps between window starts.

    Returns
    -------
    dict
        ``relative`` and ``rmse`` (lists, one per horizon), ``diverged_at`` (the first step whose
        lifted state is not finite, or None) and ``n_windows``.
    """
    check_model_data(model, data)
    check_positive(stride, "stride", integer=True)
    horizons = list(horizons)
    if not horizons or horizons != sorted(set(horizons)) or horizons[0] < 1:
        raise ArgumentError(f"horizons: expected ascending positive integers, got {horizons!r}")
    X, U = data.windows(max(horizons), stride)
    Y, out = model.lift(X[:, 0]), {"relative": [], "rmse": [], "diverged_at": None}
    wanted = set(horizons)
    for t in range(1, max(horizons) + 1):
        with np.errstate(over="ignore", invalid="ignore"):
            Y = model.advance(Y, U[:, t - 1])
        if out["diverged_at"] is None and not np.all(np.isfinite(Y)):
            out["diverged_at"] = t
        if t not in wanted:
            continue
        if out["diverged_at"] is not None:
            out["relative"].append(float("inf"))
            out["rmse"].append(float("inf"))
            continue
        e = model.decode(Y) - X[:, t]
        if model.angles:
            idx = list(model.angles)
            e[:, idx] = wrap_angle(e[:, idx])
        out["relative"].append(float(np.linalg.norm(e) / max(np.linalg.norm(X[:, t]), np.finfo(float).tiny)))
        out["rmse"].append(float(np.sqrt(np.mean(e ** 2))))
    out["n_windows"] = int(X.shape[0])
    return out


def baseline_comparison(model, train: Trajectories, test: Trajectories, *, horizons=(1, 10, 100, 300),
                        rbf_centers: int = 100, seed: int = 0, stride: int = 1, label: str = "Deep Koopman") -> dict:
    """A trained model's open-loop errors beside DMDc's and an RBF EDMD's fitted on the same data.

    The baselines are ``EDMD(Identity())`` (DMDc) and ``EDMD(ThinPlateRBF(rbf_centers,
    seed=seed))`` with every other setting at its default, both fitted on ``train`` (the data
    ``model`` was trained on). All three predict every window of ``test`` (starts 0, stride,
    ... of each trajectory, windows of the longest horizon) open loop; at each horizon the
    error is :func:`prediction_errors`' ``relative`` (the Frobenius norm of the errors over that
    of the true states, angles wrapped) and ``rmse``. A model whose prediction overflows gets inf
    from that step on, rather than an exception.

    Parameters
    ----------
    model : LiftedModel or DeepKoopman
        A DeepKoopman is compared through its ``to_lifted()``, the model MPC uses.
    train, test : Trajectories
    horizons : sequence of int
        Steps ahead; those longer than the longest ``test`` trajectory are dropped (listed in
        ``dropped_horizons``).
    rbf_centers, seed : int
        The RBF baseline's centres and their seed.
    stride : int
        Between window starts.
    label : str
        The model's name in the table and the verdict.

    Returns
    -------
    dict
        ``horizons``, ``dropped_horizons``, ``n_windows``, ``errors`` ({name: {"relative",
        "rmse", "diverged_at"}}, the model first), ``loses_to`` (the baselines with a smaller
        relative error at the longest horizon), ``verdict`` (one plain sentence, saying so when
        the model loses) and ``table`` (markdown).

    Examples
    --------
    >>> result = baseline_comparison(deep, train, test)                    # doctest: +SKIP
    >>> print(result["verdict"])                                           # doctest: +SKIP
    Deep Koopman loses at 300 steps to RBF EDMD: relative error 0.41 against 0.3 (RBF EDMD).
    """
    lifted = model.to_lifted() if hasattr(model, "to_lifted") and not isinstance(model, LiftedModel) else model
    check_model_data(lifted, test)
    if not isinstance(train, Trajectories):
        raise ArgumentError(f"train: expected koopoc Trajectories, got {type(train).__name__}")
    if (train.nx, train.nu) != (lifted.nx, lifted.nu):
        raise ArgumentError(f"train: expected nx={lifted.nx}, nu={lifted.nu} (as the model), got nx={train.nx}, "
                            f"nu={train.nu}")
    check_positive(stride, "stride", integer=True)
    try:
        hs = sorted({operator.index(h) for h in np.atleast_1d(np.asarray(horizons, dtype=object))})
    except TypeError:
        hs = []
    if not hs or hs[0] < 1:
        raise ArgumentError(f"horizons: expected a sequence of positive integers, got {horizons!r}")
    longest = int(np.max(test.lengths))
    kept = [h for h in hs if h <= longest]
    if not kept:
        raise ArgumentError(f"horizons: expected at least one horizon within the longest test trajectory "
                            f"({longest} steps), got {hs}")
    models = {label: lifted,
              "DMDc": EDMD(Identity()).fit(train),
              "RBF EDMD": EDMD(ThinPlateRBF(rbf_centers, seed=seed)).fit(train)}
    errors = {name: open_loop_errors(m, test, kept, stride) for name, m in models.items()}
    n_windows = errors[label].pop("n_windows")
    for e in list(errors.values())[1:]:
        e.pop("n_windows")
    H = kept[-1]
    mine = errors[label]["relative"][-1]
    loses_to = [name for name in list(errors)[1:] if errors[name]["relative"][-1] < mine]
    worse_at = {name: [h for h, a, b in zip(kept, errors[label]["relative"], errors[name]["relative"]) if b < a]
                for name in list(errors)[1:]}

    def fmt(v):
        return "diverged" if not np.isfinite(v) else f"{v:.3g}"

    others = list(errors)[1:]

    def against(names):
        return " and ".join(f"{fmt(errors[n]['relative'][-1])} ({n})" for n in names)

    if loses_to:
        verdict = (f"{label} loses at {H} steps to {' and '.join(loses_to)}: relative error {fmt(mine)} against "
                   f"{against(loses_to)}.")
    else:
        verdict = (f"{label} beats {' and '.join(others)} at {H} steps: relative error {fmt(mine)} against "
                   f"{against(others)}.")
        shorter = sorted({h for hs_ in worse_at.values() for h in hs_})
        if shorter:
            verdict += (f" It loses at {', '.join(map(str, shorter))} steps to "
                        + " and ".join(n for n, w in worse_at.items() if w) + ".")
    rows = ["| model | " + " | ".join(f"{h} step" + ("s" if h > 1 else "") for h in kept) + " |",
            "|---" * (len(kept) + 1) + "|"]
    rows += [f"| {name} | " + " | ".join(fmt(v) for v in e["relative"]) + " |" for name, e in errors.items()]
    return {"horizons": kept, "dropped_horizons": [h for h in hs if h > longest], "n_windows": n_windows,
            "errors": errors, "loses_to": loses_to, "verdict": verdict,
            "table": "relative open-loop error on the test data\n\n" + "\n".join(rows)}
