"""The re-lifted prediction and the sequence of QPs' small algebra where the C kernel of
:mod:`koopoc.mpc.prediction` is not built (no C compiler, or ``KOOPOC_COMPILE=0``).

A rollout is sequential: each state is the network of the one before, so it runs one state at a
time whatever the route, and with the cart-pole's 240-unit layers the per-call cost of numpy (about
a microsecond a call) is most of a step. :class:`NumpyKernel` makes a step a dozen calls on
arrays allocated once: the biases, the state's term and C B are folded into the layers' products
(each layer's input carries a trailing 1, the last one the state too), ELU is
``max(h, expm1(min(h, 0)))`` (three calls, the same values), and the Jacobians of a plan are one
batch, each layer one product over every step and tangent, on one BLAS thread (a product that
size is threaded by OpenBLAS, and on a busy machine the threads' waits were most of the step).

The QPs' small dense algebra (condensing, the warm start's Riccati recursion, the nonlinear cost)
runs in CasADi SX Functions evaluated in place (CasADi's buffer API): for a few states each is a
few thousand scalar operations, which CasADi's virtual machine runs in tens of microseconds where
numpy's dozens of small calls take hundreds. Figures: ``benchmarks/cartpole_relifted.py --path
compiled numpy``.
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ..errors import ArgumentError
from ..koopman.network import ReadOutLift

_blas = None


def one_blas_thread():
    """BLAS on one thread while the context lasts (:func:`koopoc.koopman.edmd.one_blas_thread`)."""
    global _blas
    if _blas is None:
        from ..koopman.edmd import one_blas_thread as limit
        _blas = limit
    return _blas()


class NumpyKernel:
    """A folded network (:class:`ReadOutLift`) and C B packed for rollouts one state at a time in
    numpy, with the calls of the C kernel (``rollout``, ``tracked``, ``jacobians``).

    Parameters
    ----------
    readout : ReadOutLift
        z = S lift(x), S = [C A; C N_1; ...].
    CB : ndarray, shape (nx, nu)
        C B.
    """

    def __init__(self, readout: ReadOutLift, CB: np.ndarray):
        net, nx, nu = readout.network, readout.nx, CB.shape[1]
        self.readout, self.nx, self.nu, self.CB = readout, nx, nu, np.asarray(CB, dtype=float)
        self.activation = readout.activation
        n_enc, n_ang = len(net.encoder_states), len(net.angles)
        self._enc, self._ang = list(net.encoder_states), list(net.angles)
        layers, n_layers = readout.layers, len(readout.layers)
        hidden = [layer.W.shape[0] for layer in layers[:-1]]
        # the first layer reads g = [x_enc, sin, cos, 1], the standardisation and its bias folded
        # in; the last reads [h, x, 1], its bias, the state's term and C B folded in (x+ = z_0 +
        # sum_i u_i (z_i + C B e_i)); with no hidden layer, the first is the last and g = [.., x, 1]
        W0, b0 = layers[0].W, layers[0].b
        scale = 1.0 / net.x_std[self._enc]
        first = np.hstack([W0[:, :n_enc] * scale, W0[:, n_enc:]])
        first_bias = b0 - W0[:, :n_enc] @ (net.x_mean[self._enc] * scale)
        cb_rows = np.concatenate([np.zeros(nx), self.CB.T.ravel()])
        self._g = np.zeros(n_enc + 2 * n_ang + (nx if n_layers == 1 else 0) + 1)
        self._g[-1] = 1.0
        self._h = [np.empty(w + 1) for w in hidden[:-1]] + ([np.empty(hidden[-1] + nx + 1)] if hidden else [])
        for h in self._h:
            h[-1] = 1.0
        self._t = [np.empty(w) for w in hidden]
        self._z = np.empty(readout.nz)
        self._state = self._h[-1][hidden[-1]:-1] if hidden else self._g[n_enc + 2 * n_ang:-1]
        self._layers = []       # (kind, weights, bias or None, input, output)
        for i, layer in enumerate(layers):
            source = self._g if i == 0 else self._h[i - 1]
            out = self._z if i == n_layers - 1 else self._h[i][:hidden[i]]
            if i == n_layers - 1:
                W = first if i == 0 else layer.W
                bias = first_bias if i == 0 else layer.b
                self._layers.append(("dense", np.hstack([W, readout.state_term, (bias + cb_rows)[:, None]]),
                                     None, source, out))
            elif i == 0:
                self._layers.append(("dense", np.hstack([first, first_bias[:, None]]), None, source, out))
            elif layer.stacked is not None:
                nb, r, c = layer.stacked.shape
                self._layers.append(("stacked", layer.stacked, layer.b.reshape(nb, r, 1),
                                     source[:hidden[i - 1]].reshape(nb, c, 1), out.reshape(nb, r, 1)))
            elif layer.dense:
                self._layers.append(("dense", np.hstack([layer.W, layer.b[:, None]]), None, source, out))
            else:
                self._layers.append(("blocks", layer, None, source[:hidden[i - 1]], out))
        self._hidden = [self._h[i][:w] for i, w in enumerate(hidden)]
        self._n_enc, self._n_ang = n_enc, n_ang

    def _activate(self, h: np.ndarray, t: np.ndarray) -> None:
        """activation(h) in place; t is scratch of h's size."""
        if self.activation == "elu":    # expm1(h) >= h: the max is h for h > 0, expm1(h) below
            np.minimum(h, 0.0, out=t)
            np.expm1(t, out=t)
            np.maximum(h, t, out=h)
        elif self.activation == "relu":
            np.maximum(h, 0.0, out=h)
        else:
            np.tanh(h, out=h)

    def _value(self, x: np.ndarray) -> np.ndarray:
        """z (nz,) for one state x (nx,), C B folded into the input rows; a view of a buffer."""
        g, ne, na = self._g, self._n_enc, self._n_ang
        for p, i in enumerate(self._enc):
            g[p] = x[i]
        for p, i in enumerate(self._ang):
            a = float(x[i])
            try:
                g[ne + p], g[ne + na + p] = math.sin(a), math.cos(a)
            except ValueError:      # an overflowed state: the prediction goes on non-finite, as numpy's
                g[ne + p] = g[ne + na + p] = math.nan
        self._state[:] = x
        last = len(self._layers) - 1
        for i, (kind, W, b, source, out) in enumerate(self._layers):
            if kind == "dense":
                np.dot(W, source, out=out)
            elif kind == "stacked":
                np.matmul(W, source, out=out)
                out += b
            else:
                out[:] = W.apply(source[:, None])[:, 0] + W.b
            if i < last:
                self._activate(self._hidden[i], self._t[i])
        return self._z

    def rollout(self, x0, U) -> np.ndarray:
        """X (N + 1, nx): x0 and the states along U (N, nu)."""
        U = np.asarray(U, dtype=float)
        X = np.empty((len(U) + 1, self.nx))
        X[0] = x0
        weights = np.hstack([np.ones((len(U), 1)), U])       # x+ = [1, u] (z_0; z_1 + C B e_1; ...)
        z = self._z.reshape(self.nu + 1, self.nx)
        for t in range(len(U)):
            self._value(X[t])
            np.dot(weights[t], z, out=X[t + 1])
        return X

    def tracked(self, x0, U, gains, targets, u_min, u_max, du_max, u_prev) -> tuple[np.ndarray, np.ndarray]:
        """:func:`koopoc.mpc.prediction.tracked_rollout` on this network: (inputs applied, states)."""
        U, gains = np.asarray(U, dtype=float), np.asarray(gains, dtype=float)
        n, nu = len(U), self.nu
        offsets = U - np.einsum("tij,tj->ti", gains, np.asarray(targets, dtype=float)[:n])    # U_t - K_t T_t
        X, weights = np.empty((n + 1, self.nx)), np.ones((n, nu + 1))
        X[0] = x0
        tracked = weights[:, 1:]
        z = self._z.reshape(nu + 1, self.nx)
        u_min, u_max = np.broadcast_to(np.asarray(u_min, dtype=float), (nu,)), \
            np.broadcast_to(np.asarray(u_max, dtype=float), (nu,))
        du = None if du_max is None else np.broadcast_to(np.asarray(du_max, dtype=float), (nu,))
        u_last = np.asarray(u_prev, dtype=float)
        for t in range(n):
            u = tracked[t]
            np.dot(gains[t], X[t], out=u)
            u += offsets[t]
            if du is None:      # np.clip's order: the lower bound first, NaN kept
                np.minimum(np.maximum(u, u_min, out=u), u_max, out=u)
            else:
                np.minimum(np.maximum(u, np.maximum(u_min, u_last - du), out=u),
                           np.minimum(u_max, u_last + du), out=u)
            u_last = u
            self._value(X[t])
            np.dot(weights[t], z, out=X[t + 1])
        return tracked.copy(), X

    def jacobians(self, X, U) -> tuple[np.ndarray, np.ndarray]:
        """A (N, nx, nx) and B (N, nx, nu) at the first N rows of X, with U (N, nu)."""
        X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
        n, nx, nu = len(U), self.nx, self.nu
        with one_blas_thread():
            z, dz = self.readout.jacobian(X[:n])
        w = np.hstack([np.ones((n, 1)), U])                 # x+ = sum_i w_i z_i + C B u
        A = np.einsum("ni,nixc->nxc", w, dz.reshape(n, nu + 1, nx, nx))
        B = self.CB[None] + z.reshape(n, nu + 1, nx)[:, 1:].transpose(0, 2, 1)
        return A, B
