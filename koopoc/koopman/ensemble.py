"""Averaging lifted models: one model whose state step is the mean of several members' steps.

Members trained alike but from different seeds err differently; where a controller acts on
their mean, it acts on a model with less of each one's error (bagging). For state-inclusive
members, y_j = [x / d_j; phi_j(x)] read out as x = [D_j 0] y_j, the average is itself a lifted
model of the same form, on the stacked lift y = [x / d_1; phi_1(x); ...; phi_M(x)] (each
member's state rows rescaled to the first's):

    x / d_1 +  =  (1 / M) sum_j (state rows of member j's step)
    phi_j +    =  member j's feature rows, on [x / d_1; phi_j]

so its re-lifted prediction x+ = decode(step(lift(x), u)) is exactly the mean of the members'
re-lifted predictions, and it is saved, loaded and controlled like any LiftedModel.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from ..errors import ArgumentError
from .base import LiftedModel
from .network import DenseLift


def average(models, *, kind: str = "ensemble") -> LiftedModel:
    """The average of state-inclusive lifted models that read the state out alike.

    Parameters
    ----------
    models : sequence of LiftedModel
        Two or more members with the same nx, nu, dt, input form (linear or bilinear) and
        read-out C = [D 0] (the state's rows first, then features).

    Returns
    -------
    LiftedModel
        lift = [x / s; phi_1; ...; phi_M] (the members' lifts stacked, the state's rows once),
        A, B (and N) as above, C = [D 0]; a ``lift_network`` stacking the members' when every
        member has one with the same inputs, scaling, activation and depth.

    Examples
    --------
    >>> import casadi as ca, numpy as np, koopoc as kp
    >>> x = ca.SX.sym("x", 1)
    >>> lift = ca.Function("lift", [x], [ca.vertcat(x, x ** 2)])
    >>> y = ca.SX.sym("y", 2); decode = ca.Function("decode", [y], [y[0]])
    >>> a = kp.LiftedModel(lift, decode, A=[[0.9, 0.1], [0, 0.8]], B=[[1.0], [0.0]], C=[[1.0, 0.0]], dt=0.1)
    >>> b = kp.LiftedModel(lift, decode, A=[[0.7, 0.3], [0, 0.8]], B=[[0.0], [0.0]], C=[[1.0, 0.0]], dt=0.1)
    >>> m = average([a, b])
    >>> m.k, m.predict([1.0], [[1.0]])[1].round(6)    # (0.9 + 0.1 + 1 + 0.7 + 0.3) / 2
    (3, array([1.5]))
    """
    models = list(models)
    if len(models) < 2:
        raise ArgumentError(f"models: expected at least two lifted models to average, got {len(models)}")
    first = models[0]
    nx, nu = first.nx, first.nu
    for i, m in enumerate(models):
        if not isinstance(m, LiftedModel):
            raise ArgumentError(f"models[{i}]: expected a LiftedModel, got {type(m).__name__}")
        if (m.nx, m.nu, m.dt, m.bilinear) != (nx, nu, first.dt, first.bilinear):
            raise ArgumentError(f"models[{i}]: expected nx={nx}, nu={nu}, dt={first.dt}, bilinear={first.bilinear} "
                                f"like models[0], got {m.nx}, {m.nu}, {m.dt}, {m.bilinear}")
        if m.state_names != first.state_names or m.angles != first.angles:
            raise ArgumentError(f"models[{i}]: expected the states {first.state_names} (angles {first.angles}) "
                                f"like models[0], got {m.state_names} (angles {m.angles})")
        D = None if m.C is None else m.C[:, :nx]
        x_check = m.x_mean + np.linspace(-1.0, 1.0, nx)
        if D is None or np.any(m.C[:, nx:]) or np.any(D - np.diag(np.diag(D))) or np.any(np.diag(D) <= 0) or \
                not np.allclose(m.C @ m.lift(x_check), x_check, rtol=1e-9, atol=1e-12):
            raise ArgumentError(f"models[{i}]: expected a state-inclusive lift read out as C = [D 0] with D "
                                f"diagonal and positive (C lift(x) = x), got "
                                f"{'no C' if m.C is None else 'another read-out'}")
    M = len(models)
    sizes = [m.k - nx for m in models]
    k = nx + sum(sizes)
    A, B = np.zeros((k, k)), np.zeros((k, nu))
    N = np.zeros((nu, k, k)) if first.bilinear else None
    start, d0 = nx, np.diag(first.C[:, :nx])
    for m, n in zip(models, sizes):
        idx = [*range(nx), *range(start, start + n)]     # member j's [state; features] in y
        # y_j = T [x / d0; phi_j]: the member's state rows rescaled to the first's
        t = np.concatenate([d0 / np.diag(m.C[:, :nx]), np.ones(n)])
        weight = np.concatenate([np.full(nx, 1.0 / M), np.ones(n)])[:, None]   # the state's rows averaged
        A[np.ix_(idx, idx)] += weight * (m.A * t[None, :] / t[:, None])
        B[idx] += weight * (m.B / t[:, None])
        if N is not None:
            for i in range(nu):
                N[i][np.ix_(idx, idx)] += weight * (m.N[i] * t[None, :] / t[:, None])
        start += n
    x = ca.MX.sym("x", nx)
    lifted = [m.lift_function(x) for m in models]
    lift = ca.Function("lift", [x], [ca.vertcat(lifted[0][:nx], *[y[nx:] for y in lifted])], ["x"], ["y"])
    y = ca.MX.sym("y", k)
    C = np.hstack([first.C[:, :nx], np.zeros((nx, k - nx))])
    decode = ca.Function("decode", [y], [ca.mtimes(ca.DM(C), y)], ["y"], ["x"])
    info = {"members": [m.info for m in models], "member_kinds": [m.kind for m in models]}
    return LiftedModel(lift, decode, A, B, C, dt=first.dt, N=N, state_names=first.state_names,
                       input_names=first.input_names, angles=first.angles, x_mean=first.x_mean, x_std=first.x_std,
                       kind=kind, info=info, lift_network=DenseLift.stack([m.lift_network for m in models]))
