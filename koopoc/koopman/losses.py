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

T counts shifts, as Lusch et al.'s ``num_shifts_middle`` does: eq. 3.29 as printed runs to T - 1
with the window's first state counted in T; both mean the T one-step-apart comparisons above.
The figure reported as the "test loss" is ``unregularised`` = L - a3 ||W||^2: the weight penalty
says nothing about the data (at a3 = 1e-5 it alone is about 1e-3 for the Dubins network).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from ..errors import KoopocError, check_positive

TERMS = ("recon", "pred", "lin", "inf", "weights", "total", "unregularised")


@dataclass
class LossTerms:
    """Each loss term (0-d tensors), the weighted total and the total without the a3 term.

    ``inf_recon`` and ``inf_pred`` are the two maxima that make up ``inf``.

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

    def as_floats(self) -> dict:
        return {f.name: float(getattr(self, f.name).detach()) for f in fields(self)}


def _check_horizons(num_shifts, num_shifts_middle, steps) -> None:
    check_positive(num_shifts, "num_shifts", integer=True)
    check_positive(num_shifts_middle, "num_shifts_middle", integer=True)
    if steps < max(num_shifts, num_shifts_middle):
        raise KoopocError(f"X: expected windows of at least max(num_shifts, num_shifts_middle) = "
                          f"{max(num_shifts, num_shifts_middle)} steps, got {steps}")


def _combine(recon, pred, lin, inf_recon, inf_pred, weights, a1, a2, a3) -> LossTerms:
    inf = inf_recon + inf_pred
    unregularised = a1 * (recon + pred) + lin + a2 * inf
    return LossTerms(recon, pred, lin, inf, weights, unregularised + a3 * weights, unregularised,
                     inf_recon, inf_pred)


def _parts(net, X, U, Sp, T):
    """Mean-type terms and the two maxima for one batch of windows X (b, S+1, nx), U (b, S, nu)."""
    b, S1, nx = X.shape
    Y = net.encode(X.reshape(-1, nx)).reshape(b, S1, -1)
    Xs = net.standardise(X)
    A = net.A()
    y, rollout = Y[:, 0], []
    for m in range(max(Sp, T)):
        y = net.step(y, U[:, m], A)
        rollout.append(y)
    rollout = torch.stack(rollout, 1)                                       # y_1..y_S: (b, S, k)
    recon_err = net.decode_standardised(Y[:, 0]) - Xs[:, 0]
    pred_err = net.decode_standardised(rollout[:, :Sp]) - Xs[:, 1:Sp + 1]  # (b, Sp, nx)
    lin_err = Y[:, 1:T + 1] - rollout[:, :T]                               # (b, T, k)
    # Mean over batch and components at each shift, then over the shifts: with equal weights
    # per shift this is the 1/Sp (1/T) sum of eqs. 3.28-3.29.
    return ((recon_err ** 2).mean(), (pred_err ** 2).mean(), (lin_err ** 2).mean(),
            recon_err.abs().max(), pred_err[:, 0].abs().max())


def koopman_losses(net, X, U, *, num_shifts: int = 7, num_shifts_middle: int = 7, a1: float = 1.0,
                   a2: float = 0.0, a3: float = 1e-5) -> LossTerms:
    """Eqs. 3.26-3.29 on a batch of windows, differentiable.

    Parameters
    ----------
    net : KoopmanNet
        The torch module of a :class:`~koopoc.DeepKoopman` (``model.net``).
    X, U : torch.Tensor (b, S+1, nx), (b, S, nu)
        Windows in physical units (as ``Trajectories.windows(S)`` gives them), S >= max(Sp, T).
    num_shifts, num_shifts_middle : int
        Sp (prediction shifts, eq. 3.28) and T (linearity shifts, eq. 3.29).
    a1, a2, a3 : float
        The weights of eq. 3.26.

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
    _check_horizons(num_shifts, num_shifts_middle, X.shape[1] - 1)
    recon, pred, lin, inf_recon, inf_pred = _parts(net, X, U, num_shifts, num_shifts_middle)
    return _combine(recon, pred, lin, inf_recon, inf_pred, net.weight_penalty(), a1, a2, a3)


@torch.no_grad()
def evaluate_losses(net, X, U, *, num_shifts: int = 7, num_shifts_middle: int = 7, a1: float = 1.0,
                    a2: float = 0.0, a3: float = 1e-5, chunk: int = 8192) -> LossTerms:
    """:func:`koopman_losses` over many windows in chunks, without gradients; the same numbers as
    one full batch (means weighted by chunk size, maxima over chunks)."""
    _check_horizons(num_shifts, num_shifts_middle, X.shape[1] - 1)
    n = X.shape[0]
    if n == 0:
        raise KoopocError("X: expected at least one window, got none")
    sums, maxima = torch.zeros(3, dtype=X.dtype), torch.zeros(2, dtype=X.dtype)
    for start in range(0, n, chunk):
        parts = _parts(net, X[start:start + chunk], U[start:start + chunk], num_shifts, num_shifts_middle)
        w = min(chunk, n - start) / n
        sums += torch.stack([p.to(sums) for p in parts[:3]]) * w
        maxima = torch.maximum(maxima, torch.stack([p.to(maxima) for p in parts[3:]]))
    return _combine(*sums, *maxima, net.weight_penalty().detach().to(sums), a1, a2, a3)
