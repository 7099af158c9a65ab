"""The Deep Koopman losses, thesis eqs. 3.26-3.29, on standardised states.

For a window x_1..x_{S+1}, u_1..u_S (S >= max(Sp, T)) the lifted rollout is

    y_0 = phi(x_1),   y_m = A y_{m-1} + B u_m,   i.e.  y_m = K^m phi(x_1) + sum_{n=1}^m K^{n-1} B u_{m-n+1}

and, with every state standardised as (x - x_mean) / x_std and every squared error averaged over
the batch and the components (state components for recon/pred, lifted ones for lin):

    L_recon = mean |x_1 - dec(phi(x_1))|^2                                   (3.27)
    L_pred  = 1/Sp sum_{m=1}^{Sp} mean |x_{m+1} - dec(y_m)|^2                 (3.28)
    L_lin   = 1/T  sum_{m=1}^{T}  mean |phi(x_{m+1}) - y_m|^2                 (3.29)
    L_inf   = max |x_1 - dec(phi(x_1))| + max |x_2 - dec(y_1)|   (Lusch et al.'s infinity-norm terms)
    ||W||^2 = sum of the squared weight matrices of encoder and decoder (biases excluded)
    L       = a1 (L_recon + L_pred) + L_lin + a2 L_inf + a3 ||W||^2          (3.26)
    L_roll  = 1/R  sum_{m=1}^{R}  mean |x_{m+1} - dec(y_m)|^2                 (beside 3.26)
    L_train = L + a4 L_roll  (+ a5 L_relift)

Two optional terms (off by default) weigh the lift's consistency: ``lin_scale`` c divides L_lin's
lifted component j by (s_j + c) / (1 + c), s_j its standard deviation over the batch, and

    L_relift = mean over every 10th m <= S + E of |phi(dec(y_m)) - z_m|^2       (a5, beside 3.26)

compares the rollout's features z_m (continued E = ``relift_extend`` steps past the window, with
the inputs of the batch's previous window) with the encoder's features of its own read-out: a
prediction that stays a lift of the state it predicts, where no data are.

L_roll is L_pred over R = ``rollout_shifts`` shifts, a long horizon (the whole validation
horizon by default in ``fit``), added beside eq. 3.26 rather than replacing its Sp: eq. 3.26
keeps the first shifts accurate, L_roll the long prediction (a4 = 0 is the thesis).

T counts shifts, as Lusch et al.'s ``num_shifts_middle`` does: eq. 3.29 as printed runs to T - 1
with the window's first state counted in T; both mean the T one-step-apart comparisons above.
The figure reported as the "test loss" is ``unregularised`` = L - a3 ||W||^2: the weight penalty
says nothing about the data (at a3 = 1e-5 it alone is about 1e-3 for the Dubins network).

Beside eq. 3.26, :func:`rollout_mse` is the figure a user of the model sees: each trajectory cut
into windows of H steps (:func:`rollout_windows`), each window predicted open loop from its first
state, and the squared standardised error averaged over every predicted step and state. Training
selects its best epoch by it (``fit(select="rollout")``), since a model can fit 7 shifts well and
still diverge over 300.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np
import torch

from ..defaults import NUM_SHIFTS, NUM_SHIFTS_MIDDLE
from ..errors import ArgumentError, check_positive
from .evaluate import MAX_ROLLOUT_HORIZON, rollout_horizon, rollout_windows  # noqa: F401 (here for training)

TERMS = ("recon", "pred", "lin", "inf", "weights", "total", "unregularised", "rollout")


@dataclass
class LossTerms:
    """Each loss term (0-d tensors), the weighted total and the total without the a3 term.

    ``inf_recon`` and ``inf_pred`` are the two maxima that make up ``inf``; ``rollout`` is
    L_roll (0 when no rollout shifts are asked for), in ``total`` and ``unregularised`` with
    its weight a4.

    Examples
    --------
    >>> import torch
    >>> t = LossTerms(*(torch.tensor(float(i)) for i in range(9)))
    >>> t.as_floats()["lin"]
    2.0
    """

    recon: torch.Tensor
    pred: torch.Tensor
    lin: torch.Tensor
    inf: torch.Tensor
    weights: torch.Tensor
    total: torch.Tensor
    unregularised: torch.Tensor
    inf_recon: torch.Tensor
    inf_pred: torch.Tensor
    rollout: torch.Tensor = field(default_factory=lambda: torch.tensor(0.0))
    relift: torch.Tensor = field(default_factory=lambda: torch.tensor(0.0))

    def as_floats(self) -> dict:
        return {f.name: float(getattr(self, f.name).detach()) for f in fields(self)}


def _check_horizons(num_shifts, num_shifts_middle, steps, rollout_shifts=0, a4=0.0) -> None:
    check_positive(num_shifts, "num_shifts", integer=True)
    check_positive(num_shifts_middle, "num_shifts_middle", integer=True)
    if not isinstance(rollout_shifts, (int, np.integer)) or isinstance(rollout_shifts, bool) or rollout_shifts < 0:
        raise ArgumentError(f"rollout_shifts: expected an integer >= 0, got {rollout_shifts!r}")
    if not isinstance(a4, (int, float, np.number)) or not np.isfinite(a4) or a4 < 0:
        raise ArgumentError(f"a4: expected a finite weight >= 0, got {a4!r}")
    need = max(num_shifts, num_shifts_middle, rollout_shifts)
    if steps < need:
        raise ArgumentError(f"X: expected windows of at least max(num_shifts, num_shifts_middle, rollout_shifts) = "
                            f"{need} steps, got {steps}")


def _combine(recon, pred, lin, inf_recon, inf_pred, weights, a1, a2, a3, rollout=None, a4=0.0, relift=None,
             a5=0.0) -> LossTerms:
    inf = inf_recon + inf_pred
    rollout = torch.zeros((), dtype=pred.dtype) if rollout is None else rollout
    relift = torch.zeros((), dtype=pred.dtype) if relift is None else relift
    unregularised = a1 * (recon + pred) + lin + a2 * inf + (a4 * rollout if a4 else 0.0) + (a5 * relift if a5 else 0.0)
    return LossTerms(recon, pred, lin, inf, weights, unregularised + a3 * weights, unregularised,
                     inf_recon, inf_pred, rollout, relift)


def _relift(net, rollout, U, scale, extend, every):
    """The re-lift error of the rollout: |phi(x_hat_m) - z_m|^2 on every ``every``-th step of the
    rollout continued ``extend`` steps past the window with the inputs of the batch's previous
    window, x_hat_m the rollout's read-out and z_m its features (weighted as L_lin: ``scale``)."""
    A, y, ext = net.A(), rollout[:, -1], [rollout]
    Ue = torch.roll(U, 1, 0)
    for m in range(extend):
        y = net.step(y, Ue[:, m % Ue.shape[1]], A)
        ext.append(y[:, None])
    full = torch.cat(ext, 1)[:, every - 1::every]
    err = net.encode(net.decode(full).reshape(-1, net.nx)).reshape(full.shape) - full
    if scale is not None:
        err = err * scale
    off = net.nx if net.include_state else 0
    return (err[..., off:] ** 2).mean()


def _parts(net, X, U, Sp, T, R=0, lin_scale=None, a5=0.0, relift_extend=0, relift_every=10, mask=None):
    """Mean-type terms, the two maxima and L_roll (over R shifts; 0 for R = 0) for one batch of
    windows X (b, S+1, nx), U (b, S, nu). ``lin_scale`` c: L_lin's component j weighted by
    ((1 + c) / (s_j + c))^2, s_j the batch's standard deviation of y_j (not differentiated)."""
    b, _, nx = X.shape
    # Only x_1..x_{T+1} are lifted: L_pred compares read-outs of the rollout, so a long Sp costs
    # S small matrix products, not S more passes through the encoder.
    Y = net.encode(X[:, :T + 1].reshape(-1, nx)).reshape(b, T + 1, -1)
    Xs = net.standardise(X)
    A = net.A()
    y, rollout = Y[:, 0], []
    for m in range(max(Sp, T, R)):
        y = net.step(y, U[:, m], A)
        rollout.append(y)
    rollout = torch.stack(rollout, 1)                                       # y_1..y_S: (b, S, k)
    if R and mask is not None:      # windows cut at their trajectory's end: the steps that exist
        sq = ((net.decode_standardised(rollout[:, :R]) - Xs[:, 1:R + 1]) ** 2).mean(-1)
        roll = (sq * mask[:, :R]).sum() / mask[:, :R].sum()
    else:
        roll = ((net.decode_standardised(rollout[:, :R]) - Xs[:, 1:R + 1]) ** 2).mean() if R else \
            torch.zeros((), dtype=X.dtype, device=X.device)
    recon_err = net.decode_standardised(Y[:, 0]) - Xs[:, 0]
    pred_err = net.decode_standardised(rollout[:, :Sp]) - Xs[:, 1:Sp + 1]  # (b, Sp, nx)
    lin_err = Y[:, 1:T + 1] - rollout[:, :T]                               # (b, T, k)
    scale = None if lin_scale is None else (1 + lin_scale) / (Y.detach().reshape(-1, Y.shape[-1]).std(0) + lin_scale)
    if scale is not None:
        lin_err = lin_err * scale
    relift = _relift(net, rollout, U, scale, relift_extend, relift_every) if a5 else \
        torch.zeros((), dtype=X.dtype, device=X.device)
    # Mean over batch and components at each shift, then over the shifts: with equal weights
    # per shift this is the 1/Sp (1/T) sum of eqs. 3.28-3.29.
    return ((recon_err ** 2).mean(), (pred_err ** 2).mean(), (lin_err ** 2).mean(),
            recon_err.abs().max(), pred_err[:, 0].abs().max(), roll, relift)


def koopman_losses(net, X, U, *, num_shifts: int = NUM_SHIFTS, num_shifts_middle: int = NUM_SHIFTS_MIDDLE, a1: float = 1.0,
                   a2: float = 0.0, a3: float = 1e-5, rollout_shifts: int = 0, a4: float = 0.0,
                   lin_scale: float | None = None, a5: float = 0.0, relift_extend: int = 0,
                   relift_every: int = 10, mask=None) -> LossTerms:
    """Eqs. 3.26-3.29 on a batch of windows, differentiable.

    Parameters
    ----------
    net : KoopmanNet
        The torch module of a :class:`~koopoc.DeepKoopman` (``model.net``).
    X, U : torch.Tensor (b, S+1, nx), (b, S, nu)
        Windows in physical units (as ``Trajectories.windows(S)`` gives them), S >= max(Sp, T, R).
    num_shifts, num_shifts_middle : int
        Sp (prediction shifts, eq. 3.28) and T (linearity shifts, eq. 3.29).
    a1, a2, a3 : float
        The weights of eq. 3.26.
    rollout_shifts, a4 : int, float
        R and the weight of L_roll (module docstring); 0 leaves it out.
    lin_scale : float, optional
        c >= 0: L_lin's lifted component j is weighted by ((1 + c) / (s_j + c))^2, s_j its
        standard deviation over the batch's lifted states (a constant, not differentiated): c = 0
        divides each by its variance (scale-free), a large c leaves the absolute units (about 1 for
        the state rows, whose standard deviation is 1). None (default): absolute units.
    a5, relift_extend, relift_every : float, int, int
        The weight of L_relift (module docstring; 0, the default, leaves it out), the steps its
        rollout continues past the window, and the steps between its comparisons.
    mask : torch.Tensor (b, S), optional
        1 on the steps of each window that its trajectory has, 0 on the padding of a window cut
        at the trajectory's end (``fit(partial_windows=True)``): L_roll averages the steps that
        exist. The first max(Sp, T) steps of every window must exist.

    Returns
    -------
    LossTerms

    Examples
    --------
    >>> import torch, koopoc as kp
    >>> model = kp.DeepKoopman(2, 1, num_real=2, num_complex_pairs=0, angles=())
    >>> X, U = torch.zeros(5, 3, 2), torch.zeros(5, 2, 1)
    >>> terms = koopman_losses(model.net, X, U, num_shifts=2, num_shifts_middle=2)
    >>> sorted(terms.as_floats())[:3]
    ['inf', 'inf_pred', 'inf_recon']
    """
    _check_horizons(num_shifts, num_shifts_middle, X.shape[1] - 1, rollout_shifts, a4)
    recon, pred, lin, inf_recon, inf_pred, roll, relift = _parts(net, X, U, num_shifts, num_shifts_middle,
                                                                 rollout_shifts, lin_scale, a5, relift_extend,
                                                                 relift_every, mask)
    return _combine(recon, pred, lin, inf_recon, inf_pred, net.weight_penalty(), a1, a2, a3, roll, a4, relift, a5)


@torch.no_grad()
def evaluate_losses(net, X, U, *, num_shifts: int = NUM_SHIFTS, num_shifts_middle: int = NUM_SHIFTS_MIDDLE, a1: float = 1.0,
                    a2: float = 0.0, a3: float = 1e-5, rollout_shifts: int = 0, a4: float = 0.0,
                    lin_scale: float | None = None, a5: float = 0.0, relift_extend: int = 0,
                    relift_every: int = 10, chunk: int = 8192) -> LossTerms:
    """:func:`koopman_losses` over many windows in chunks, without gradients; the same numbers as
    one full batch (means weighted by chunk size, maxima over chunks)."""
    _check_horizons(num_shifts, num_shifts_middle, X.shape[1] - 1, rollout_shifts, a4)
    n = X.shape[0]
    if n == 0:
        raise ArgumentError("X: expected at least one window, got none")
    sums, maxima = torch.zeros(5, dtype=X.dtype), torch.zeros(2, dtype=X.dtype)
    for start in range(0, n, chunk):
        parts = _parts(net, X[start:start + chunk], U[start:start + chunk], num_shifts, num_shifts_middle,
                       rollout_shifts, lin_scale, a5, relift_extend, relift_every)
        w = min(chunk, n - start) / n
        sums += torch.stack([p.to(sums) for p in (*parts[:3], parts[5], parts[6])]) * w
        maxima = torch.maximum(maxima, torch.stack([p.to(maxima) for p in parts[3:5]]))
    recon, pred, lin, roll, relift = sums
    return _combine(recon, pred, lin, *maxima, net.weight_penalty().detach().to(sums), a1, a2, a3, roll, a4,
                    relift, a5)



@torch.no_grad()
def rollout_mse(net, X0, U, X, mask, angles=(), chunk: int = 4096) -> float:
    """The mean squared standardised open-loop error of ``net`` over the windows of
    :func:`rollout_windows`: sum over windows, steps and states of (e / x_std)^2 on the unpadded
    steps, divided by their number times nx, with e = x_hat - x and angle errors (states
    ``angles``) wrapped to (-pi, pi]. inf when the prediction overflows (a diverging model is
    never selected)."""
    total, count = 0.0, float(mask.sum()) * X.shape[-1]
    angles = list(angles)
    A = net.A()
    for start in range(0, X0.shape[0], chunk):
        sl = slice(start, start + chunk)
        y = net.encode(X0[sl])
        u, x, m = U[sl], X[sl], mask[sl]
        for t in range(U.shape[1]):
            y = net.step(y, u[:, t], A)
            e = net.decode(y) - x[:, t]
            if angles:
                e[:, angles] = torch.atan2(torch.sin(e[:, angles]), torch.cos(e[:, angles]))
            total += float(((e / net.x_std) ** 2).sum(-1).mul(m[:, t]).sum())
    value = total / count
    return value if np.isfinite(value) else float("inf")
