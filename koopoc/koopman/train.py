"""Training a DeepKoopman (thesis Algorithm 3) and the least-squares refit of its A and B.

Adam on batches of windows; the first ``recon_epochs`` epochs minimise L_recon only, then the full
eq. 3.26 loss. Validation after every epoch computes eq. 3.26 and the open-loop rollout error; the
one ``select`` names picks the best epoch (restored at the end) and drives early stopping, the
loss drives the learning-rate schedule, and both the NaN/inf guard. A time budget
(``time_limit``, 480 s by default) ends training with the best state so far. Training runs in
float32 on one torch thread by default (see ``threads``).
"""
from __future__ import annotations

import copy
import logging
import math
import time

import numpy as np
import torch
from tqdm.auto import tqdm

from ..defaults import NUM_SHIFTS, NUM_SHIFTS_MIDDLE
from ..errors import ArgumentError, KoopocError, TrainingError, check_choice, check_positive
from .edmd import bilinear_terms, equality_constrained, equilibrium_arrays
from .losses import TERMS, evaluate_losses, koopman_losses, rollout_mse, rollout_windows
from .losses import rollout_horizon as _rollout_horizon

logger = logging.getLogger(__name__)

LR_SCHEDULES = ("plateau", "cosine", "constant")


def _check_data(model, data, field):
    from ..data import Trajectories

    if not isinstance(data, Trajectories):
        raise ArgumentError(f"{field}: expected koopoc Trajectories, got {type(data).__name__}")
    if (data.nx, data.nu) != (model.nx, model.nu):
        raise ArgumentError(f"{field}: expected data with nx={model.nx}, nu={model.nu} (the model's), "
                            f"got nx={data.nx}, nu={data.nu}")
    if model.dt is not None and abs(data.dt - model.dt) > 1e-12 * model.dt:
        raise ArgumentError(f"{field}: expected dt={model.dt} (the model's), got {data.dt}")


def _prepare(model, train) -> None:
    """Build the network for the training data (angles, names) and set its scaling, once."""
    if model.dt is not None:
        return  # an already fitted model continues from its weights and keeps its scaling
    wanted = model.config["angles"]
    angles = model._angle_indices(train.angles if wanted is None else wanted, train.state_names)
    inputs = model._encoder_inputs(angles, train.state_names)
    if model.net is None or (model.net.angles, model.net.encoder_states) != inputs:
        model._build(*inputs)
    s = train.scaling()
    model.net.set_scaling(s.x_mean, s.x_std, s.u_std)
    model.scaling, model.dt = s, train.dt
    model.state_names, model.input_names = train.state_names, train.input_names
    model.data_angles = train.angles


def _device(device: str) -> torch.device:
    check_choice(device, "device", ("cpu", "cuda"))
    if device == "cuda" and not torch.cuda.is_available():
        raise ArgumentError("device: expected 'cpu' or an available 'cuda', got 'cuda' but torch sees no CUDA device")
    return torch.device(device)


def _state(net) -> dict:
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


#: Seconds of training ``fit`` allows by default. Chosen so that a default fit, its validation and
#: the refit that may follow end within 10 minutes on a 2-core machine; pass ``time_limit=None``
#: to train for all ``epochs``.
DEFAULT_TIME_LIMIT = 480.0

#: The selection criteria of ``fit(select=...)``.
SELECTIONS = ("rollout", "loss")


class _Validation:
    """The per-epoch validation figures: eq. 3.26 on the windows and the open-loop rollout error."""

    def __init__(self, model, data, steps, stride, horizon, dev):
        X, U = data.windows(steps, stride)
        self.X, self.U = (torch.tensor(a, dtype=torch.float32, device=dev) for a in (X, U))
        self.horizon = horizon
        self.rollout = tuple(torch.tensor(a, dtype=torch.float32, device=dev)
                             for a in rollout_windows(data, self.horizon))
        self.angles = tuple(model.data_angles)

    def __call__(self, net, weights) -> tuple[dict, float]:
        v = evaluate_losses(net, self.X, self.U, **weights).as_floats()
        return v, rollout_mse(net, *self.rollout, angles=self.angles)


def fit(model, train, val=None, *, epochs: int = 200, batch_size: int = 128, lr: float = 1e-3,
        num_shifts: int = NUM_SHIFTS, num_shifts_middle: int = NUM_SHIFTS_MIDDLE, a1: float = 1.0, a2: float = 0.0,
        a3: float = 1e-5, rollout_shifts: int | None = None, a4: float = 1.0, recon_epochs: int = 2,
        patience: int = 20, lr_schedule: str = "plateau",
        grad_clip: float | None = 1.0, time_limit: float | None = DEFAULT_TIME_LIMIT, select: str = "rollout",
        rollout_horizon: int | None = None, window_stride: int | None = None, min_epoch_batches: int = 100,
        refit: str | bool = "auto",
        threads: int | None = 1, device: str = "cpu",
        seed: int | None = None, progress: bool = False, callback=None):
    """Train ``model`` (a :class:`~koopoc.DeepKoopman`) in place and return it.

    Parameters
    ----------
    train, val : Trajectories
        Training and validation data; without ``val`` the training data drive early stopping.
        The first fit takes the scaling, names, angles and dt from ``train``; a later fit
        continues from the current weights (pass ``recon_epochs=0`` to skip the warm-up).
    epochs, batch_size : int
    lr : float
        Adam's learning rate.
    num_shifts, num_shifts_middle : int
        Sp and T of eqs. 3.28-3.29.
    a1, a2, a3 : float
        Loss weights of eq. 3.26.
    rollout_shifts : int, optional
        R of the rollout term L_roll trained beside eq. 3.26 (:mod:`koopoc.koopman.losses`):
        the mean squared standardised state error over R open-loop steps. Default: the rollout
        horizon (below), at most the shortest training or validation trajectory's number of
        steps, so that training fits the prediction it is judged by. Batches are windows of
        max(Sp, T, R) steps; only the first T + 1 states of a window pass through the encoder,
        so a long R costs small matrix products, not encoder passes. Measured on a forced Van
        der Pol oscillator (900 runs of 200 steps, 10 % for validation; mean squared
        standardised error over 200 steps, validation runs): eq. 3.26 alone at Sp = 7 reached
        0.44 and got worse after its first epoch while eq. 3.26 still fell, Sp = 200 alone 0.07,
        eq. 3.26 at Sp = 7 with L_roll at R = 200 0.06 (RBF EDMD with 100 centres: 0.09).
    a4 : float
        The weight of L_roll; 0 trains eq. 3.26 alone (the thesis).
    recon_epochs : int
        Epochs on L_recon alone before the full loss (Algorithm 3: 2). Skipped for state-inclusive
        models, whose L_recon is zero by construction.
    patience : int
        Stop after this many full-loss epochs without a better validation figure (the one
        ``select`` names) and restore the best state.
    lr_schedule : {"plateau", "cosine", "constant"}
        ReduceLROnPlateau on the validation loss of eq. 3.26 (halve after 5 epochs without
        improvement, down to lr / 1000), cosine annealing over the full-loss epochs, or a fixed rate.
    grad_clip : float or None
        Clip the gradient's global norm.
    time_limit : float or None
        Seconds of training, default :data:`DEFAULT_TIME_LIMIT` (480 s); None trains all
        ``epochs``. Checked between batches, with the last validation's duration kept in hand:
        the epoch under way is then validated and training stops with the best state so far
        (``fit_info["stopped"] == "time_limit"``).
    select : {"rollout", "loss"}
        What picks the best epoch and drives early stopping. "rollout" (default): the open-loop
        rollout error on the validation data (:func:`koopoc.koopman.losses.rollout_mse`: each
        trajectory predicted over windows of ``rollout_horizon`` steps from their first state,
        the mean squared standardised error over every step), the figure a user of the model
        sees; a validation loss over a few shifts can keep improving while the 300-step
        prediction diverges. "loss": the training loss without the a3 term (eq. 3.26, the thesis's
        criterion, plus a4 L_roll when a4 > 0).
        Both are recorded every epoch (``history[i]["val"]``, ``history[i]["val_rollout"]``)
        and ``fit_info`` reports both at the best epoch.
    rollout_horizon : int, optional
        H of the rollout error; default the longest validation trajectory's number of steps, at
        most :data:`koopoc.koopman.evaluate.MAX_ROLLOUT_HORIZON` (1000).
    window_stride : int, optional
        Steps between the starts of the training windows (and of the validation windows of eq.
        3.26). Default max(1, max(Sp, T, R) // 10): every window for the short windows of the
        thesis, and for long ones a tenth of the overlapping windows, which share all but a few
        of their steps, so that an epoch costs about what the data are, not Sp times that.
    min_epoch_batches : int
        An epoch is at least this many batches (default 100; 0 for one pass): when the windows
        are few and long, they are drawn again in fresh orders. The learning-rate schedule,
        early stopping and validation count epochs, and with 450 windows of 400 steps an epoch of
        one pass is 4 batches: the plateau schedule had cut the rate a thousandfold and early
        stopping ended training after 300 optimiser steps, in 84 s of a 480 s budget.
    refit : {"auto", True, False}
        After training, refit A and B densely by least squares on the learned lift
        (:func:`refit` with ``keep_eigen_form=False``). "auto" (default): keep the refit only
        when its rollout error on the validation data is not larger and, under
        ``stable="auto"``, its learned eigenvalues are within rho_max (``fit_info["refit"]``
        says whether it was kept, with both errors and the spectral radius); True: always keep
        it (the model is then ``stable=False``, as any least-squares refit); False: no refit.
        Measured on the forced Van der Pol oscillator above: the refit was worse over 200 steps
        in each of nine settings tried, and kept by none.
    threads : int or None
        torch's intra-op threads while training (restored afterwards); None leaves torch's
        setting. Default 1: the batches are small matrix products whose threads mostly wait on
        each other; measured on a 2-core machine under load, one batch of 128 windows took
        14 ms with one thread and 340-850 ms with two.
    device : {"cpu", "cuda"}
    seed : int, optional
        Seeds the batch order (numpy) and torch; default the model's seed.
    progress : bool
        A tqdm bar over epochs with the loss terms and the rollout error; after the first epoch
        its total becomes the epochs expected within ``time_limit``, with the expected time.
    callback : callable, optional
        ``callback(record)`` after each epoch with that epoch's history record (``epoch``,
        ``phase``, ``val`` loss terms, ``val_rollout``, ...): a sweep reports the curve to its
        pruner this way. An exception it raises stops training and propagates (the network
        keeps its last weights).

    Raises
    ------
    KoopocError
        Bad options or data; a loss or gradient that is not finite (the best state so far is
        restored first and the history kept).

    Notes
    -----
    ``fit_info`` holds ``stopped`` ("epochs", "early_stopping" or "time_limit"), ``best_epoch``
    (by ``select``), ``best_val`` (eq. 3.26 without a3 at that epoch), ``best_val_rollout`` and
    ``rollout_horizon``, ``best_epoch_by_loss`` and ``best_epoch_by_rollout``, ``expected_time``
    (seconds, estimated after the first epoch), ``train_time``, and the settings.

    Examples
    --------
    >>> import koopoc as kp
    >>> data = kp.data.dubins_bezier(n_traj=3, n_points=40, seed=0)
    >>> model = kp.DeepKoopman(4, 2, num_real=2, num_complex_pairs=1, widths=(8,))
    >>> model.fit(data, epochs=2).history[-1]["epoch"]
    2
    """
    _check_data(model, train, "train")
    if val is not None:
        _check_data(model, val, "val")
        if abs(val.dt - train.dt) > 1e-12 * train.dt:
            raise ArgumentError(f"val: expected dt={train.dt} (as in train), got {val.dt}")
    for field, v in (("epochs", epochs), ("batch_size", batch_size), ("patience", patience),
                     ("num_shifts_middle", num_shifts_middle)):
        check_positive(v, field, integer=True)
    if not isinstance(min_epoch_batches, (int, np.integer)) or isinstance(min_epoch_batches, bool) \
            or min_epoch_batches < 0:
        raise ArgumentError(f"min_epoch_batches: expected an integer >= 0, got {min_epoch_batches!r}")
    check_positive(num_shifts, "num_shifts", integer=True)
    if window_stride is not None:
        check_positive(window_stride, "window_stride", integer=True)
    if rollout_shifts is not None and (not isinstance(rollout_shifts, (int, np.integer)) or
                                       isinstance(rollout_shifts, bool) or rollout_shifts < 0):
        raise ArgumentError(f"rollout_shifts: expected an integer >= 0 or None, got {rollout_shifts!r}")
    if not isinstance(a4, (int, float, np.number)) or not np.isfinite(a4) or a4 < 0:
        raise ArgumentError(f"a4: expected a finite weight >= 0, got {a4!r}")
    if not (refit in (True, False) or refit == "auto"):
        raise ArgumentError(f"refit: expected 'auto', True or False, got {refit!r}")
    for field, v in (("a1", a1), ("a2", a2), ("a3", a3)):
        if not isinstance(v, (int, float, np.number)) or not np.isfinite(v) or v < 0:
            raise ArgumentError(f"{field}: expected a finite weight >= 0, got {v!r}")
    check_positive(lr, "lr")
    if not isinstance(recon_epochs, (int, np.integer)) or recon_epochs < 0:
        raise ArgumentError(f"recon_epochs: expected an integer >= 0, got {recon_epochs!r}")
    check_choice(lr_schedule, "lr_schedule", LR_SCHEDULES)
    check_choice(select, "select", SELECTIONS)
    if grad_clip is not None:
        check_positive(grad_clip, "grad_clip")
    if time_limit is not None:
        check_positive(time_limit, "time_limit")
    if threads is not None:
        check_positive(threads, "threads", integer=True)
    dev = _device(device)
    seed = model.config["seed"] if seed is None else seed
    t0 = time.perf_counter()
    judged = val if val is not None else train
    try:
        horizon = _rollout_horizon(judged, rollout_horizon)
    except KoopocError as exc:
        raise ArgumentError(f"{'val' if val is not None else 'train'}: {exc}") from None
    if a4 == 0:
        rollout_shifts = 0
    elif rollout_shifts is None:
        shortest = min(int(np.min(d.lengths)) for d in (train, judged))
        rollout_shifts = max(1, min(horizon, shortest))
    steps = max(num_shifts, num_shifts_middle, rollout_shifts)
    stride = max(1, steps // 10) if window_stride is None else int(window_stride)
    _prepare(model, train)
    weights = dict(num_shifts=num_shifts, num_shifts_middle=num_shifts_middle, a1=a1, a2=a2, a3=a3,
                   rollout_shifts=int(rollout_shifts), a4=a4)

    def windows(data, field):
        try:
            X, U = data.windows(steps, stride)
        except KoopocError as exc:
            raise ArgumentError(f"{field}: {exc}") from None
        return (torch.tensor(X, dtype=torch.float32, device=dev),
                torch.tensor(U, dtype=torch.float32, device=dev))

    Xt, Ut = windows(train, "train")
    try:
        validate = _Validation(model, judged, steps, stride, horizon, dev)
    except KoopocError as exc:
        raise ArgumentError(f"{'val' if val is not None else 'train'}: {exc}") from None
    threads_before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    net = model.net.to(dev, torch.float32).train()
    if model.include_state and recon_epochs:
        logger.info("state-inclusive lift: L_recon is zero by construction, skipping %d recon epochs", recon_epochs)
        recon_epochs = 0
    rng = np.random.default_rng(seed)
    history, best, best_state = [], math.inf, _state(net)
    best_by = {"loss": (math.inf, 0), "rollout": (math.inf, 0)}
    since_best, reason, expected_time, val_time = 0, "epochs", None, 0.0
    bar = tqdm(range(1, epochs + 1), desc="DeepKoopman", disable=not progress, leave=False)

    def fail(what, epoch, batch=None):
        net.load_state_dict(best_state)
        model.history, model.fit_info = history, {"stopped": "non-finite", "best_epoch": best_epoch}
        where = f"epoch {epoch}" + ("" if batch is None else f", batch {batch}")
        raise TrainingError(f"training: {what} at {where} (lr {opt.param_groups[0]['lr']:.3g}); restored the "
                            f"best state (epoch {best_epoch}); lower lr or set grad_clip")

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        opt = torch.optim.Adam(net.parameters(), lr=lr)
        full_epochs = max(epochs - recon_epochs, 1)
        sched = (torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=5, min_lr=lr * 1e-3)
                 if lr_schedule == "plateau" else
                 torch.optim.lr_scheduler.CosineAnnealingLR(opt, full_epochs) if lr_schedule == "cosine" else None)
        best_epoch = 0
        try:
            for epoch in bar:
                phase = "recon" if epoch <= recon_epochs else "total"
                if phase == "total" and epoch == recon_epochs + 1:  # compare full-loss epochs only
                    best, best_state, since_best = math.inf, _state(net), 0
                    best_by = {"loss": (math.inf, 0), "rollout": (math.inf, 0)}
                net.train()
                t_epoch, sums, n_seen = time.perf_counter(), None, 0
                n = Xt.shape[0]
                # an epoch of at least min_epoch_batches batches: the windows drawn again in
                # fresh orders, each draw a full permutation
                draws = max(1, math.ceil(min_epoch_batches * batch_size / n)) if min_epoch_batches else 1
                perm = torch.as_tensor(np.concatenate([rng.permutation(n) for _ in range(draws)]), device=dev)
                for batch, start in enumerate(range(0, len(perm), batch_size)):
                    idx = perm[start:start + batch_size]
                    terms = koopman_losses(net, Xt[idx], Ut[idx], **weights)
                    loss = terms.recon if phase == "recon" else terms.total
                    if not torch.isfinite(loss):
                        fail(f"the {phase} loss became {float(loss.detach())}", epoch, batch)
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    norm = torch.nn.utils.clip_grad_norm_(net.parameters(), grad_clip or math.inf)
                    if not torch.isfinite(norm):
                        fail(f"the gradient norm became {float(norm)}", epoch, batch)
                    opt.step()
                    net.project_()
                    vals = torch.stack([getattr(terms, k).detach() for k in TERMS])
                    sums = vals * len(idx) if sums is None else sums + vals * len(idx)
                    n_seen += len(idx)
                    # the last validation's duration in hand, so that the epoch's own ends in time
                    if time_limit is not None and time.perf_counter() - t0 + val_time > time_limit:
                        reason = "time_limit"
                        break
                net.eval()
                t_val = time.perf_counter()
                v, rollout = validate(net, weights)
                val_time = time.perf_counter() - t_val
                monitored_loss = v["recon"] if phase == "recon" else v["unregularised"]
                if not math.isfinite(monitored_loss):
                    fail(f"the validation loss became {monitored_loss}", epoch)
                # the recon warm-up has no dynamics to roll out yet: its epochs compare L_recon
                monitored = monitored_loss if phase == "recon" or select == "loss" else rollout
                train_terms = dict(zip(TERMS, (sums / n_seen).tolist()))
                lr_now = opt.param_groups[0]["lr"]
                now = time.perf_counter()
                history.append({"epoch": epoch, "phase": phase, "lr": lr_now, "train": train_terms, "val": v,
                                "val_rollout": rollout, "epoch_time": now - t_epoch, "time": now - t0})
                for key, value in (("loss", monitored_loss), ("rollout", rollout)):
                    if value < best_by[key][0]:
                        best_by[key] = (value, epoch)
                if monitored < best:
                    best, best_state, best_epoch, since_best = monitored, _state(net), epoch, 0
                elif phase == "total":
                    since_best += 1
                if expected_time is None:
                    # the first epoch sets the pace: the bar's total becomes what the budget allows
                    per_epoch = now - t_epoch
                    n_expected = epochs if time_limit is None else \
                        min(epochs, epoch + max(0, int((time_limit - (now - t0)) // max(per_epoch, 1e-9))))
                    expected_time = (now - t0) + per_epoch * (n_expected - epoch)
                    bar.total = n_expected
                    bar.set_description(f"DeepKoopman (~{expected_time:.0f} s"
                                        + ("" if time_limit is None else f", budget {time_limit:.0f} s") + ")")
                    logger.info("DeepKoopman: %.1f s an epoch; expect %d epochs in %.0f s (time_limit %s, epochs %d)",
                                per_epoch, n_expected, expected_time, time_limit, epochs)
                bar.set_postfix(pred=f"{v['pred']:.2e}", lin=f"{v['lin']:.2e}", val=f"{v['unregularised']:.2e}",
                                rollout=f"{rollout:.2e}", lr=f"{lr_now:.1e}", t=f"{now - t0:.0f}s")
                logger.debug("epoch %d %s: val %s, rollout %.3e", epoch, phase, v, rollout)
                if callback is not None:
                    callback(history[-1])
                if phase == "total" and sched is not None:
                    sched.step(monitored_loss) if lr_schedule == "plateau" else sched.step()
                if reason == "time_limit":
                    break
                if since_best >= patience:
                    reason = "early_stopping"
                    break
        finally:
            bar.close()
            net.to("cpu")
            torch.set_num_threads(threads_before)
    net.load_state_dict(best_state)
    net.eval()
    model.history = history
    at_best = next((h for h in history if h["epoch"] == best_epoch), None)
    model.fit_info = {"stopped": reason, "best_epoch": best_epoch, "select": select,
                      "best_val": None if at_best is None else
                      (at_best["val"]["recon"] if at_best["phase"] == "recon" else at_best["val"]["unregularised"]),
                      "best_val_rollout": None if at_best is None else at_best["val_rollout"],
                      "rollout_horizon": validate.horizon,
                      "best_epoch_by_loss": best_by["loss"][1], "best_epoch_by_rollout": best_by["rollout"][1],
                      "epochs_run": len(history), "expected_time": expected_time, "window_stride": stride,
                      "min_epoch_batches": min_epoch_batches,
                      "train_time": time.perf_counter() - t0, "time_limit": time_limit,
                      "validated_on": "val" if val is not None else "train",
                      **weights, "batch_size": batch_size, "lr": lr, "lr_schedule": lr_schedule,
                      "recon_epochs": recon_epochs, "grad_clip": grad_clip, "seed": seed, "device": device,
                      "threads": threads}
    logger.info("DeepKoopman: %d epochs (%s), best epoch %d by %s, val loss %.3e, rollout error %.3e (H=%d)",
                len(history), reason, best_epoch, select, model.fit_info["best_val"] or math.nan,
                model.fit_info["best_val_rollout"] or math.nan, validate.horizon)
    if refit is False:
        return model
    refitted = _refit_checked(model, train, keep_eigen_form=False, val=None if refit is True else judged,
                              rollout_horizon=validate.horizon)
    info = dict(refitted.fit_info["refit"])
    kept = refit is True or info["kept"]
    if model.config["stable"] == "auto" and refit == "auto":
        info["spectral_radius"] = free_spectral_radius(refitted)
        if info["spectral_radius"] > model.config["rho_max"] * (1 + 1e-9):
            kept = False      # bounded long predictions by default: a refit past the bound is refused
    if kept:    # fit trains ``model`` in place and returns it, refitted or not
        model.net = refitted.net
        if refit == "auto":
            model.net.stable = model.config["stable"]   # within the bound: "auto" holds it unchanged
        else:
            model.config = refitted.config
    model.fit_info = {**refitted.fit_info, "refit": {**info, "kept": kept,
                                                     "by": "always" if refit is True else "rollout and rho_max"}}
    model.fit_info["train_time"] = time.perf_counter() - t0
    return model


def _lstsq_rows(regressors: np.ndarray, targets: np.ndarray, ridge: float = 0.0) -> np.ndarray:
    """Theta with targets ~ regressors @ Theta: minimum-norm least squares, or ridge regression
    with weight ``ridge`` times the mean squared regressor column."""
    if ridge == 0:
        return np.linalg.lstsq(regressors, targets, rcond=None)[0]
    G = regressors.T @ regressors
    return np.linalg.solve(G + ridge * np.trace(G) / len(G) * np.eye(len(G)), regressors.T @ targets)


def refit(model, data, *, keep_eigen_form: bool = True, readout: bool = False, ridge: float = 1e-8,
          input_form: str | None = None, equilibria=None, val=None, rollout_horizon: int | None = None):
    """A copy of ``model`` with A and B (and N, for the bilinear form) refitted by least squares
    on its learned lift; with ``val``, only if that does not worsen the rollout error on ``val``.

    The lift (encoder and scaling) is kept; each row of y+ = A y + B u is fitted to the one-step
    transitions of ``data`` (y = lift(x_k), y+ = lift(x_{k+1})), minimising the squared one-step
    error of the lifted state, which for a state-inclusive lift contains the (scaled) state
    itself: with ``ridge=0`` the refit cannot make the one-step state error on ``data`` worse.
    The states the encoder does not see (``ignorable`` ones, ``periodic_angles``) keep their fixed
    columns, identity in A and zero in each N_i, so the refit keeps the lift's symmetries.

    Parameters
    ----------
    data : Trajectories
    keep_eigen_form : bool
        True: keep the model's form, so that it stays a DeepKoopman that can be trained further:
        each real block is fitted as lambda_i, each complex pair as mu [[cos w, sin w], [-sin w,
        cos w]] (a joint fit of mu cos w and mu sin w over both rows), the state rows as [A_xx
        A_xz] (A_xx diagonal when ``stable=True``), and B in full. Under ``stable=True``
        eigenvalues the fit puts at or above rho_max are clipped just inside (logged); a
        ``stable="auto"`` model's refit is plain least squares, marked ``stable=False`` (the
        two share their parameters' meaning), since a bound applied after the fit would make it
        no longer the least-squares fit. False: a dense A (k, k) and B,
        replacing the block form (eigenvalues then unconstrained).
    readout : bool
        Also fit a linear read-out x = C y for a phi-only (``include_state=False``) model; the
        exported LiftedModel then carries C. State-inclusive models read x out exactly already.
    input_form : {None, "linear", "bilinear"}
        None keeps the model's form. "bilinear" on a linear model adds full N_i, fitted with A and
        B (y+ = A y + B u + sum_i u_i N_i y on the same learned lift): the cheap way to a bilinear
        model from a trained linear one. "linear" drops a bilinear model's N_i.
    ridge : float
        Ridge weight, relative to the mean squared regressor (0: plain least squares). Learned
        features are often nearly collinear, and plain least squares then puts huge weights on
        their differences (|A_xz| ~ 4e4 on a Dubins model): the one-step fit improves while the
        multi-step rollout, which feeds those weights predicted rather than true features, can
        get far worse (7-step error 4000x worse in the eigen form there). The default 1e-8 kept
        |A_xz| below 1 and improved the 1-, 7- and 100-step errors on that model; check on
        validation data.
    equilibria : sequence of (x_e, u_e), optional
        Hold each lift(x_e) fixed under u_e exactly, as :class:`koopoc.EDMD` does
        (``keep_eigen_form=False`` only: the block form has too few free entries to hold them).
    val : Trajectories, optional
        Validation data: the refit is kept only when its open-loop rollout error on ``val``
        (:func:`koopoc.koopman.losses.rollout_mse`, as ``fit(select="rollout")`` selects by) is
        not larger than the model's own; otherwise the result is a copy of ``model`` as it was.
        A least-squares fit of one-step transitions can make the long prediction worse, and a
        dense refit can put an eigenvalue outside the unit circle. ``fit_info["refit"]`` records
        ``kept`` and both errors. Without ``val`` the refit is always returned.
    rollout_horizon : int, optional
        H of that rollout error (default: the longest ``val`` trajectory, as in ``fit``).

    Returns
    -------
    DeepKoopman
        A new model (float64 network); ``model`` is not changed.

    Examples
    --------
    >>> import koopoc as kp
    >>> data = kp.data.dubins_bezier(n_traj=3, n_points=40, seed=0)
    >>> model = kp.DeepKoopman(4, 2, num_real=2, num_complex_pairs=1, widths=(8,)).fit(data, epochs=1)
    >>> model.refit(data).A.shape
    (8, 8)
    """
    model._require_net(fitted=True)
    _check_data(model, data, "data")
    if val is not None:
        _check_data(model, val, "val")
    new = _refit(model, data, keep_eigen_form=keep_eigen_form, readout=readout, ridge=ridge, input_form=input_form,
                 equilibria=equilibria)
    if val is None:
        return new
    horizon = _rollout_horizon(val, rollout_horizon)
    windows = rollout_windows(val, horizon)
    before, after = (rollout_mse(m.torch_module(torch.float64), *(torch.tensor(a) for a in windows),
                                 angles=model.data_angles) for m in (model, new))
    verdict = {"kept": bool(after <= before), "val_rollout_before": before, "val_rollout_after": after,
               "rollout_horizon": horizon}
    if verdict["kept"]:
        new.fit_info["refit"].update(verdict)
        return new
    logger.info("refit: rollout error on val %.3e against %.3e as trained (H=%d); kept the trained A and B",
                after, before, horizon)
    same = copy.copy(model)
    same.net, same.history = model.torch_module(torch.float64), list(model.history)
    same.fit_info = {**model.fit_info, "refit": {**new.fit_info["refit"], **verdict}}
    return same


_refit_checked = refit   # fit's own ``refit`` option hides the function's name there


def free_spectral_radius(model) -> float:
    """The spectral radius of the learned part of ``model``'s A: the rows and columns of the
    states the encoder sees and of the features (an ignorable state or periodic angle is an
    integrator whose eigenvalue 1 is fixed, not learned)."""
    free = np.flatnonzero(model.torch_module().free_columns.numpy())
    A = model.A
    return float(np.abs(np.linalg.eigvals(A[np.ix_(free, free)])).max()) if len(free) else 0.0


def _refit(model, data, *, keep_eigen_form, readout, ridge, input_form, equilibria):
    """The least-squares refit of :func:`refit`, always returned."""
    if not isinstance(ridge, (int, float, np.number)) or not np.isfinite(ridge) or ridge < 0:
        raise ArgumentError(f"ridge: expected a finite number >= 0, got {ridge!r}")
    check_choice(input_form, "input_form", (None, "linear", "bilinear"))
    if equilibria is not None and keep_eigen_form:
        raise ArgumentError("equilibria: available with keep_eigen_form=False (a dense A), got keep_eigen_form=True")
    held = None if equilibria is None else equilibrium_arrays(equilibria, model.nx, model.nu)
    new = copy.copy(model)
    new.net = model.torch_module(torch.float64)
    if new.config.get("stable") == "auto":
        # least squares, not bounded: the fitted eigenvalues are what the data say (stable="auto"
        # and stable=False share the raw parameters, so the values keep their meaning); fit's
        # own refit takes it only within rho_max
        new.config = {**new.config, "stable": False}
        new.net.stable = False
    if input_form is not None:
        new.config = {**model.config, "input_form": input_form}
        net0 = new.net
        net0.N = torch.nn.Parameter(torch.zeros(net0.nu, net0.k, net0.k, dtype=torch.float64)) \
            if input_form == "bilinear" else None
    new.history, new.fit_info = list(model.history), {**model.fit_info, "refit": {
        "keep_eigen_form": keep_eigen_form, "readout": readout, "ridge": ridge, "n_samples": data.n_samples,
        "equilibria": None if held is None else [[x.tolist(), u.tolist()] for x, u in zip(*held)],
        "input_form": new.config.get("input_form", "linear") if input_form is None else input_form}}
    net = new.net
    X = np.concatenate([x[:-1] for x in data.x_list])
    Xn = np.concatenate([x[1:] for x in data.x_list])
    U = np.concatenate(data.u_list) / net.u_std.numpy()
    with torch.no_grad():
        Y, Yn = (net.encode(torch.tensor(a)).numpy() for a in (X, Xn))
    nx, r, m, k, nu = net.nx, net.num_real, net.m, net.k, net.nu
    off = nx if net.include_state else 0   # where K's rows start in y
    A = np.zeros((k, k))
    Bs = np.zeros((k, nu))
    # The unseen states' columns are fixed (identity in A, zero in N; see KoopmanNet.free_columns):
    # their known part leaves the targets and their columns leave the regressors.
    unseen = np.flatnonzero(net.free_columns.numpy() == 0)
    Yn = Yn - Y * (1 - net.free_columns.numpy())
    free_y = np.flatnonzero(net.free_columns.numpy())
    # bilinear form: every row also regresses on u_i y (its row of each N_i), in full
    BY = bilinear_terms(Y[:, free_y], U) if net.N is not None else np.zeros((len(Y), 0))
    Ns = np.zeros((nu, k, k))
    Ns_free = Ns[:, :, free_y]
    if not keep_eigen_form:
        Z, solve = np.hstack([Y[:, free_y], U, BY]), (lambda Z_, T_: _lstsq_rows(Z_, T_, ridge))
        if held is None:
            W = solve(Z, Yn)
        else:
            with torch.no_grad():
                Y_e = net.encode(torch.tensor(held[0])).numpy()
            U_e = held[1] / net.u_std.numpy()
            Ye_free = Y_e[:, free_y]
            Z_e = np.hstack([Ye_free, U_e, bilinear_terms(Ye_free, U_e) if net.N is not None else np.zeros((len(Y_e), 0))])
            W = equality_constrained(solve, Z, Yn, Z_e, Y_e - Y_e * (1 - net.free_columns.numpy()))
        nf = len(free_y)   # W's rows: [A^T; B^T; N_1^T; ...] over the free columns only
        A[:, free_y], Bs = W[:nf].T, W[nf:nf + nu].T
        if BY.size:
            Ns[:, :, free_y] = W[nf + nu:].T.reshape(k, nu, nf).transpose(1, 0, 2)
    else:
        if net.include_state:   # state rows: x+ from (x or x_i), z and u
            for i in range(nx):
                cols = [j for j in ([i] if net.stable is True else range(nx)) if j not in unseen]
                theta = _lstsq_rows(np.hstack([Y[:, cols], Y[:, nx:], U, BY]), Yn[:, i], ridge)
                c = len(cols) + m
                A[i, cols], A[i, nx:], Bs[i] = theta[:len(cols)], theta[len(cols):c], theta[c:c + nu]
                Ns_free[:, i] = theta[c + nu:].reshape(nu, -1) if BY.size else 0
        for j in range(r):      # real blocks: y_j+ = lambda y_j + B_j u
            row = off + j
            theta = _lstsq_rows(np.hstack([Y[:, [row]], U, BY]), Yn[:, row], ridge)
            A[row, row], Bs[row] = theta[0], theta[1:1 + nu]
            Ns_free[:, row] = theta[1 + nu:].reshape(nu, -1) if BY.size else 0
        for p in range(net.num_complex_pairs):
            i = off + r + 2 * p  # [y_i+; y_i+1+] = [[c, s], [-s, c]] [y_i; y_i+1] + B u, stacked
            y1, y2, z, zb = Y[:, i], Y[:, i + 1], np.zeros_like(U), np.zeros_like(BY)
            reg = np.vstack([np.column_stack([y1, y2, U, z, BY, zb]), np.column_stack([y2, -y1, z, U, zb, BY])])
            theta = _lstsq_rows(reg, np.concatenate([Yn[:, i], Yn[:, i + 1]]), ridge)
            c, s = theta[:2]
            A[i, i], A[i, i + 1], A[i + 1, i], A[i + 1, i + 1] = c, s, -s, c
            Bs[i], Bs[i + 1] = theta[2:2 + nu], theta[2 + nu:2 + 2 * nu]
            if BY.size:
                rest, n_by = theta[2 + 2 * nu:], BY.shape[1]
                Ns_free[:, i], Ns_free[:, i + 1] = rest[:n_by].reshape(nu, -1), rest[n_by:].reshape(nu, -1)
        Ns[:, :, free_y] = Ns_free
    A[unseen, unseen] = 1.0
    with torch.no_grad():
        net.B.copy_(torch.tensor(Bs))
        if net.N is not None:
            net.N.copy_(torch.tensor(Ns))
        if not keep_eigen_form:
            net.A_dense = torch.nn.Parameter(torch.tensor(A))
        else:
            net.A_dense = None      # a dense refit before would otherwise hide the new block form
            _set_structured(net, A, off)
        if readout and not net.include_state:
            net.C_readout = torch.tensor(_lstsq_rows(Y, np.concatenate([x[:-1] for x in data.x_list])).T)
    return new


def _set_structured(net, A, off) -> None:
    """Write a block-form A into the eigenvalue (and state-row) parameters of ``net``."""
    from .deep import inverse_tanh, logit   # the inverses of the bounded maps of `stable`

    r, rho, nx = net.num_real, net.rho_max, net.nx
    lam, d = np.diag(A)[off:off + r], np.diag(A)[:off]
    i = off + r + 2 * np.arange(net.num_complex_pairs)
    mu, omega = np.hypot(A[i, i], A[i, i + 1]), np.arctan2(A[i, i + 1], A[i, i])
    if net.stable is True:
        clipped = int(np.sum(np.abs(np.concatenate([lam, mu, d])) >= rho * (1 - 1e-6)))
        if clipped:
            logger.warning("refit: %d eigenvalue(s) at or above rho_max=%g clipped just inside", clipped, rho)
        lam, mu, d = inverse_tanh(lam / rho), logit(mu / rho), inverse_tanh(d / rho)
    for param, value in ((net.real_param, lam), (net.radius_param, mu), (net.angle_param, omega)):
        param.copy_(torch.tensor(value))
    if net.include_state:
        net.state_param.copy_(torch.tensor(d if net.stable is True else A[:nx, :nx]))
        net.A_xz.copy_(torch.tensor(A[:nx, nx:]))
