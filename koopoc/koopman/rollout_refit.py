"""Rollout refit: the state rows of re-lifted bilinear models fitted on their multi-step error.

A least-squares refit (:func:`koopoc.koopman.refit.refit`) fits one step ahead. A controller
that predicts by *re-lifting* (``prediction="relifted"``: x_{j+1} = D (A y_j + B u_j +
sum_i u_ij N_i y_j), y_j = lift(x_j)) feeds each prediction back through the lift, so what it
needs is the error of that recursion over its horizon, the simulation (output) error of system
identification, which one-step least squares does not minimise. Only the state rows of A, B and
N enter the re-lifted recursion (the feature rows are recomputed from the lift every step), so
the refit is small: for state-inclusive members y = [x / s; phi(x)], the rows

    x_{j+1} = mean over members m of  s_m * (W_m z_m(x_j, u_j)),
    z_m = [y_m; u / u_std; (u_1 / u_std_1) y_m; ...],   W_m = [A_x, B_x, N_1x, ...]_m

are fitted, starting from their least-squares values, to minimise the mean squared
standardised state error over every window of ``horizon`` steps of the data (the lifts fixed,
torch's L-BFGS on the exact gradient of the recursion). The mean over members is the
re-lifted prediction of their :func:`~koopoc.koopman.ensemble.average`, so the members come
back refitted *for their average* (one member is its own average).

What the least-squares refit held stays held: every rest (x_e, u_e) of ``equilibria`` is a
linear condition W z_e = x_e / s on each member's rows, and the change of W is kept in the null
space of those conditions, so the rests hold to rounding. The columns of states the lift does
not see (``ignorable``) stay fixed. With ``val``, the refit is kept only when its rollout error
on ``val`` is not larger than before (``fit_info["rollout_refit"]`` says which and why).
"""
from __future__ import annotations

import time

import numpy as np

from ..errors import ArgumentError, KoopocError, check_positive
from .edmd import equilibrium_arrays

try:
    import torch
except ImportError:          # pragma: no cover - koopoc.koopman.learner_class says what to install
    torch = None


def _check_members(members) -> list:
    from .deep import DeepKoopman

    members = list(members) if isinstance(members, (list, tuple)) else [members]
    if not members or not all(isinstance(m, DeepKoopman) for m in members):
        raise ArgumentError(f"members: expected one or more DeepKoopman models, got {[type(m).__name__ for m in members]}")
    for i, m in enumerate(members):
        net = m.net
        if net is None:
            raise ArgumentError(f"members[{i}]: expected a fitted model, got one never fitted or loaded")
        if not net.include_state:
            raise ArgumentError(f"members[{i}]: expected a state-inclusive lift (include_state=True), whose state "
                                "rows are what the re-lifted prediction reads, got include_state=False")
        if net.A_dense is None or net.N is None:
            raise ArgumentError(f"members[{i}]: expected a dense bilinear refit (refit(data, input_form='bilinear', "
                                "keep_eigen_form=False)), got " + ("a block-form A" if net.A_dense is None else "no N"))
        if (net.nx, net.nu) != (members[0].net.nx, members[0].net.nu):
            raise ArgumentError(f"members[{i}]: expected nx={members[0].net.nx}, nu={members[0].net.nu} as members[0], "
                                f"got nx={net.nx}, nu={net.nu}")
    return members


class _Rows:
    """One member's state rows W = [A_x, B_x, N_1x, ...] as a start plus a free change, and its
    recursion step; the change lives in the null space of the held rests and off the fixed
    columns."""

    def __init__(self, net, held):
        nx, nu, k = net.nx, net.nu, net.k
        self.net, self.nx, self.nu, self.k = net, nx, nu, k
        free = net.free_columns.to(torch.float64)
        with torch.no_grad():
            A = (net.A_dense * free + torch.diag(1 - free))[:nx]
            N = net.N_masked()[:, :nx]                                    # (nu, nx, k)
            self.W0 = torch.cat([A, net.B[:nx], *N.unbind(0)], 1)         # (nx, k + nu + nu k)
        self.mask = torch.cat([free, torch.ones(nu, dtype=torch.float64), free.repeat(nu)])
        self.P = torch.eye(self.W0.shape[1], dtype=torch.float64)
        if held is not None:
            with torch.no_grad():
                Z = self.z(torch.tensor(held[0]), torch.tensor(held[1])) * self.mask
            self.P = self.P - torch.linalg.pinv(Z) @ Z
        self.delta = torch.zeros_like(self.W0, requires_grad=True)

    def z(self, x, u):
        y = self.net.encode(x)
        v = u / self.net.u_std
        return torch.cat([y, v, (v[:, :, None] * y[:, None, :]).reshape(len(y), -1)], 1)

    def W(self):
        return self.W0 + (self.delta * self.mask) @ self.P

    def step(self, x, u, W):
        """This member's re-lifted prediction of x+ (physical units)."""
        return (self.z(x, u) @ W.T) * self.net.x_std

    def write(self, net) -> None:
        """Put the refitted rows into ``net`` (a copy of this member's network)."""
        nx, nu, k = self.nx, self.nu, self.k
        with torch.no_grad():
            W = self.W()
            net.A_dense[:nx] = W[:, :k]
            net.B[:nx] = W[:, k:k + nu]
            net.N[:, :nx] = W[:, k + nu:].reshape(nx, nu, k).permute(1, 0, 2)


def _rollout(rows, X0, U, Ws):
    x, out = X0, []
    for j in range(U.shape[1]):
        x = sum(r.step(x, U[:, j], W) for r, W in zip(rows, Ws)) / len(rows)
        out.append(x)
    return torch.stack(out, 1)


def _loss(rows, X, U, Ws, scale):
    return (((_rollout(rows, X[:, 0], U, Ws) - X[:, 1:]) / scale) ** 2).mean()


def rollout_refit(members, data, *, horizon: int = 20, stride: int = 10, equilibria=None, val=None,
                  max_iter: int = 30, threads: int | None = 1) -> list:
    """Refit the state rows of re-lifted bilinear members on their average's ``horizon``-step error.

    Parameters
    ----------
    members : DeepKoopman or sequence of DeepKoopman
        State-inclusive members with a dense bilinear refit (``refit(data, input_form="bilinear",
        keep_eigen_form=False)``), the models whose average a controller predicts with by
        re-lifting; they are not changed.
    data : Trajectories
        The data the windows come from (every window of ``horizon`` steps, starting every
        ``stride`` steps of each trajectory long enough).
    horizon : int, default 20
        Steps of each window: the error the refit minimises is over 1..horizon steps ahead (the
        controller's horizon, or less where the data's runs are shorter).
    stride : int, default 10
        Steps between window starts.
    equilibria : sequence of (x_e, u_e), optional
        Rests that stay exactly held (as the least-squares refit held them).
    val : Trajectories, optional
        Validation data: the refit is kept only when its ``horizon``-step error there is not
        larger than the members' own.
    max_iter : int, default 30
        L-BFGS iterations (each one or a few evaluations of the recursion and its gradient).
    threads : int or None, default 1
        torch threads while fitting (None leaves torch's setting).

    Returns
    -------
    list of DeepKoopman
        Copies of ``members``, with the refitted state rows when kept; each copy's
        ``fit_info["rollout_refit"]`` gives the errors before and after (training windows, and
        ``val``'s when given), whether the refit was kept, the evaluations and the wall time.

    Examples
    --------
    >>> members = [DeepKoopman.load(f).refit(train, input_form="bilinear", keep_eigen_form=False)
    ...            for f in folders]                                              # doctest: +SKIP
    >>> refitted = rollout_refit(members, train, horizon=30, val=val)             # doctest: +SKIP
    >>> model = average([m.to_lifted() for m in refitted])                        # doctest: +SKIP
    """
    if torch is None:     # pragma: no cover
        raise KoopocError("rollout_refit needs torch: pip install 'koopoc[learn]'")
    members = _check_members(members)
    check_positive(horizon, "horizon", integer=True)
    check_positive(stride, "stride", integer=True)
    check_positive(max_iter, "max_iter", integer=True)
    nets = [m.torch_module(torch.float64) for m in members]
    held = None if equilibria is None else equilibrium_arrays(equilibria, nets[0].nx, nets[0].nu)
    X, U = (torch.tensor(a) for a in data.windows(horizon, stride))
    scale = nets[0].x_std
    threads_before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(int(threads))
    start = time.perf_counter()
    try:
        for net in nets:
            net.requires_grad_(False)
        rows = [_Rows(net, held) for net in nets]
        with torch.no_grad():
            before = float(_loss(rows, X, U, [r.W0 for r in rows], scale))
        optimiser = torch.optim.LBFGS([r.delta for r in rows], lr=1.0, max_iter=max_iter, history_size=20,
                                      line_search_fn="strong_wolfe")
        evaluations = [0]

        def closure():
            optimiser.zero_grad()
            loss = _loss(rows, X, U, [r.W() for r in rows], scale)
            loss.backward()
            evaluations[0] += 1
            return loss

        optimiser.step(closure)
        with torch.no_grad():
            after = float(_loss(rows, X, U, [r.W() for r in rows], scale))
            info = {"horizon": horizon, "stride": stride, "windows": int(X.shape[0]), "max_iter": max_iter,
                    "train_before": before, "train_after": after, "evaluations": evaluations[0]}
            keep, why = np.isfinite(after) and after <= before, "training error not smaller"
            if val is not None and keep:
                Xv, Uv = (torch.tensor(a) for a in val.windows(horizon, stride))
                info["val_before"] = float(_loss(rows, Xv, Uv, [r.W0 for r in rows], scale))
                info["val_after"] = float(_loss(rows, Xv, Uv, [r.W() for r in rows], scale))
                keep, why = info["val_after"] <= info["val_before"], "validation error larger"
    finally:
        torch.set_num_threads(threads_before)
    info.update(kept=bool(keep), reason="" if keep else why, wall_time_s=time.perf_counter() - start)
    out = []
    for member, net, r in zip(members, nets, rows):
        net.requires_grad_(True)
        if keep:
            r.write(net)
        out.append(member.with_network(net, fit_info={**member.fit_info, "rollout_refit": dict(info)}))
    return out
