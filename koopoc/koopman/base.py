"""The lifted model every Koopman learner produces, and the folder it is saved in.

    y = lift(x),   y+ = A y + B u  [+ sum_i u_i N_i y],   x = decode(y)   (x = C y when linear)

The bracketed term is the bilinear input form (``N`` given): the effect of the input may depend
on the lifted state, as it does for control-affine plants (the cart-pole's force pushes the pole
one way hanging and the other way upright).

``lift`` and ``decode`` are CasADi Functions that include the state scaling, so a model serves
MPC (and is saved and loaded) without torch: learners (EDMD, DeepKoopman) build a
:class:`LiftedModel`; :func:`koopoc.koopman.folder.load` (``kp.load``) gives one back from its folder.
"""
from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np

from ..errors import ArgumentError, as_angle_indices, as_array, as_names, check_positive
from . import writer


class LiftedModel:
    """A linear (or input-bilinear) model in a lifted space, with CasADi lift and decode Functions.

    Parameters
    ----------
    lift : casadi.Function
        x (nx) -> y (k), physical units in.
    decode : casadi.Function
        y (k) -> x (nx), physical units out.
    A, B : array_like (k, k), (k, nu)
        The lifted dynamics y+ = A y + B u.
    C : array_like (nx, k), optional
        A linear read-out x = C y when one exists (exact for state-inclusive lifts); ``None``
        when only the nonlinear decoder reads the state out.
    dt : float
        The sampling time the model was identified at.
    N : array_like (nu, k, k), optional
        Bilinear input matrices: y+ = A y + B u + sum_i u_i N_i y. None (default): linear.
    state_names, input_names : sequence of str, optional
        Names of the states and inputs.
    angles : sequence of int, optional
        Indices of the angle states.
    x_mean, x_std : array_like (nx,), optional
        The state standardisation of the training data, (x - x_mean) / x_std, in which losses
        are reported (default 0 and 1). The lift and decode Functions already include whatever
        scaling the learner uses; these are for evaluation.
    lift_network : DenseLift, optional
        The same lift as ``lift``, in numpy (Deep Koopman lifts): the re-lifted prediction's fast
        path. Saved and loaded with the model.
    kind : str
        Which learner made it ("edmd", "deep_koopman", ...).
    info : dict, optional
        JSON-serialisable facts about the model (settings, training metrics).

    Examples
    --------
    >>> import casadi as ca, numpy as np, koopoc as kp
    >>> x = ca.SX.sym("x", 1)
    >>> lift = ca.Function("lift", [x], [x]); decode = ca.Function("decode", [x], [x])
    >>> m = kp.LiftedModel(lift, decode, A=[[0.9]], B=[[0.1]], C=[[1.0]], dt=0.1)
    >>> m.predict([1.0], [[0.0], [1.0]]).ravel().round(3)
    array([1.  , 0.9 , 0.91])
    """

    def __init__(self, lift: ca.Function, decode: ca.Function, A, B, C=None, *, dt: float, N=None,
                 state_names=None, input_names=None, angles=(), x_mean=None, x_std=None,
                 kind: str = "lifted", info=None, lift_network=None):
        if not isinstance(lift, ca.Function) or not isinstance(decode, ca.Function):
            raise ArgumentError("lift, decode: expected CasADi Functions x -> y and y -> x")
        nx, k = lift.size1_in(0), lift.size1_out(0)
        A = as_array(A, "A", (k, k))
        B = as_array(np.reshape(B, (k, -1)) if np.size(B) == 0 else B, "B", (k, None))
        if decode.size1_in(0) != k or decode.size1_out(0) != nx:
            raise ArgumentError(f"decode: expected a Function y ({k}) -> x ({nx}), got "
                                f"{decode.size1_in(0)} -> {decode.size1_out(0)}")
        if C is not None:
            C = as_array(C, "C", (nx, k))
        check_positive(dt, "dt")
        if N is not None:
            N = as_array(N, "N", (B.shape[1], k, k))
        self.lift_function, self.decode_function = lift, decode
        self.A, self.B, self.C, self.N = A, B, C, N
        self.nx, self.nu, self.k, self.dt = nx, B.shape[1], k, float(dt)
        self.state_names = as_names(state_names, nx, "x", "state_names")
        self.input_names = as_names(input_names, self.nu, "u", "input_names")
        self.angles = as_angle_indices(angles, self.state_names)
        self.x_mean = np.zeros(nx) if x_mean is None else as_array(x_mean, "x_mean", (nx,))
        self.x_std = np.ones(nx) if x_std is None else as_array(x_std, "x_std", (nx,))
        if np.any(self.x_std <= 0):
            raise ArgumentError(f"x_std: expected positive values, got {self.x_std}")
        if lift_network is not None:
            if (lift_network.nx, lift_network.k) != (nx, k):
                raise ArgumentError(f"lift_network: expected a lift x ({nx}) -> y ({k}) like lift's, got "
                                    f"{lift_network.nx} -> {lift_network.k}")
            x_check = np.linspace(-1.0, 1.0, nx) + lift_network.x_mean    # one point: the same function?
            gap = np.abs(lift_network.lift(x_check[None])[0] - np.asarray(lift(x_check)).ravel()).max()
            if not gap <= 1e-9 * max(1.0, np.abs(np.asarray(lift(x_check))).max()):
                raise ArgumentError(f"lift_network: expected the same function as lift, got values {gap:.3g} apart")
        self.lift_network = lift_network
        self.kind = kind
        self.info = dict(info or {})
        self._lift_map: dict[int, ca.Function] = {}

    @property
    def bilinear(self) -> bool:
        """True for the bilinear input form (N given)."""
        return self.N is not None

    # -- evaluation -------------------------------------------------------------------------
    def advance(self, Y, U) -> np.ndarray:
        """One step y+ = A y + B u (+ sum_i u_i N_i y) for batches Y (n, k), U (n, nu).

        Parameters
        ----------
        Y : array_like, shape (n, k)
            Lifted states.
        U : array_like, shape (n, nu)
            Inputs.

        Returns
        -------
        ndarray, shape (n, k)
        """
        Yn = Y @ self.A.T + U @ self.B.T
        if self.N is not None:
            Yn = Yn + np.einsum("ni,ikl,nl->nk", U, self.N, Y)
        return Yn

    def jacobians(self, y, u) -> tuple[np.ndarray, np.ndarray]:
        """d y+ / d y (k, k) and d y+ / d u (k, nu) at one (y, u): A + sum_i u_i N_i and
        B + [N_1 y ... N_nu y] (A and B for a linear model).

        Parameters
        ----------
        y : array_like, shape (k,)
            The lifted state.
        u : array_like, shape (nu,)
            The input.

        Returns
        -------
        tuple of ndarray
            (k, k) and (k, nu).
        """
        if self.N is None:
            return self.A, self.B
        return self.A + np.tensordot(u, self.N, 1), self.B + np.einsum("ikl,l->ki", self.N, y)

    def _mapped(self, fn: ca.Function, X: np.ndarray) -> np.ndarray:
        return np.asarray(fn.map(X.shape[0])(X.T)).T

    def lift(self, x) -> np.ndarray:
        """y = lift(x) for x (nx,) or a batch (n, nx).

        Parameters
        ----------
        x : array_like, shape (nx,) or (n, nx)
            State(s) in physical units.

        Returns
        -------
        ndarray, shape (k,) or (n, k)
        """
        x = np.asarray(x, dtype=float)
        X = as_array(x.reshape(-1, self.nx) if x.ndim == 1 else x, "x", (None, self.nx))
        Y = self._mapped(self.lift_function, X)
        return Y[0] if x.ndim == 1 else Y

    def decode(self, y) -> np.ndarray:
        """x = decode(y) for y (k,) or a batch (n, k).

        Parameters
        ----------
        y : array_like, shape (k,) or (n, k)
            Lifted state(s).

        Returns
        -------
        ndarray, shape (nx,) or (n, nx)
        """
        y = np.asarray(y, dtype=float)
        Y = as_array(y.reshape(-1, self.k) if y.ndim == 1 else y, "y", (None, self.k))
        X = self._mapped(self.decode_function, Y)
        return X[0] if y.ndim == 1 else X

    def predict(self, x0, U) -> np.ndarray:
        """Open-loop prediction: lift x0, roll the lifted dynamics, decode. Returns (len(U) + 1, nx)
        with row 0 equal to x0; batched x0 (n, nx) with U (n, T, nu) gives (n, T + 1, nx).

        Parameters
        ----------
        x0 : array_like, shape (nx,) or (n, nx)
            The start(s).
        U : array_like, shape (T, nu) or (n, T, nu)
            The inputs.

        Returns
        -------
        ndarray, shape (T + 1, nx) or (n, T + 1, nx)
        """
        x0 = np.asarray(x0, dtype=float)
        batched = x0.ndim == 2
        x0 = as_array(x0, "x0", (None, self.nx) if batched else (self.nx,))
        U = as_array(U, "U", (x0.shape[0], None, self.nu) if batched else (None, self.nu))
        X0, UU = (x0, U) if batched else (x0[None], U[None])
        Y = self.lift(X0)
        out = [X0]
        for t in range(UU.shape[1]):
            Y = self.advance(Y, UU[:, t])
            out.append(self.decode(Y))
        X = np.stack(out, axis=1)
        return X if batched else X[0]

    def to_casadi(self) -> dict:
        """The model as CasADi objects: ``lift`` and ``decode`` Functions, A, B, C as DM and N as a
        list of nu DM (None for a linear model)."""
        return {"lift": self.lift_function, "decode": self.decode_function, "A": ca.DM(self.A),
                "B": ca.DM(self.B), "C": None if self.C is None else ca.DM(self.C),
                "N": None if self.N is None else [ca.DM(n) for n in self.N]}

    # -- persistence ------------------------------------------------------------------------
    def save(self, folder) -> Path:
        """Write the model folder (model.json, matrices.npz), replacing an earlier model there
        whole (see :mod:`koopoc.koopman.folder`).

        Parameters
        ----------
        folder : str or Path
            The model folder: new, empty, or holding a koopoc model.

        Returns
        -------
        Path
        """
        with writer.replacing(folder) as tmp:
            writer.write_into(self, tmp)
        return Path(folder)

    def __repr__(self) -> str:
        form = ", bilinear=True" if self.N is not None else ""
        return (f"LiftedModel(kind={self.kind!r}, nx={self.nx}, nu={self.nu}, k={self.k}, dt={self.dt}, "
                f"linear_readout={self.C is not None}{form})")

