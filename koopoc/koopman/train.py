"""Training a DeepKoopman (thesis Algorithm 3): the :class:`Trainer` and its :class:`TrainOptions`.

Adam on batches of windows; the first ``recon_epochs`` epochs minimise L_recon only, then the full
eq. 3.26 loss. Validation after every epoch computes eq. 3.26 and the open-loop rollout error; the
one ``select`` names picks the best epoch (restored at the end) and drives early stopping, the
loss drives the learning-rate schedule, and both the NaN/inf guard. A time budget
(``time_limit``, 480 s by default) ends training with the best state so far. Training runs in
float32 on one torch thread by default (see ``threads``).

The trainer sees the model only through its public surface: :meth:`~koopoc.DeepKoopman.check_data`,
:meth:`~koopoc.DeepKoopman.prepare` (which builds the network and takes the data's scaling),
the network ``net`` it trains in place, and the ``history`` and ``fit_info`` it writes. The
least-squares refit after training is :func:`koopoc.koopman.refit.refit`'s.
``DeepKoopman.fit(train, val, **options)`` is ``Trainer(TrainOptions(**options)).fit(model, train, val)``.
"""
from __future__ import annotations

import dataclasses
import inspect
import logging
import math
import time
from typing import Callable

import numpy as np
import torch
from tqdm.auto import tqdm

from ..defaults import NUM_SHIFTS, NUM_SHIFTS_MIDDLE
from ..errors import ArgumentError, KoopocError, TrainingError, check_choice, check_optional_number, check_positive
from ..data.joins import extend_runs, median_step
from .losses import MAX_ROLLOUT_HORIZON, TERMS, evaluate_losses, koopman_losses, rollout_mse, rollout_windows
from .losses import rollout_horizon as _rollout_horizon
from .refit import free_spectral_radius
from .refit import refit as least_squares_refit

logger = logging.getLogger(__name__)

LR_SCHEDULES = ("plateau", "cosine", "constant")

#: Seconds of training ``fit`` allows by default. Chosen so that a default fit, its validation and
#: the refit that may follow end within 10 minutes on a 2-core machine; pass ``time_limit=None``
#: to train for all ``epochs``.
DEFAULT_TIME_LIMIT = 480.0

#: The selection criteria of ``fit(select=...)``.
SELECTIONS = ("rollout", "loss")


def _state(net) -> dict:
    return {k: v.detach().clone() for k, v in net.state_dict().items()}


@dataclasses.dataclass(frozen=True)
class TrainOptions:
    """The settings of a training run: the keyword options of ``DeepKoopman.fit``, checked once.

    Parameters
    ----------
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
        (:func:`koopoc.koopman.refit.refit` with ``keep_eigen_form=False``). "auto" (default):
        keep the refit only when its rollout error on the validation data is not larger and, under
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
    lin_scale : float, optional
        c >= 0: each lifted component's L_lin error divided by (s_j + c) / (1 + c), s_j its
        standard deviation over the batch (:func:`koopoc.koopman.losses.koopman_losses`), a
        consistency weight between the absolute units (None, default) and the scale-free
        variance-divided one (c = 0). Measured on the 1,000 x 200 Van der Pol data
        (:doc:`/learning`): c = 0.1 gave 0.69 at 300 steps against the default's 0.80, and RBF
        EDMD's 0.44.
    a5 : float
        The weight of L_relift (default 0: off): the rollout continued ``relift_extend`` steps past
        the window (with the inputs of the batch's previous window) and, every 10th step, its features
        compared with the encoder's features of its own read-out,
        ``|phi(x_hat_m) - z_m|^2`` (weighted as L_lin, ``lin_scale``), so that the prediction stays a
        lift of the state it predicts beyond the horizon the data cover. Measured on the same
        data with ``lin_scale=0.1``: 0.65 at 300 steps at weight 1, 0.66 at weight 10.
    relift_extend : int, optional
        The steps L_relift continues the rollout past the window; default half the window.
    extend_runs : float or None
        Train and validate on runs this many times longer than the longest training run
        (default 2; at most :data:`koopoc.koopman.evaluate.MAX_ROLLOUT_HORIZON` steps), made by
        joining the recorded runs where their states meet (:func:`koopoc.data.extend_runs`,
        the training runs among themselves, the validation runs among themselves), so that the
        rollout trained (L_roll) and the rollout error that selects the model see past the
        recorded length; None (or 1) trains on the runs as recorded. Training takes the runs
        that reach the length with every join within ``join_tolerance``, the validation rollout
        error every validation run as far as its joins reach, and the validation loss (eq.
        3.26 and L_roll, which drives the learning-rate schedule) the validation runs that reach
        the length; this is done when at least half the training runs and one validation run
        reach it, otherwise the runs as recorded are used (``fit_info["extended"]`` says which,
        and why). Not done where nothing runs past the recorded length: ``a4=0``, or
        ``rollout_shifts`` or ``rollout_horizon`` given no longer than the training runs. The
        scaling and the refit's least squares take the recorded runs. Measured on a forced Van
        der Pol oscillator (1,000 runs of 200 steps, :doc:`/learning`): 300-step error 0.39-0.40
        over four seeds against 0.80 on the recorded runs (RBF EDMD 0.44).
    join_tolerance : float, optional
        The largest join distance, inclusive, in states divided by the training data's std (for
        the validation runs' joins too); default the training data's median sampling step
        (:func:`koopoc.data.median_step`).
    partial_windows : bool
        Also train on the windows that run past their trajectory's end, cut there: starts every
        ``window_stride`` steps while max(Sp, T) steps remain, L_roll over the steps that exist
        (default False: whole windows only, so that with windows as long as the runs each run
        gives one window from its first state). Measured on the same data: 0.83 at 300 steps
        against the default's 0.80.

    Raises
    ------
    KoopocError
        Bad options (when the options are made) or data (when training starts); a loss or
        gradient that is not finite (the best state so far is restored first and the history
        kept).

    Notes
    -----
    ``fit_info`` holds ``stopped`` ("epochs", "early_stopping" or "time_limit"), ``best_epoch``
    (by ``select``), ``best_val`` (eq. 3.26 without a3 at that epoch), ``best_val_rollout`` and
    ``rollout_horizon``, ``best_epoch_by_loss`` and ``best_epoch_by_rollout``, ``expected_time``
    (seconds, estimated after the first epoch), ``train_time``, and the settings.

    Examples
    --------
    >>> from koopoc.koopman.train import TrainOptions
    >>> TrainOptions(epochs=50, lr=3e-3).epochs
    50
    >>> TrainOptions(lr_schedule="step")
    Traceback (most recent call last):
    ...
    koopoc.errors.ArgumentError: lr_schedule: expected one of ['constant', 'cosine', 'plateau'], got 'step'
    """

    epochs: int = 200
    batch_size: int = 128
    lr: float = 1e-3
    num_shifts: int = NUM_SHIFTS
    num_shifts_middle: int = NUM_SHIFTS_MIDDLE
    a1: float = 1.0
    a2: float = 0.0
    a3: float = 1e-5
    rollout_shifts: int | None = None
    a4: float = 1.0
    recon_epochs: int = 2
    patience: int = 20
    lr_schedule: str = "plateau"
    grad_clip: float | None = 1.0
    time_limit: float | None = DEFAULT_TIME_LIMIT
    select: str = "rollout"
    rollout_horizon: int | None = None
    window_stride: int | None = None
    min_epoch_batches: int = 100
    refit: str | bool = "auto"
    threads: int | None = 1
    device: str = "cpu"
    seed: int | None = None
    progress: bool = False
    callback: Callable | None = None
    lin_scale: float | None = None
    a5: float = 0.0
    relift_extend: int | None = None
    partial_windows: bool = False
    extend_runs: float | None = 2.0
    join_tolerance: float | None = None

    def __post_init__(self):
        for field in ("epochs", "batch_size", "patience", "num_shifts_middle"):
            check_positive(getattr(self, field), field, integer=True)
        m = self.min_epoch_batches
        if not isinstance(m, (int, np.integer)) or isinstance(m, bool) or m < 0:
            raise ArgumentError(f"min_epoch_batches: expected an integer >= 0, got {m!r}")
        check_positive(self.num_shifts, "num_shifts", integer=True)
        if self.window_stride is not None:
            check_positive(self.window_stride, "window_stride", integer=True)
        r = self.rollout_shifts
        if r is not None and (not isinstance(r, (int, np.integer)) or isinstance(r, bool) or r < 0):
            raise ArgumentError(f"rollout_shifts: expected an integer >= 0 or None, got {r!r}")
        check_optional_number(self.lin_scale, "lin_scale", 0)
        e = self.relift_extend
        if e is not None and (not isinstance(e, (int, np.integer)) or isinstance(e, bool) or e < 0):
            raise ArgumentError(f"relift_extend: expected an integer >= 0 or None, got {e!r}")
        check_optional_number(self.extend_runs, "extend_runs", 1, "factor")
        check_optional_number(self.join_tolerance, "join_tolerance", 0, "distance")
        if not isinstance(self.partial_windows, (bool, np.bool_)):
            raise ArgumentError(f"partial_windows: expected True or False, got {self.partial_windows!r}")
        if not (self.refit in (True, False) or self.refit == "auto"):
            raise ArgumentError(f"refit: expected 'auto', True or False, got {self.refit!r}")
        for field in ("a1", "a2", "a3", "a4", "a5"):
            v = getattr(self, field)
            if not isinstance(v, (int, float, np.number)) or not np.isfinite(v) or v < 0:
                raise ArgumentError(f"{field}: expected a finite weight >= 0, got {v!r}")
        check_positive(self.lr, "lr")
        if not isinstance(self.recon_epochs, (int, np.integer)) or self.recon_epochs < 0:
            raise ArgumentError(f"recon_epochs: expected an integer >= 0, got {self.recon_epochs!r}")
        check_choice(self.lr_schedule, "lr_schedule", LR_SCHEDULES)
        check_choice(self.select, "select", SELECTIONS)
        if self.grad_clip is not None:
            check_positive(self.grad_clip, "grad_clip")
        if self.time_limit is not None:
            check_positive(self.time_limit, "time_limit")
        if self.threads is not None:
            check_positive(self.threads, "threads", integer=True)
        check_choice(self.device, "device", ("cpu", "cuda"))
        if self.device == "cuda" and not torch.cuda.is_available():
            raise ArgumentError("device: expected 'cpu' or an available 'cuda', got 'cuda' but torch sees no CUDA device")


def _partial_windows(data, steps: int, stride: int, min_steps: int):
    """Windows of ``steps`` steps from every ``stride``-th start with at least ``min_steps`` steps
    left, those past the trajectory's end padded (its last state, zero input) and masked:
    X (m, steps+1, nx), U (m, steps, nu), mask (m, steps)."""
    Xs, Us, Ms = [], [], []
    for x, u in zip(data.x_list, data.u_list):
        for s in range(0, len(u) - min_steps + 1, stride):
            n = min(steps, len(u) - s)
            X = np.repeat(x[-1:], steps + 1, 0)
            X[:n + 1] = x[s:s + n + 1]
            U = np.zeros((steps, u.shape[1]))
            U[:n] = u[s:s + n]
            Xs.append(X), Us.append(U), Ms.append(np.arange(steps) < n)
    return np.stack(Xs), np.stack(Us), np.stack(Ms).astype(float)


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


class Trainer:
    """Trains DeepKoopman models with one set of :class:`TrainOptions`.

    Parameters
    ----------
    options : TrainOptions, optional
        The settings (default ``TrainOptions()``); frozen, so one trainer trains every model it
        is given alike (an ensemble's members, a sweep's repeats).

    Examples
    --------
    >>> import koopoc as kp
    >>> from koopoc.koopman.train import Trainer, TrainOptions
    >>> data = kp.data.dubins_bezier(n_traj=3, n_points=40, seed=0)
    >>> trainer = Trainer(TrainOptions(epochs=2, min_epoch_batches=0))
    >>> models = [trainer.fit(kp.DeepKoopman(4, 2, num_real=2, num_complex_pairs=1, widths=(8,), seed=s), data)
    ...           for s in (0, 1)]
    >>> [m.fit_info["epochs_run"] for m in models]
    [2, 2]
    """

    def __init__(self, options: TrainOptions | None = None):
        if options is None:
            options = TrainOptions()
        if not isinstance(options, TrainOptions):
            raise ArgumentError(f"options: expected a koopoc TrainOptions, got {type(options).__name__}")
        self.options = options

    def fit(self, model, train, val=None):
        """Train ``model`` in place and return it.

        Parameters
        ----------
        model : DeepKoopman
            The model; its first fit takes the scaling, names, angles and dt from ``train``, a
            later fit continues from the current weights (``recon_epochs=0`` skips the warm-up).
        train : Trajectories
            Training data (delay vectors already, for a model with ``delays``:
            ``DeepKoopman.fit`` embeds them).
        val : Trajectories, optional
            Validation data; without it the training data drive early stopping.

        Returns
        -------
        DeepKoopman
            ``model``, trained; ``model.history`` and ``model.fit_info`` say how (see
            :class:`TrainOptions`).
        """
        o = self.options
        model.check_data(train, "train")
        if val is not None:
            model.check_data(val, "val")
            if abs(val.dt - train.dt) > 1e-12 * train.dt:
                raise ArgumentError(f"val: expected dt={train.dt} (as in train), got {val.dt}")
        dev = torch.device(o.device)
        seed = model.config["seed"] if o.seed is None else o.seed
        rollout_shifts, recon_epochs = o.rollout_shifts, o.recon_epochs
        t0 = time.perf_counter()
        recorded = train
        train, judged, extended = self._extended(train, val)
        try:
            horizon = _rollout_horizon(judged, o.rollout_horizon)
        except KoopocError as exc:
            raise ArgumentError(f"{'val' if val is not None else 'train'}: {exc}") from None
        if o.a4 == 0:
            rollout_shifts = 0
        elif rollout_shifts is None:
            # extended validation runs reach as far as their joins do: the training runs set R
            sets = (train,) if extended and extended["used"] else (train, judged)
            shortest = min(int(np.min(d.lengths)) for d in sets)
            rollout_shifts = max(1, min(horizon, shortest))
        steps = max(o.num_shifts, o.num_shifts_middle, rollout_shifts)
        stride = max(1, steps // 10) if o.window_stride is None else int(o.window_stride)
        net = model.prepare(recorded)
        weights = dict(num_shifts=o.num_shifts, num_shifts_middle=o.num_shifts_middle, a1=o.a1, a2=o.a2, a3=o.a3,
                       rollout_shifts=int(rollout_shifts), a4=o.a4)
        if o.lin_scale is not None:     # the consistency options enter fit_info only when set
            weights["lin_scale"] = float(o.lin_scale)
        if o.a5:
            weights.update(a5=o.a5, relift_extend=int(steps // 2 if o.relift_extend is None else o.relift_extend))

        def windows(data, field):
            try:
                X, U = data.windows(steps, stride)
            except KoopocError as exc:
                raise ArgumentError(f"{field}: {exc}") from None
            return (torch.tensor(X, dtype=torch.float32, device=dev),
                    torch.tensor(U, dtype=torch.float32, device=dev))

        Xt, Ut = windows(train, "train")
        Mt = None
        if o.partial_windows:
            Xt, Ut, Mt = (torch.tensor(a, dtype=torch.float32, device=dev)
                          for a in _partial_windows(train, steps, stride, max(o.num_shifts, o.num_shifts_middle)))
        try:
            validate = _Validation(model, judged, steps, stride, horizon, dev)
        except KoopocError as exc:
            raise ArgumentError(f"{'val' if val is not None else 'train'}: {exc}") from None
        threads_before = torch.get_num_threads()
        if o.threads is not None:
            torch.set_num_threads(int(o.threads))
        net = net.to(dev, torch.float32).train()
        if model.include_state and recon_epochs:
            logger.info("state-inclusive lift: L_recon is zero by construction, skipping %d recon epochs", recon_epochs)
            recon_epochs = 0
        rng = np.random.default_rng(seed)
        history, best, best_state = [], math.inf, _state(net)
        best_by = {"loss": (math.inf, 0), "rollout": (math.inf, 0)}
        since_best, reason, expected_time, val_time = 0, "epochs", None, 0.0
        bar = tqdm(range(1, o.epochs + 1), desc="DeepKoopman", disable=not o.progress, leave=False)

        def fail(what, epoch, batch=None):
            net.load_state_dict(best_state)
            model.history, model.fit_info = history, {"stopped": "non-finite", "best_epoch": best_epoch}
            where = f"epoch {epoch}" + ("" if batch is None else f", batch {batch}")
            raise TrainingError(f"training: {what} at {where} (lr {opt.param_groups[0]['lr']:.3g}); restored the "
                                f"best state (epoch {best_epoch}); lower lr or set grad_clip")

        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            opt = torch.optim.Adam(net.parameters(), lr=o.lr)
            full_epochs = max(o.epochs - recon_epochs, 1)
            sched = (torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=5, min_lr=o.lr * 1e-3)
                     if o.lr_schedule == "plateau" else
                     torch.optim.lr_scheduler.CosineAnnealingLR(opt, full_epochs) if o.lr_schedule == "cosine" else None)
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
                    draws = max(1, math.ceil(o.min_epoch_batches * o.batch_size / n)) if o.min_epoch_batches else 1
                    perm = torch.as_tensor(np.concatenate([rng.permutation(n) for _ in range(draws)]), device=dev)
                    for batch, start in enumerate(range(0, len(perm), o.batch_size)):
                        idx = perm[start:start + o.batch_size]
                        terms = koopman_losses(net, Xt[idx], Ut[idx], mask=None if Mt is None else Mt[idx], **weights)
                        loss = terms.recon if phase == "recon" else terms.total
                        if not torch.isfinite(loss):
                            fail(f"the {phase} loss became {float(loss.detach())}", epoch, batch)
                        opt.zero_grad(set_to_none=True)
                        loss.backward()
                        norm = torch.nn.utils.clip_grad_norm_(net.parameters(), o.grad_clip or math.inf)
                        if not torch.isfinite(norm):
                            fail(f"the gradient norm became {float(norm)}", epoch, batch)
                        opt.step()
                        net.project_()
                        vals = torch.stack([getattr(terms, k).detach() for k in TERMS])
                        sums = vals * len(idx) if sums is None else sums + vals * len(idx)
                        n_seen += len(idx)
                        # the last validation's duration in hand, so that the epoch's own ends in time
                        if o.time_limit is not None and time.perf_counter() - t0 + val_time > o.time_limit:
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
                    monitored = monitored_loss if phase == "recon" or o.select == "loss" else rollout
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
                        n_expected = o.epochs if o.time_limit is None else \
                            min(o.epochs, epoch + max(0, int((o.time_limit - (now - t0)) // max(per_epoch, 1e-9))))
                        expected_time = (now - t0) + per_epoch * (n_expected - epoch)
                        bar.total = n_expected
                        bar.set_description(f"DeepKoopman (~{expected_time:.0f} s"
                                            + ("" if o.time_limit is None else f", budget {o.time_limit:.0f} s") + ")")
                        logger.info("DeepKoopman: %.1f s an epoch; expect %d epochs in %.0f s (time_limit %s, epochs %d)",
                                    per_epoch, n_expected, expected_time, o.time_limit, o.epochs)
                    bar.set_postfix(pred=f"{v['pred']:.2e}", lin=f"{v['lin']:.2e}", val=f"{v['unregularised']:.2e}",
                                    rollout=f"{rollout:.2e}", lr=f"{lr_now:.1e}", t=f"{now - t0:.0f}s")
                    logger.debug("epoch %d %s: val %s, rollout %.3e", epoch, phase, v, rollout)
                    if o.callback is not None:
                        o.callback(history[-1])
                    if phase == "total" and sched is not None:
                        sched.step(monitored_loss) if o.lr_schedule == "plateau" else sched.step()
                    if reason == "time_limit":
                        break
                    if since_best >= o.patience:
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
        model.fit_info = {"stopped": reason, "best_epoch": best_epoch, "select": o.select,
                          "best_val": None if at_best is None else
                          (at_best["val"]["recon"] if at_best["phase"] == "recon" else at_best["val"]["unregularised"]),
                          "best_val_rollout": None if at_best is None else at_best["val_rollout"],
                          "rollout_horizon": validate.horizon,
                          "best_epoch_by_loss": best_by["loss"][1], "best_epoch_by_rollout": best_by["rollout"][1],
                          "epochs_run": len(history), "expected_time": expected_time, "window_stride": stride,
                          "min_epoch_batches": o.min_epoch_batches,
                          "train_time": time.perf_counter() - t0, "time_limit": o.time_limit,
                          "validated_on": "val" if val is not None else "train",
                          **weights, **({"partial_windows": True} if o.partial_windows else {}),
                          "batch_size": o.batch_size, "lr": o.lr, "lr_schedule": o.lr_schedule,
                          "recon_epochs": recon_epochs, "grad_clip": o.grad_clip, "seed": seed, "device": o.device,
                          "threads": o.threads, "extended": extended}
        logger.info("DeepKoopman: %d epochs (%s), best epoch %d by %s, val loss %.3e, rollout error %.3e (H=%d)",
                    len(history), reason, best_epoch, o.select, model.fit_info["best_val"] or math.nan,
                    model.fit_info["best_val_rollout"] or math.nan, validate.horizon)
        if o.refit is not False:
            self._refit(model, recorded, judged, validate.horizon, t0)
        return model

    def _extended(self, train, val):
        """(training runs, validation runs, fit_info["extended"]): the runs extended by joins
        where the ``extend_runs`` option and the data allow, else the recorded ones."""
        o = self.options
        judged = val if val is not None else train
        if o.extend_runs is None or o.extend_runs == 1:
            return train, judged, None
        longest = int(np.max(train.lengths))
        steps = min(int(math.ceil(o.extend_runs * longest)), MAX_ROLLOUT_HORIZON)
        info = {"used": False, "steps": steps}
        if steps <= longest:
            why = (f"the training runs are already {longest} steps long, at least the longest rollout "
                   f"({MAX_ROLLOUT_HORIZON} steps)" if longest >= MAX_ROLLOUT_HORIZON else
                   f"extend_runs={o.extend_runs} gives {steps} steps, no longer than the training runs' {longest}")
            return train, judged, {**info, "why": why}
        if o.a4 == 0 or any(v is not None and v <= longest for v in (o.rollout_shifts, o.rollout_horizon)):
            return train, judged, {**info, "why": f"nothing is trained or judged past the recorded {longest} "
                                                  f"steps (a4={o.a4}, rollout_shifts={o.rollout_shifts}, "
                                                  f"rollout_horizon={o.rollout_horizon})"}
        scale = train.scaling().x_std      # one set of units for both sets' joins and the tolerance
        tolerance = median_step(train) if o.join_tolerance is None else float(o.join_tolerance)
        made = {"train": extend_runs(train, steps, tolerance=tolerance, scale=scale)}
        if val is not None:
            made["val"] = extend_runs(val, steps, tolerance=tolerance, scale=scale)
        info.update({name: joined.summary() for name, joined in made.items()})
        need = {"train": (made["train"].runs + 1) // 2, "val": 1}
        short = [f"{j.reached} of {j.runs} {name} runs" for name, j in made.items() if j.reached < need[name]]
        if short:
            info["why"] = (f"{' and '.join(short)} reach {steps} steps with joins within {tolerance:.3g} "
                           f"(needed: half the training runs and one validation run)")
            logger.info("DeepKoopman: runs not extended: %s", info["why"])
            return train, judged, info
        info["used"] = True
        logger.info("DeepKoopman: runs extended to %d steps by joins (%s)", steps,
                    ", ".join(f"{name}: {j.reached} of {j.runs} runs, {j.joins} joins" for name, j in made.items()))
        return made["train"].full(), (made["val"].data if val is not None else made["train"].full()), info


    def _refit(self, model, train, judged, horizon: int, t0: float) -> None:
        """fit's own dense refit (``refit`` option): kept in ``model`` when the option says so."""
        refit = self.options.refit
        refitted = least_squares_refit(model, train, keep_eigen_form=False, val=None if refit is True else judged,
                                       rollout_horizon=horizon)
        info = dict(refitted.fit_info["refit"])
        kept = refit is True or info["kept"]
        if model.config["stable"] == "auto" and refit == "auto":
            info["spectral_radius"] = free_spectral_radius(refitted)
            if info["spectral_radius"] > model.config["rho_max"] * (1 + 1e-9):
                kept = False      # bounded long predictions by default: a refit past the bound is refused
        if kept:    # fit trains ``model`` in place and returns it, refitted or not
            if refit == "auto":
                refitted.net.stable = model.config["stable"]   # within the bound: "auto" holds it unchanged
                model.net = refitted.net
            else:
                model.net, model.config = refitted.net, refitted.config
        model.fit_info = {**refitted.fit_info, "refit": {**info, "kept": kept,
                                                         "by": "always" if refit is True else "rollout and rho_max"}}
        model.fit_info["train_time"] = time.perf_counter() - t0


def fit(model, train, val=None, **options):
    """``Trainer(TrainOptions(**options)).fit(model, train, val)``, with the options in its signature.

    Parameters
    ----------
    model : DeepKoopman
        The model to train in place.
    train, val : Trajectories
        Training and validation data.
    **options
        The fields of :class:`TrainOptions`.

    Returns
    -------
    DeepKoopman
        ``model``, trained.
    """
    return Trainer(TrainOptions(**options)).fit(model, train, val)


# callers that read fit's options from its signature (a sweep sorting drawn settings) see them
fit.__signature__ = inspect.Signature(
    [inspect.Parameter(name, inspect.Parameter.POSITIONAL_OR_KEYWORD, default=d)
     for name, d in (("model", inspect.Parameter.empty), ("train", inspect.Parameter.empty), ("val", None))]
    + [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in inspect.signature(TrainOptions).parameters.values()])
