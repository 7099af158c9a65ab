"""LQR on a lifted linear model: the simplest baseline controller the lift allows."""
from __future__ import annotations

import time

import numpy as np

from ..errors import ArgumentError, as_array, as_bounds
from .base import SolveStats, as_lifted, check_reference, weight_matrix


class LiftedLQR:
    """Infinite-horizon LQR on y+ = A y + B u, tracking the lifted reference.

    The gain comes from python-control's ``dlqr(A, B, Q_lifted, R)`` with
    Q_lifted = C^T Q C + eps I (eps keeps it positive definite on the features C does not read),
    or a given ``Q_lifted``. The law is ``u = u_ref,0 - K (lift(x) - lift(r_1))``, saturated at the
    input bounds when given (``stats.status`` says "saturated" on those steps).

    Parameters
    ----------
    model : LiftedModel or a learner with ``to_lifted()``
        A linear lifted model with a read-out C (unless ``Q_lifted`` is given).
    Q : array_like
        State weight (scalar, diagonal or matrix), read through C.
    R : array_like
        Input weight (scalar, diagonal or matrix).
    Q_lifted : array_like, optional
        The lifted weight itself, instead of C^T Q C + eps I.
    eps : float, default 1e-6
        The identity added to C^T Q C.
    u_min, u_max : array_like, optional
        Input bounds the law is saturated at.

    Examples
    --------
    >>> import casadi as ca, numpy as np, koopoc as kp
    >>> x = ca.SX.sym("x", 1); lift = ca.Function("lift", [x], [x])
    >>> model = kp.LiftedModel(lift, lift, A=[[1.0]], B=[[0.1]], C=[[1.0]], dt=0.1)
    >>> lqr = kp.mpc.LiftedLQR(model, Q=1.0, R=0.1)
    >>> float(lqr.K[0, 0]) > 0
    True
    """

    horizon = 1

    def __init__(self, model, Q, R, *, Q_lifted=None, eps: float = 1e-6, u_min=None, u_max=None):
        import control

        model = as_lifted(model)
        if getattr(model, "N", None) is not None:
            raise ArgumentError("model: LiftedLQR needs a linear model y+ = A y + B u; this one is bilinear")
        self.model, self.nx, self.nu = model, model.nx, model.nu
        R = weight_matrix(R, model.nu, "R")
        if Q_lifted is None:
            if model.C is None:
                raise ArgumentError("model: LiftedLQR needs a linear read-out C, or pass Q_lifted")
            Q_lifted = model.C.T @ weight_matrix(Q, model.nx, "Q") @ model.C + eps * np.eye(model.k)
        Q_lifted = weight_matrix(Q_lifted, model.k, "Q_lifted")
        try:
            K, _, _ = control.dlqr(model.A, model.B, Q_lifted, R)
        except (ValueError, np.linalg.LinAlgError, control.ControlArgument) as exc:
            raise ArgumentError(f"model: no stabilising LQR gain for (A, B) ({exc})") from None
        self.K = np.asarray(K)
        self.u_min, self.u_max = as_bounds(u_min, u_max, model.nu, "input")
        self.stats = None

    def reset(self) -> None:
        """Nothing to forget (the law has no memory); clears ``stats``."""
        self.stats = None

    def __call__(self, x, reference, u_reference=None) -> np.ndarray:
        """u = u_ref,0 - K (lift(x) - lift(r_1)), saturated at the input bounds.

        Parameters
        ----------
        x : array_like
            The plant's state now.
        reference : array_like, shape (horizon + 1, nx)
            Reference rows r_0 .. r_N, r_0 now.
        u_reference : array_like, optional
            Input reference; u_ref,0 is its first row (default zeros).

        Returns
        -------
        ndarray, shape (nu,)
        """
        ref = check_reference(reference, 1, self.nx)
        start = time.perf_counter()
        y, y_ref = self.model.lift(x), self.model.lift(ref[1])
        u_ref = np.zeros(self.nu) if u_reference is None else check_reference(u_reference, 0, self.nu, "u_reference")[0]
        u = u_ref - self.K @ (y - y_ref)
        saturated = np.any(u < self.u_min) or np.any(u > self.u_max)
        u = np.clip(u, self.u_min, self.u_max)
        self.stats = SolveStats(time.perf_counter() - start, 0, "saturated" if saturated else "ok", True)
        return u


def relifted_cost_to_go(model, x_e, u_e, Q, R) -> np.ndarray:
    """The LQR cost-to-go P (nx, nx) of ``model``'s re-lifted one-step map
    x+ = decode(A lift(x) + B u + sum_i u_i N_i lift(x)), linearised at the rest (x_e, u_e): the
    solution of python-control's ``dare`` with Q and R. As Koopman MPC's ``Q_terminal`` with
    ``prediction="relifted"``, it stands for the cost beyond the horizon, as the model itself sees
    it near that rest.

    Examples
    --------
    >>> import casadi as ca, numpy as np, koopoc as kp
    >>> x = ca.SX.sym("x", 1); lift = ca.Function("lift", [x], [x])
    >>> model = kp.LiftedModel(lift, lift, A=[[1.0]], B=[[1.0]], C=[[1.0]], dt=0.1)
    >>> float(relifted_cost_to_go(model, [0.0], [0.0], 1.0, 1.0)[0, 0]).__round__(6)  # (1 + 5 ** 0.5) / 2
    1.618034
    """
    import control

    from .prediction import relifted_prediction

    model = as_lifted(model)
    x_e = as_array(x_e, "x_e", (model.nx,))
    u_e = as_array(u_e, "u_e", (model.nu,))
    (A, B), = relifted_prediction(model, 1).jacobians_along(np.stack([x_e, x_e]), u_e[None])
    Q, R = weight_matrix(Q, model.nx, "Q"), weight_matrix(R, model.nu, "R")
    try:
        return np.asarray(control.dare(A, B, Q, R)[0])
    except (ValueError, np.linalg.LinAlgError, control.ControlArgument) as exc:
        raise ArgumentError(f"x_e, u_e: the model linearised there has no stabilising LQR ({exc})") from None
