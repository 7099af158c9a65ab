"""The least-squares refit of a DeepKoopman's A and B (and N) on its learned lift.

The lift (encoder and scaling) is kept and the dynamics refitted to the one-step transitions of
the data, in the model's block (eigenvalue) form or as a dense A; the bilinear form's N_i are
fitted with them. The result is a new model built through
:meth:`~koopoc.DeepKoopman.with_network`; the model refitted is not changed. ``fit`` refits
this way after training (its ``refit`` option), and ``DeepKoopman.refit`` calls :func:`refit`.
"""
from __future__ import annotations

import logging

import numpy as np
import torch

from ..errors import ArgumentError, check_choice
from .deepnet import inverse_tanh, logit
from .edmd import bilinear_terms, equality_constrained, equilibrium_arrays
from .losses import rollout_horizon as _rollout_horizon
from .losses import rollout_mse, rollout_windows

logger = logging.getLogger(__name__)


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
    model : DeepKoopman
        A fitted model; it is not changed.
    data : Trajectories
        The transitions to fit on (embedded already, for a model with ``delays``).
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
        their differences (``|A_xz|`` ~ 4e4 on a Dubins model): the one-step fit improves while the
        multi-step rollout, which feeds those weights predicted rather than true features, can
        get far worse (7-step error 4000x worse in the eigen form there). The default 1e-8 kept
        ``|A_xz|`` below 1 and improved the 1-, 7- and 100-step errors on that model; check on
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
    model.require_fitted()
    model.check_data(data, "data")
    if val is not None:
        model.check_data(val, "val")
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
    return model.with_network(model.torch_module(torch.float64),
                              fit_info={**model.fit_info, "refit": {**new.fit_info["refit"], **verdict}})


def free_spectral_radius(model) -> float:
    """The spectral radius of the learned part of ``model``'s A: the rows and columns of the
    states the encoder sees and of the features (an ignorable state or periodic angle is an
    integrator whose eigenvalue 1 is fixed, not learned).

    Parameters
    ----------
    model : DeepKoopman
        A fitted model.

    Returns
    -------
    float
    """
    free = np.flatnonzero(model.require_fitted().free_columns.cpu().numpy())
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
    net, config = model.torch_module(torch.float64), model.config
    if config.get("stable") == "auto":
        # least squares, not bounded: the fitted eigenvalues are what the data say (stable="auto"
        # and stable=False share the raw parameters, so the values keep their meaning); fit's
        # own refit takes it only within rho_max
        config = {**config, "stable": False}
        net.stable = False
    if input_form is not None:
        config = {**config, "input_form": input_form}
        net.N = torch.nn.Parameter(torch.zeros(net.nu, net.k, net.k, dtype=torch.float64)) \
            if input_form == "bilinear" else None
    new = model.with_network(net, config=config, fit_info={**model.fit_info, "refit": {
        "keep_eigen_form": keep_eigen_form, "readout": readout, "ridge": ridge, "n_samples": data.n_samples,
        "equilibria": None if held is None else [[x.tolist(), u.tolist()] for x, u in zip(*held)],
        "input_form": config.get("input_form", "linear") if input_form is None else input_form}})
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
    """Write a block-form A into the eigenvalue (and state-row) parameters of ``net`` (through
    the inverses of the bounded maps of ``stable=True``)."""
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
