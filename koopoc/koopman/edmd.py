"""Extended dynamic mode decomposition with control (EDMD): a dictionary lift and least squares.

Given a dictionary y = phi(x) and the transitions (x_t, u_t, x_{t+1}) of a Trajectories,

    [A B] = argmin  sum_t ||phi(x_{t+1}) - A phi(x_t) - B u_t||^2  +  regularization ||[A B]||_F^2

and the read-out x = C y is exact, C = [I 0], when the dictionary includes the state, or the
least-squares fit of x on y. With ``input_form="bilinear"`` the regression also fits N_i in
y+ = A y + B u + sum_i u_i N_i y (regressors [phi(x_t), u_t, u_t,i phi(x_t)]). The result is a :class:`~koopoc.koopman.base.LiftedModel` (kind
"edmd"), the same interface the deep model produces, with the dictionary as its CasADi lift.
"""
from __future__ import annotations

import logging

import casadi as ca
import numpy as np

from ..data.trajectories import Trajectories
from ..errors import KoopocError, check_choice
from .base import LiftedModel
from .dictionaries import Dictionary

logger = logging.getLogger(__name__)

__all__ = ["EDMD", "bilinear_terms", "equality_constrained", "equilibrium_arrays", "least_squares", "split_bilinear"]
INPUT_FORMS = ("linear", "bilinear")


def bilinear_terms(Y, U) -> np.ndarray:
    """[U_1 Y, ..., U_nu Y] (n, nu k): the regressors of the N_i in y+ = A y + B u + sum u_i N_i y."""
    return np.hstack([U[:, [i]] * Y for i in range(U.shape[1])]) if U.shape[1] else np.zeros((len(Y), 0))


def split_bilinear(W, k: int, nu: int):
    """(A, B, N) from the solution W of [Y, U, bilinear_terms(Y, U)] W = Y+, whose rows are
    [A^T; B^T; N_1^T; ...; N_nu^T]; N is None when W has no bilinear rows (the linear form)."""
    N = W[k + nu:].T.reshape(k, nu, k).transpose(1, 0, 2) if len(W) > k + nu else None
    return W[:k].T, W[k:k + nu].T, N


def least_squares(Z, T, regularization: float = 0.0) -> tuple[np.ndarray, int]:
    """W = argmin ||Z W - T||_F^2 + regularization ||W||_F^2, and the numerical rank of Z.

    The columns of Z are scaled to unit norm before an SVD-based ``numpy.linalg.lstsq`` (the
    penalty stays on the unscaled W: the regularised problem is solved as the stacked system
    [Z; sqrt(regularization) I] W = [T; 0], never through the squared normal equations). A
    rank-deficient unregularised problem gets the minimum-norm solution in the scaled
    coordinates, and a warning in the log.

    Example
    -------
    >>> import numpy as np
    >>> from koopoc.koopman.edmd import least_squares
    >>> Z = np.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    >>> least_squares(Z, Z @ [[2.0], [3.0]])[0].ravel().round(12)
    array([2., 3.])
    """
    Z, T = np.asarray(Z, dtype=float), np.asarray(T, dtype=float)
    norms = np.linalg.norm(Z, axis=0)
    norms = np.where(norms > 0, norms, 1.0)
    Zs = Z / norms
    if regularization > 0:
        Zs = np.vstack([Zs, np.diag(np.sqrt(regularization) / norms)])
        T = np.vstack([T, np.zeros((Z.shape[1], T.shape[1]))])
    Ws, _, rank, _ = np.linalg.lstsq(Zs, T, rcond=None)
    if rank < Z.shape[1] and regularization == 0:
        logger.warning("least squares: rank %d of %d regressors (too few or collinear samples); "
                       "taking the minimum-norm solution - consider regularization > 0", rank, Z.shape[1])
    return Ws / norms[:, None], int(rank)


def equilibrium_arrays(equilibria, nx: int, nu: int) -> tuple[np.ndarray, np.ndarray]:
    """(X_e (n, nx), U_e (n, nu)) from a sequence of (x_e, u_e) pairs, checked."""
    try:
        pairs = [(np.asarray(x, dtype=float).ravel(), np.asarray(u, dtype=float).ravel()) for x, u in equilibria]
    except (TypeError, ValueError):
        raise KoopocError(f"equilibria: expected a sequence of (x_e, u_e) pairs, got {equilibria!r}") from None
    for j, (x, u) in enumerate(pairs):
        if x.size != nx or u.size != nu or not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
            raise KoopocError(f"equilibria[{j}]: expected finite x_e of {nx} and u_e of {nu} values, "
                              f"got {x.size} and {u.size} values ({x.tolist()}, {u.tolist()})")
    if not pairs:
        raise KoopocError("equilibria: expected at least one (x_e, u_e) pair, got none")
    return np.array([x for x, _ in pairs]), np.array([u for _, u in pairs])


def equality_constrained(solve, Z, T, Z_e, T_e) -> np.ndarray:
    """W minimising ``solve``'s objective for Z W ~ T subject to Z_e W = T_e exactly.

    The null-space method: W = W_p + V_0 V, with W_p the minimum-norm solution of the
    constraints and V_0 a basis of the null space of Z_e (both in column-scaled coordinates),
    and V = solve(Z V_0, T - Z W_p); a regularised ``solve`` therefore weighs V. Raises a
    KoopocError when no W satisfies the constraints."""
    norms = np.linalg.norm(Z, axis=0)
    norms = np.where(norms > 0, norms, 1.0)
    Z_es = Z_e / norms
    W_p = np.linalg.lstsq(Z_es, T_e, rcond=None)[0] / norms[:, None]
    gap = np.abs(Z_e @ W_p - T_e).max()
    if gap > 1e-9 * max(1.0, np.abs(T_e).max()):
        raise KoopocError(f"equilibria: expected points the lift can hold fixed together, got conflicting ones "
                          f"(the closest fit misses by {gap:.3g})")
    _, sv, Vt = np.linalg.svd(Z_es)
    rank = int(np.sum(sv > 1e-10 * sv[0])) if sv.size else 0
    V_0 = Vt[rank:].T / norms[:, None]
    if not V_0.shape[1]:
        return W_p
    return W_p + V_0 @ solve(Z @ V_0, T - Z @ W_p)


class EDMD:
    """EDMD with control: a dictionary lift and a least-squares fit of A, B and C.

    Parameters
    ----------
    dictionary : koopoc.dictionaries.Dictionary
        The lift (Polynomial, ThinPlateRBF, Identity for DMDc, or Custom); fitted on the
        training states by :meth:`fit`, in physical units.
    regularization : float, >= 0
        Tikhonov weight on ||[A B]||_F^2, added to the *sum* (not the mean) of the squared
        one-step errors over all training transitions, in the dictionary's own coordinates.
    readout : {"auto", "exact", "regression"}
        "exact": C = [I 0] (the dictionary must include the state); "regression": C from least
        squares of x on y over all training states; "auto": exact when the dictionary includes
        the state, otherwise the regression.
    input_form : {"linear", "bilinear"}
        "bilinear" adds full matrices N_i (k x k each): nu k^2 more unknowns, so it needs many
        more transitions than the linear form; the rank of the regression is in ``info``.
    equilibria : sequence of (x_e, u_e), optional
        States and inputs where the plant rests (an upright pendulum, a set point): the fit is
        constrained so that lift(x_e) is a fixed point of the lifted model under u_e, exactly
        (:func:`equality_constrained`). A least-squares fit over all the data otherwise leaves
        the model drifting there, and a controller holding that point then settles off it.

    Example
    -------
    >>> import numpy as np, koopoc as kp
    >>> rng = np.random.default_rng(0)
    >>> U = rng.normal(size=(3, 40, 1)); X = np.zeros((3, 41, 1))
    >>> for t in range(40):
    ...     X[:, t + 1] = 0.9 * X[:, t] + 0.5 * U[:, t]
    >>> model = kp.EDMD(kp.dictionaries.Identity()).fit(kp.Trajectories(X, U, dt=0.1))
    >>> model.A.round(10), model.B.round(10)
    (array([[0.9]]), array([[0.5]]))
    """

    def __init__(self, dictionary: Dictionary, *, regularization: float = 0.0, readout: str = "auto",
                 input_form: str = "linear", equilibria=None):
        if not isinstance(dictionary, Dictionary):
            raise KoopocError(f"dictionary: expected a koopoc.dictionaries dictionary (Polynomial, ThinPlateRBF, "
                              f"Identity, Custom), got {type(dictionary).__name__}")
        ok = isinstance(regularization, (int, float, np.number)) and not isinstance(regularization, bool)
        if not ok or not np.isfinite(regularization) or regularization < 0:
            raise KoopocError(f"regularization: expected a finite number >= 0, got {regularization!r}")
        check_choice(readout, "readout", {"auto", "exact", "regression"})
        check_choice(input_form, "input_form", INPUT_FORMS)
        if readout == "exact" and not dictionary.includes_state:
            raise KoopocError(f"readout: 'exact' needs a dictionary whose first features are the state, "
                              f"got {dictionary!r} (includes_state=False); use 'regression' or 'auto'")
        self.dictionary, self.regularization, self.readout = dictionary, float(regularization), readout
        self.input_form, self.equilibria = input_form, equilibria

    def lift_function(self, nx: int) -> ca.Function:
        """The (fitted) dictionary as the CasADi Function lift: x (nx) -> y (k)."""
        lift = self.dictionary.function(nx, "lift")
        k = self.dictionary.n_features(nx)
        if lift.size1_out(0) != k:
            raise KoopocError(f"dictionary: expression gives {lift.size1_out(0)} features, n_features says {k}")
        return lift

    def fit(self, train: Trajectories, val: Trajectories | None = None) -> LiftedModel:
        """Fit the dictionary, A, B and C on ``train``; return the LiftedModel.

        ``info`` records the dictionary config (with its fitted centres), the regularization,
        the read-out used, the number of transitions, the rank of the regression and
        ``train_one_step_mse`` (mean over transitions and lifted components of the squared
        one-step error in the lifted space, thesis eq. 4.3 as an element mean); with ``val``
        also ``val_one_step_mse``. x_mean and x_std are ``train.scaling()``.
        """
        for name, data in (("train", train), ("val", val)):
            if data is not None and not isinstance(data, Trajectories):
                raise KoopocError(f"{name}: expected koopoc Trajectories, got {type(data).__name__}")
        if train.n_samples == 0:
            raise KoopocError("train: expected at least one transition (x_t, u_t, x_t+1), got none")
        if val is not None and (val.nx, val.nu) != (train.nx, train.nu):
            raise KoopocError(f"val: expected nx={train.nx}, nu={train.nu} (as in train), got nx={val.nx}, nu={val.nu}")
        nx = train.nx
        X_all = np.concatenate(train.x_list)
        self.dictionary.fit(X_all)
        lift = self.lift_function(nx)
        k = lift.size1_out(0)
        Y_all = np.asarray(lift.map(X_all.shape[0])(X_all.T)).T
        starts = np.cumsum(np.r_[0, train.lengths[:-1] + 1])
        now = np.concatenate([np.arange(s, s + T) for s, T in zip(starts, train.lengths)])
        U_all = np.concatenate(train.u_list)
        bilinear = self.input_form == "bilinear"
        Z = np.hstack([Y_all[now], U_all, bilinear_terms(Y_all[now], U_all) if bilinear else np.zeros((len(now), 0))])
        if not np.all(np.isfinite(Z)):
            raise KoopocError(f"dictionary: the lifted training states contain NaN or inf ({self.dictionary!r})")
        held = None
        if self.equilibria is None:
            W, rank = least_squares(Z, Y_all[now + 1], self.regularization)
        else:
            X_e, U_e = equilibrium_arrays(self.equilibria, nx, U_all.shape[1])
            Y_e = np.asarray(lift.map(len(X_e))(X_e.T)).T
            Z_e = np.hstack([Y_e, U_e, bilinear_terms(Y_e, U_e) if bilinear else np.zeros((len(Y_e), 0))])
            W = equality_constrained(lambda Z_, T_: least_squares(Z_, T_, self.regularization)[0], Z, Y_all[now + 1],
                                     Z_e, Y_e)
            rank = int(np.linalg.matrix_rank(Z))
            held = [[x.tolist(), u.tolist()] for x, u in zip(X_e, U_e)]
        A, B, N = split_bilinear(W, k, U_all.shape[1])
        residual = Y_all[now + 1] - Z @ W
        if self.readout == "regression" or (self.readout == "auto" and not self.dictionary.includes_state):
            readout, C = "regression", least_squares(Y_all, X_all)[0].T
        else:
            readout, C = "exact", np.hstack([np.eye(nx), np.zeros((nx, k - nx))])
        y = ca.SX.sym("y", k)
        decode = ca.Function("decode", [y], [ca.mtimes(ca.DM(C), y)], ["y"], ["x"])
        scaling = train.scaling()
        info = {"dictionary": self.dictionary.config(), "regularization": self.regularization,
                "input_form": self.input_form, "equilibria": held,
                "readout": readout, "n_transitions": int(Z.shape[0]), "regression_rank": rank,
                "n_regressors": int(Z.shape[1]), "train_one_step_mse": float(np.mean(residual**2))}
        model = LiftedModel(lift, decode, A, B, C, dt=train.dt, N=N, state_names=train.state_names,
                            input_names=train.input_names, angles=train.angles, x_mean=scaling.x_mean,
                            x_std=scaling.x_std, kind="edmd", info=info)
        if val is not None:
            from .evaluate import one_step_mse

            model.info["val_one_step_mse"] = one_step_mse(model, val)
        logger.info("EDMD %r: k=%d, %d transitions, rank %d/%d, train one-step MSE %.3g", self.dictionary, k,
                    Z.shape[0], rank, Z.shape[1], info["train_one_step_mse"])
        return model

    def __repr__(self) -> str:
        form = "" if self.input_form == "linear" else f", input_form={self.input_form!r}"
        return f"EDMD({self.dictionary!r}, regularization={self.regularization}, readout={self.readout!r}{form})"
