"""Extended dynamic mode decomposition with control (EDMD): a dictionary lift and least squares.

Given a dictionary y = phi(x) and the transitions (x_t, u_t, x_{t+1}) of a Trajectories,

    [A B] = argmin  sum_t ||phi(x_{t+1}) - A phi(x_t) - B u_t||^2  +  regularization ||[A B]||_F^2

and the read-out x = C y is exact, C = [I 0], when the dictionary includes the state, or the
least-squares fit of x on y. With ``input_form="bilinear"`` the regression also fits N_i in
y+ = A y + B u + sum_i u_i N_i y (regressors [phi(x_t), u_t, u_t,i phi(x_t)]). The result is a :class:`~koopoc.koopman.base.LiftedModel` (kind
"edmd"), the same interface the deep model produces, with the dictionary as its CasADi lift.

The fit itself stays in numpy: the training states are lifted with the dictionary's
``evaluate`` (plain array arithmetic for Identity, Polynomial and ThinPlateRBF; the CasADi
Function mapped over the states for Custom), and :func:`least_squares` solves on the small Gram
matrix unless the regressors are ill-conditioned, on one BLAS thread (:func:`koopoc.one_blas_thread`).
"""
from __future__ import annotations

import logging

import casadi as ca
import numpy as np
from scipy.linalg import cho_factor, cho_solve

from ..blas import one_blas_thread
from ..data.trajectories import Scaling, Trajectories
from ..errors import ArgumentError, check_choice
from .base import LiftedModel
from .dictionaries import Delay, Dictionary
from .residual import one_step_mse

logger = logging.getLogger(__name__)

__all__ = ["EDMD", "GRAM_COND_MAX", "GRAM_CORRECT_ABOVE", "bilinear_terms", "equality_constrained",
           "equilibrium_arrays", "least_squares", "regression_rank", "split_bilinear"]
INPUT_FORMS = ("linear", "bilinear")


def bilinear_terms(Y, U) -> np.ndarray:
    """[U_1 Y, ..., U_nu Y] (n, nu k): the regressors of the N_i in y+ = A y + B u + sum u_i N_i y."""
    return np.hstack([U[:, [i]] * Y for i in range(U.shape[1])]) if U.shape[1] else np.zeros((len(Y), 0))


def split_bilinear(W, k: int, nu: int):
    """(A, B, N) from the solution W of [Y, U, bilinear_terms(Y, U)] W = Y+, whose rows are
    [A^T; B^T; N_1^T; ...; N_nu^T]; N is None when W has no bilinear rows (the linear form)."""
    N = W[k + nu:].T.reshape(k, nu, k).transpose(1, 0, 2) if len(W) > k + nu else None
    return W[:k].T, W[k:k + nu].T, N


# The largest condition number of the column-scaled regressors (the square root of their Gram
# matrix's) that least_squares solves through the Gram matrix. The normal equations alone lose
# accuracy as cond^2 eps; one corrected step recovers it while cond^2 eps stays well below 1.
# Against numpy.linalg.lstsq, on random 4000 x 30 regressors of prescribed condition and
# unequal column scales, residuals from 1e-8 to 1e-1 of the targets (max |dW| / max |W|, worst
# of three draws): plain normal equations 4e-15 / 3e-11 / 3e-9 / 2e-7 / 1e-5 / 2e-3 at
# cond 1e1 / 1e3 / 1e4 / 1e5 / 1e6 / 1e7; with the correction 3e-15 / 1e-13 / 2e-12 / 2e-11 /
# 2e-10 / 5e-6. Hence 1e6: a margin of 50 on the 1e-8 that the fits promise.
GRAM_COND_MAX = 1e6
# Up to this condition number the plain normal equations already agree with lstsq to 3e-11
# (above), so the correction step, two more products with the tall Z, is skipped.
GRAM_CORRECT_ABOVE = 1e3

def least_squares(Z, T, regularization: float = 0.0) -> tuple[np.ndarray, int]:
    """W = argmin ||Z W - T||_F^2 + regularization ||W||_F^2, and the numerical rank of Z.

    The columns of Z are scaled to unit norm (Zs = Z / norms; the penalty stays on the unscaled
    W, so it becomes regularization ||Ws / norms||^2 on the scaled coordinates Ws). Two routes,
    both on one BLAS thread (:func:`koopoc.one_blas_thread`):

    - the Gram route, when the scaled regressors (with the penalty, the stacked system
      [Zs; sqrt(regularization) diag(1 / norms)]) have a condition number of at most
      ``GRAM_COND_MAX`` = 1e6, read from the eigenvalues of their small (p, p) Gram matrix: a
      Cholesky solve of the normal equations, and above ``GRAM_CORRECT_ABOVE`` = 1e3 one
      correction step with the residual computed on the tall Z (the corrected semi-normal
      equations). It costs two products with Z (four with the correction), against an SVD of
      Z for ``numpy.linalg.lstsq``, and agrees with that solution to about 1e-10 relative to
      max |W| (the comment at GRAM_COND_MAX gives the measurements). Such a Z has full column
      rank for ``lstsq``'s own tolerance (eps max(n, p) ~ 1e-11 relative) by a wide margin, so
      the rank reported is the number of columns.
    - otherwise (ill-conditioned, rank-deficient, or fewer rows than columns), the SVD-based
      ``numpy.linalg.lstsq`` on the tall scaled matrix, as the stacked system [Zs;
      sqrt(regularization) diag(1 / norms)] W = [T; 0] when regularised: its rank, and for a
      rank-deficient unregularised problem the minimum-norm solution in the scaled
      coordinates, with a warning in the log.

    Which route ran is logged at DEBUG level.

    Examples
    --------
    >>> import numpy as np
    >>> from koopoc.koopman.edmd import least_squares
    >>> Z = np.array([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    >>> least_squares(Z, Z @ [[2.0], [3.0]])[0].ravel().round(12)
    array([2., 3.])
    """
    Z, T = np.asarray(Z, dtype=float), np.asarray(T, dtype=float)
    if Z.ndim != 2 or T.ndim != 2 or len(T) != len(Z):
        raise ArgumentError(f"T: expected regressors Z (n, p) and targets T (n, q) with the same n, "
                            f"got shapes {Z.shape} and {T.shape}")
    n, p = Z.shape
    if not np.all(np.isfinite(T)):
        raise ArgumentError("T: expected finite values in the regression targets, got NaN or inf")
    if p == 0:
        return np.zeros((0, T.shape[1])), 0
    with one_blas_thread():
        norms, penalty, G, cond = _scaled_gram(Z, regularization)
        factor = None
        if n >= p and cond <= GRAM_COND_MAX:
            try:
                factor = cho_factor(G)
            except np.linalg.LinAlgError:   # not expected at cond(G) <= 1e12; the SVD route then
                cond = np.inf
        if factor is not None:
            Ws = cho_solve(factor, (Z.T @ T) / norms[:, None])
            corrected = cond > GRAM_CORRECT_ABOVE
            if corrected:   # the normal equations' residual, from the residual on the tall Z
                ZtR = _residual_products(Z, T, Ws / norms[:, None])[0]
                Ws += cho_solve(factor, ZtR / norms[:, None] - penalty[:, None] * Ws)
            logger.debug("least squares: Gram route%s, %d x %d, condition %.3g",
                         " with a correction step" if corrected else "", n, p, cond)
            return Ws / norms[:, None], p
        Zs = Z / norms
        if regularization > 0:
            Zs = np.vstack([Zs, np.diag(np.sqrt(penalty))])
            T = np.vstack([T, np.zeros((p, T.shape[1]))])
        Ws, _, rank, _ = np.linalg.lstsq(Zs, T, rcond=None)
    logger.debug("least squares: SVD route (lstsq), %d x %d, condition %.3g above %.0e", n, p, cond, GRAM_COND_MAX)
    if rank < p and regularization == 0:
        logger.warning("least squares: rank %d of %d regressors (too few or collinear samples); "
                       "taking the minimum-norm solution - consider regularization > 0", rank, p)
    return Ws / norms[:, None], int(rank)


def _residual_products(Z, T, W, *, gram: bool = True, squares: bool = False):
    """Z^T (T - Z W) (with ``gram``) and the sum of squares of T - Z W (with ``squares``),
    block by block of rows: the residual never exists as a whole (n, q) array, whose fresh
    pages would cost more to fault in than the products themselves."""
    n, q = T.shape
    ZtR, ss = np.zeros((Z.shape[1], q)), 0.0
    step = max(1024, 2**18 // max(1, Z.shape[1] + q))
    block = np.empty((min(step, n), q))    # one buffer for every block: no fresh pages after the first
    for lo in range(0, n, step):
        Zb = Z[lo:lo + step]
        R = block[:len(Zb)]
        np.subtract(T[lo:lo + step], np.matmul(Zb, W, out=R), out=R)
        if gram:
            ZtR += Zb.T @ R
        if squares:
            ss += float(np.vdot(R, R))
    return ZtR, ss


def _scaled_gram(Z, regularization: float = 0.0):
    """(norms, penalty, G, cond) of Z (n, p), p >= 1: the column norms (0 read as 1), the diagonal
    regularization / norms^2 that the penalty adds, the Gram matrix G of the column-scaled Z plus
    that diagonal, and the condition number of the scaled (stacked) regressors, sqrt(cond(G)),
    inf when G is not numerically positive definite. Call under :func:`koopoc.one_blas_thread`."""
    if not np.all(np.isfinite(Z)):
        raise ArgumentError("Z: expected finite values in the regressors, got NaN or inf")
    G = Z.T @ Z
    norms = np.sqrt(np.diag(G))
    norms = np.where(norms > 0, norms, 1.0)
    penalty = regularization / norms**2
    G = G / np.outer(norms, norms) + np.diag(penalty)
    eig = np.linalg.eigvalsh(G)
    return norms, penalty, G, (float(np.sqrt(eig[-1] / eig[0])) if eig[0] > 0 else np.inf)


def regression_rank(Z) -> int:
    """The numerical rank of the column-scaled Z (n, p), as :func:`least_squares` reports it.

    p when the Gram matrix certifies a condition number of at most ``GRAM_COND_MAX`` (and
    n >= p); otherwise the SVD rank with ``lstsq``'s tolerance, singular values above
    eps max(n, p) times the largest.

    Examples
    --------
    >>> import numpy as np
    >>> from koopoc.koopman.edmd import regression_rank
    >>> Z = np.random.default_rng(0).normal(size=(20, 2))
    >>> regression_rank(Z), regression_rank(np.c_[Z, 3 * Z[:, 0]])
    (2, 2)
    """
    Z = np.asarray(Z, dtype=float)
    if Z.ndim != 2:
        raise ArgumentError(f"Z: expected regressors of shape (n, p), got shape {Z.shape}")
    n, p = Z.shape
    if p == 0:
        return 0
    with one_blas_thread():
        norms, _, _, cond = _scaled_gram(Z)
        if n >= p and cond <= GRAM_COND_MAX:
            return p
        sv = np.linalg.svd(Z / norms, compute_uv=False)
    return int(np.sum(sv > np.finfo(float).eps * max(n, p) * sv[0])) if sv.size and sv[0] > 0 else 0


def equilibrium_arrays(equilibria, nx: int, nu: int) -> tuple[np.ndarray, np.ndarray]:
    """(X_e (n, nx), U_e (n, nu)) from a sequence of (x_e, u_e) pairs, checked."""
    try:
        pairs = [(np.asarray(x, dtype=float).ravel(), np.asarray(u, dtype=float).ravel()) for x, u in equilibria]
    except (TypeError, ValueError):
        raise ArgumentError(f"equilibria: expected a sequence of (x_e, u_e) pairs, got {equilibria!r}") from None
    for j, (x, u) in enumerate(pairs):
        if x.size != nx or u.size != nu or not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
            raise ArgumentError(f"equilibria[{j}]: expected finite x_e of {nx} and u_e of {nu} values, "
                                f"got {x.size} and {u.size} values ({x.tolist()}, {u.tolist()})")
    if not pairs:
        raise ArgumentError("equilibria: expected at least one (x_e, u_e) pair, got none")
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
        raise ArgumentError(f"equilibria: expected points the lift can hold fixed together, got conflicting ones "
                            f"(the closest fit misses by {gap:.3g})")
    _, sv, Vt = np.linalg.svd(Z_es)
    rank = int(np.sum(sv > 1e-10 * sv[0])) if sv.size else 0
    V_0 = Vt[rank:].T / norms[:, None]
    if not V_0.shape[1]:
        return W_p
    with one_blas_thread():   # the two products with the tall Z (see one_blas_thread)
        ZV, R = Z @ V_0, T - Z @ W_p
    return W_p + V_0 @ solve(ZV, R)


#: The most lifted features EDMD fits: a dense regression over 10,000 features needs about 1 GB for
#: its Gram matrix and a CasADi lift of that size takes minutes to build.
MAX_FEATURES = 10_000


class EDMD:
    """EDMD with control: a dictionary lift and a least-squares fit of A, B and C.

    Parameters
    ----------
    dictionary : koopoc.dictionaries.Dictionary
        The lift (Polynomial, ThinPlateRBF, Identity for DMDc, Custom, or Delay for a
        time-delay lift, whose model takes the delay vector as its state); fitted on the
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

    Examples
    --------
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
            raise ArgumentError(f"dictionary: expected a koopoc.dictionaries dictionary (Polynomial, ThinPlateRBF, "
                                f"Identity, Custom), got {type(dictionary).__name__}")
        ok = isinstance(regularization, (int, float, np.number)) and not isinstance(regularization, bool)
        if not ok or not np.isfinite(regularization) or regularization < 0:
            raise ArgumentError(f"regularization: expected a finite number >= 0, got {regularization!r}")
        check_choice(readout, "readout", {"auto", "exact", "regression"})
        check_choice(input_form, "input_form", INPUT_FORMS)
        if readout == "exact" and not dictionary.includes_state:
            raise ArgumentError(f"readout: 'exact' needs a dictionary whose first features are the state, "
                                f"got {dictionary!r} (includes_state=False); use 'regression' or 'auto'")
        self.dictionary, self.regularization, self.readout = dictionary, float(regularization), readout
        self.input_form, self.equilibria = input_form, equilibria

    def lift_function(self, nx: int) -> ca.Function:
        """The (fitted) dictionary as the CasADi Function lift: x (nx) -> y (k).

        Parameters
        ----------
        nx : int
            Number of states.

        Returns
        -------
        casadi.Function
        """
        lift = self.dictionary.function(nx, "lift")
        k = self.dictionary.n_features(nx)
        if lift.size1_out(0) != k:
            raise ArgumentError(f"dictionary: expression gives {lift.size1_out(0)} features, n_features says {k}")
        return lift

    def _features(self, X, k: int) -> np.ndarray:
        """The dictionary's features of the states X (n, nx), (n, k), checked against k."""
        Y = self.dictionary.evaluate(X)
        if Y.shape != (len(X), k):
            raise ArgumentError(f"dictionary: evaluate gives features of shape {Y.shape}, expected ({len(X)}, {k}) "
                                f"as the expression ({self.dictionary!r})")
        return Y

    def _regressors(self, Y, U, lengths) -> tuple[np.ndarray, np.ndarray]:
        """(Z, T): the regressors [y_t, u_t, u_t,1 y_t, ...] (n, p) and the targets y_t+1 (n, k)
        of every transition, from the features Y of all states (trajectory after trajectory,
        T_i + 1 states each for ``lengths`` T_i) and the inputs U (n, nu).

        Both are column-major (views of feature-major arrays): the copies below move contiguous
        runs, and the Gram products need no transposed copy.
        """
        k, nu, n = Y.shape[1], U.shape[1], len(U)
        bilinear = self.input_form == "bilinear"
        Yt = Y.T
        Zt = np.empty((k + nu + (nu * k if bilinear else 0), n))
        Tt = np.empty((k, n))
        src = dst = 0
        for T in lengths:
            Zt[:k, dst:dst + T] = Yt[:, src:src + T]
            Tt[:, dst:dst + T] = Yt[:, src + 1:src + T + 1]
            src, dst = src + T + 1, dst + T
        Zt[k:k + nu] = U.T
        if bilinear:   # the column blocks of bilinear_terms(Y_t, U)
            for i in range(nu):
                np.multiply(U[:, i], Zt[:k], out=Zt[k + nu + i * k:k + nu + (i + 1) * k])
        return Zt.T, Tt.T

    def fit(self, train: Trajectories, val: Trajectories | None = None) -> LiftedModel:
        """Fit the dictionary, A, B and C on ``train``; return the LiftedModel.

        ``info`` records the dictionary config (with its fitted centres), the regularization,
        the read-out used, the number of transitions, the rank of the column-scaled regressors
        (:func:`regression_rank`, constrained or not) and
        ``train_one_step_mse`` (mean over transitions and lifted components of the squared
        one-step error in the lifted space, thesis eq. 4.3 as an element mean); with ``val``
        also ``val_one_step_mse``. x_mean and x_std are ``train.scaling()``.

        Parameters
        ----------
        train : Trajectories
            Training data.
        val : Trajectories, optional
            Validation data, for ``info["val_one_step_mse"]``.

        Returns
        -------
        LiftedModel
        """
        for name, data in (("train", train), ("val", val)):
            if data is not None and not isinstance(data, Trajectories):
                raise ArgumentError(f"{name}: expected koopoc Trajectories, got {type(data).__name__}")
        if isinstance(self.dictionary, Delay):   # the lift's input is the delay vector, not the data's state
            train, val = self.dictionary.embed(train), None if val is None else self.dictionary.embed(val)
        if train.n_samples == 0:
            raise ArgumentError("train: expected at least one transition (x_t, u_t, x_t+1), got none")
        if val is not None and (val.nx, val.nu) != (train.nx, train.nu):
            raise ArgumentError(f"val: expected nx={train.nx}, nu={train.nu} (as in train), got nx={val.nx}, nu={val.nu}")
        nx = train.nx
        k = self.dictionary.n_features(nx)
        if k > MAX_FEATURES:     # before any expression is built: its size grows with k
            raise ArgumentError(f"dictionary: {self.dictionary!r} on {nx} states has {k:,} features, more than "
                                f"EDMD fits ({MAX_FEATURES:,}: the regression's k^2 memory and the lift's size); "
                                "choose a smaller degree or fewer centres")
        # the tall arrays are kept channel-major (Fortran order): the scaling reads them in place and
        # the regressors' copies move contiguous runs. Their fresh pages, not the products, were most
        # of a DMDc fit's time.
        X_all = np.concatenate(train.x_list, out=np.empty((nx, sum(map(len, train.x_list)))).T)
        self.dictionary.fit(X_all)
        lift = self.lift_function(nx)
        k = lift.size1_out(0)
        Y_all = self._features(X_all, k)
        if not np.all(np.isfinite(Y_all)):
            raise ArgumentError(f"dictionary: the lifted training states contain NaN or inf ({self.dictionary!r})")
        U_all = np.concatenate(train.u_list)
        bilinear = self.input_form == "bilinear"
        Z, Y_next = self._regressors(Y_all, U_all, train.lengths)
        held = None
        if self.equilibria is None:
            W, rank = least_squares(Z, Y_next, self.regularization)
        else:
            X_e, U_e = equilibrium_arrays(self.equilibria, nx, U_all.shape[1])
            Y_e = self._features(X_e, k)
            Z_e = np.hstack([Y_e, U_e, bilinear_terms(Y_e, U_e) if bilinear else np.zeros((len(Y_e), 0))])
            W = equality_constrained(lambda Z_, T_: least_squares(Z_, T_, self.regularization)[0], Z, Y_next,
                                     Z_e, Y_e)
            rank = regression_rank(Z)
            held = [[x.tolist(), u.tolist()] for x, u in zip(X_e, U_e)]
        A, B, N = split_bilinear(W, k, U_all.shape[1])
        with one_blas_thread():
            mse = _residual_products(Z, Y_next, W, gram=False, squares=True)[1] / Y_next.size
        if self.readout == "regression" or (self.readout == "auto" and not self.dictionary.includes_state):
            readout, C = "regression", least_squares(Y_all, X_all)[0].T
        else:
            readout, C = "exact", np.hstack([np.eye(nx), np.zeros((nx, k - nx))])
        y = ca.SX.sym("y", k)
        decode = ca.Function("decode", [y], [ca.mtimes(ca.DM(C), y)], ["y"], ["x"])
        scaling = Scaling.of_samples(X_all, Z[:, k:k + U_all.shape[1]])
        info = {"dictionary": self.dictionary.config(), "regularization": self.regularization,
                "input_form": self.input_form, "equilibria": held,
                "readout": readout, "n_transitions": int(Z.shape[0]), "regression_rank": rank,
                "n_regressors": int(Z.shape[1]), "train_one_step_mse": mse}
        model = LiftedModel(lift, decode, A, B, C, dt=train.dt, N=N, state_names=train.state_names,
                            input_names=train.input_names, angles=train.angles, x_mean=scaling.x_mean,
                            x_std=scaling.x_std, kind="edmd", info=info)
        if val is not None:
            model.info["val_one_step_mse"] = one_step_mse(model, val)
        logger.info("EDMD %r: k=%d, %d transitions, rank %d/%d, train one-step MSE %.3g", self.dictionary, k,
                    Z.shape[0], rank, Z.shape[1], info["train_one_step_mse"])
        return model

    def __repr__(self) -> str:
        form = "" if self.input_form == "linear" else f", input_form={self.input_form!r}"
        return f"EDMD({self.dictionary!r}, regularization={self.regularization}, readout={self.readout!r}{form})"
