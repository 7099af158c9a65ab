"""Linear-systems analysis of a lifted model y+ = A y + B u, x = C y: spectrum, stability,
controllability, and the bridge to python-control.

Works on any :class:`~koopoc.koopman.base.LiftedModel` (EDMD or deep).

Examples
--------
>>> import casadi as ca, numpy as np, koopoc as kp
>>> x = ca.SX.sym("x", 2)
>>> f = ca.Function("f", [x], [x])
>>> m = kp.LiftedModel(f, f, A=np.diag([0.5, 0.9]), B=[[1.0], [1.0]], C=np.eye(2), dt=0.1)
>>> kp.analysis.spectral_radius(m), kp.analysis.is_stable(m), kp.analysis.controllability_rank(m)
(0.9, True, 2)
"""
from __future__ import annotations

import numpy as np

from .errors import ArgumentError
from .koopman.base import LiftedModel

__all__ = ["continuous_eigenvalues", "controllability_rank", "eigenvalues", "is_controllable", "is_stable",
           "plot_eigenvalues", "spectral_radius", "to_statespace"]


def _model(model) -> LiftedModel:
    if hasattr(model, "to_lifted") and not isinstance(model, LiftedModel):   # a learner (DeepKoopman)
        model = model.to_lifted()
    if not isinstance(model, LiftedModel):
        raise ArgumentError(f"model: expected a koopoc LiftedModel, got {type(model).__name__}")
    return model


def _linear(model, what: str) -> LiftedModel:
    model = _model(model)
    if model.N is not None:
        raise ArgumentError(f"model: {what} needs a linear model y+ = A y + B u; this one is bilinear "
                            "(its input matrix depends on y); use eigenvalues(model, u=...) for its spectrum")
    return model


def eigenvalues(model, u=None) -> np.ndarray:
    """Eigenvalues of the lifted A (complex, k of them), largest modulus first; for a bilinear
    model and an input ``u`` (nu,), of A + sum_i u_i N_i, the dynamics under that constant input.

    Parameters
    ----------
    model : LiftedModel or a learner with ``to_lifted()``
        The lifted model.
    u : array_like, shape (nu,), optional
        A constant input (bilinear models).

    Returns
    -------
    ndarray of complex, shape (k,)

    Examples
    --------
    >>> kp.analysis.eigenvalues(model)                                   # doctest: +SKIP
    >>> kp.analysis.eigenvalues(bilinear_model, u=[2.0])                 # doctest: +SKIP
    """
    model = _model(model)
    A = model.A
    if u is not None:
        u = np.asarray(u, dtype=float)
        if u.shape != (model.nu,) or not np.all(np.isfinite(u)):
            raise ArgumentError(f"u: expected {model.nu} finite input values, got {u.tolist()}")
        if model.N is not None:
            A = A + np.tensordot(u, model.N, 1)
    lam = np.linalg.eigvals(A).astype(complex)
    return lam[np.lexsort((lam.imag, -np.abs(lam)))]


def spectral_radius(model) -> float:
    """The spectral radius ``max |lambda(A)|``.

    Parameters
    ----------
    model : LiftedModel or a learner with ``to_lifted()``
        The lifted model.

    Returns
    -------
    float

    Examples
    --------
    >>> kp.analysis.spectral_radius(model)                               # doctest: +SKIP
    """
    return float(np.max(np.abs(eigenvalues(model))))


def is_stable(model, tol: float = 1e-9) -> bool:
    """The stability verdict of thesis eq. 3.31: stable when every ``|lambda_i(A)| < 1``.

    An eigenvalue counts as on or outside the unit circle unless ``|lambda| < 1 - tol``, so an
    integrator or rotation identified as ``|lambda| = 1`` up to rounding is not called stable.

    Parameters
    ----------
    model : LiftedModel or a learner with ``to_lifted()``
        The lifted model.
    tol : float, default 1e-9
        The margin inside the unit circle.

    Returns
    -------
    bool

    Examples
    --------
    >>> kp.analysis.is_stable(model, tol=1e-6)                           # doctest: +SKIP
    """
    if not isinstance(tol, (int, float, np.number)) or not 0 <= tol < 1:
        raise ArgumentError(f"tol: expected a number in [0, 1), got {tol!r}")
    return spectral_radius(model) < 1.0 - tol


def continuous_eigenvalues(model) -> np.ndarray:
    """log(lambda) / dt for each eigenvalue of A (principal branch, complex; same order as
    :func:`eigenvalues`): the continuous-time rates the discrete spectrum corresponds to.

    A zero eigenvalue maps to -inf; a negative real one to a rate with imaginary part pi / dt.

    Parameters
    ----------
    model : LiftedModel or a learner with ``to_lifted()``
        The lifted model.

    Returns
    -------
    ndarray of complex, shape (k,)

    Examples
    --------
    >>> kp.analysis.continuous_eigenvalues(model).real.max()            # doctest: +SKIP
    """
    lam = eigenvalues(model)
    with np.errstate(divide="ignore"):
        log = np.log(lam)
    out = np.empty_like(log)
    out.real, out.imag = log.real / model.dt, log.imag / model.dt  # complex division would turn -inf into nan
    return out


def to_statespace(model):
    """The model as a python-control discrete-time system ``control.ss(A, B, C, 0, dt)``.

    Inputs and outputs carry the model's input and state names. Needs the linear read-out C
    (a model decoded only through a nonlinear decoder raises KoopocError).

    Parameters
    ----------
    model : LiftedModel or a learner with ``to_lifted()``
        The lifted model.

    Returns
    -------
    control.StateSpace

    Examples
    --------
    >>> sys = kp.analysis.to_statespace(model)                           # doctest: +SKIP
    >>> sys.dt                                                           # doctest: +SKIP
    0.01
    """
    model = _linear(model, "to_statespace")
    import control

    if model.C is None:
        raise ArgumentError(f"model: expected a linear read-out C (x = C y) for a state-space system, got none "
                            f"({model.kind} model decoded only through its nonlinear decoder)")
    D = np.zeros((model.nx, model.nu))
    return control.ss(model.A, model.B, model.C, D, model.dt, inputs=list(model.input_names),
                      outputs=list(model.state_names))


def controllability_rank(model, tol: float | None = None) -> int:
    """Dimension of the controllable subspace, rank [B, AB, ..., A^(k-1) B], computed stably.

    The controllability matrix itself is never formed (its columns grow or shrink like
    ``|lambda|^j`` and its rank from an SVD is unreliable). Instead the orthogonal staircase of
    Krylov subspaces (as in MATLAB's ``ctrbf`` / SLICOT AB01ND) is used: start from an
    orthonormal basis of range(B); repeatedly map the newest directions by A, remove their
    components in the basis so far (twice, for orthogonality), and keep the directions whose
    singular values exceed ``tol``; stop when none is new or the basis has k columns.

    Parameters
    ----------
    model : LiftedModel or a learner with ``to_lifted()``
        The lifted model (linear).
    tol : float, optional
        Default ``10 k eps max(||A||_1, ||B||_1)``, MATLAB ``ctrbf``'s choice.

    Examples
    --------
    >>> kp.analysis.controllability_rank(model)                          # doctest: +SKIP
    """
    model = _linear(model, "controllability_rank")
    A, B, k = model.A, model.B, model.k
    if tol is None:
        tol = 10 * k * np.finfo(float).eps * max(np.linalg.norm(A, 1), np.linalg.norm(B, 1) if B.size else 0.0)
    elif not isinstance(tol, (int, float, np.number)) or not np.isfinite(tol) or tol < 0:
        raise ArgumentError(f"tol: expected a finite number >= 0, got {tol!r}")
    basis, new = np.zeros((k, 0)), B
    while new.size and basis.shape[1] < k:
        for _ in range(2):
            new = new - basis @ (basis.T @ new)
        U, sv, _ = np.linalg.svd(new, full_matrices=False)
        r = int(np.sum(sv > tol))
        if r == 0:
            break
        basis = np.hstack([basis, U[:, :r]])
        new = A @ U[:, :r]
    return int(basis.shape[1])


def is_controllable(model, tol: float | None = None) -> bool:
    """Whether :func:`controllability_rank` is the full lifted dimension k.

    Parameters
    ----------
    model : LiftedModel or a learner with ``to_lifted()``
        The lifted model.
    tol : float, optional
        As for :func:`controllability_rank`.

    Returns
    -------
    bool

    Examples
    --------
    >>> kp.analysis.is_controllable(model)                               # doctest: +SKIP
    """
    return controllability_rank(model, tol) == _model(model).k


def plot_eigenvalues(model, ax=None):
    """Draw the eigenvalues of A in the complex plane against the unit circle; return the figure.

    Without ``ax`` a new matplotlib Figure is made directly (no pyplot, no global state; it
    renders with the Agg canvas, so ``fig.savefig`` works without a screen).

    Parameters
    ----------
    model : LiftedModel or a learner with ``to_lifted()``
        The lifted model.
    ax : matplotlib.axes.Axes, optional
        Where to draw; default a new Figure.

    Returns
    -------
    matplotlib.figure.Figure

    Examples
    --------
    >>> fig = kp.analysis.plot_eigenvalues(model)                        # doctest: +SKIP
    >>> fig.savefig("eigenvalues.png")                                   # doctest: +SKIP
    """
    lam = eigenvalues(model)
    if ax is None:
        from matplotlib.figure import Figure

        fig = Figure(figsize=(4.5, 4.5))
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    t = np.linspace(0, 2 * np.pi, 400)
    ax.plot(np.cos(t), np.sin(t), "k--", lw=1, label="unit circle")
    ax.axhline(0, color="0.8", lw=0.5)
    ax.axvline(0, color="0.8", lw=0.5)
    stable = np.abs(lam) < 1
    ax.plot(lam.real[stable], lam.imag[stable], "o", mfc="none", label="|lambda| < 1")
    if not np.all(stable):
        ax.plot(lam.real[~stable], lam.imag[~stable], "rx", label="|lambda| >= 1")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("Re lambda")
    ax.set_ylabel("Im lambda")
    ax.set_title(f"eigenvalues of A ({model.kind}, k={model.k}, radius {np.max(np.abs(lam)):.4f})")
    ax.legend(loc="best", fontsize=8)
    return fig
