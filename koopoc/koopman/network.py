"""A Deep Koopman lift evaluated in numpy, with its Jacobians: the fast path of the re-lifted
prediction, which needs lift(x) and d lift / d x at every step of every plan.

The lift is the one :func:`koopoc.koopman.export.lift_function` builds in CasADi: standardise
x, keep the states the encoder sees, append sin and cos of its angles, apply the dense layers
and activations, and (for a state-inclusive lift) put x / x_std in front. CasADi evaluates such
a graph one scalar operation at a time; here each layer is one matrix product over a whole batch
of states, and the Jacobians are pushed forward through the layers the same way. Plain numpy, so
a saved model keeps it without torch.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
from scipy.linalg import block_diag

from ..errors import ArgumentError, as_array, check_choice

ACTIVATIONS = ("relu", "elu", "tanh")


def _value(name: str, h: np.ndarray) -> np.ndarray:
    """activation(h), elementwise (ELU with alpha = 1, as torch's default)."""
    if name == "relu":
        return np.maximum(h, 0.0)
    if name == "elu":
        return np.maximum(h, 0.0) + np.expm1(np.minimum(h, 0.0))
    return np.tanh(h)


def casadi_activation(name: str, h):
    """activation(h) on a CasADi expression (ELU without a branch)."""
    if name == "relu":
        return ca.fmax(h, 0)
    if name == "elu":
        return ca.fmax(h, 0) + ca.fmin(ca.expm1(h), 0)
    return ca.tanh(h)


def _activate(name: str, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(activation(h), its derivative at h), elementwise."""
    v = _value(name, h)
    if name == "relu":
        return v, (h > 0).astype(float)
    if name == "elu":   # exp(h) = v + 1 where h <= 0
        return v, np.where(h > 0, 1.0, v + 1.0)
    return v, 1.0 - v * v


class DenseLift:
    """y = lift(x) for a dense network, batched, with forward-mode Jacobians.

    Parameters
    ----------
    weights, biases : sequences of arrays
        The layers, first to last: W_l (out, in) and b_l (out,); the activation follows every
        layer but the last.
    activation : {"relu", "elu", "tanh"}
    x_mean, x_std : array_like (nx,)
        The encoder sees (x - x_mean) / x_std.
    encoder_states : sequence of int
        The standardised states the encoder sees, in order.
    angles : sequence of int
        States whose sin and cos follow them in the encoder's input.
    include_state : bool
        y = [x / x_std; phi(x)] (True) or y = phi(x).

    Examples
    --------
    >>> import numpy as np
    >>> lift = DenseLift([np.ones((2, 1))], [np.zeros(2)], "tanh", [0.0], [2.0], [0], [], True)
    >>> lift.lift(np.array([[4.0]]))
    array([[2., 2., 2.]])
    >>> lift.jacobian(np.array([[4.0]]))[1][0].ravel()
    array([0.5, 0.5, 0.5])
    """

    def __init__(self, weights, biases, activation: str, x_mean, x_std, encoder_states, angles,
                 include_state: bool):
        check_choice(activation, "activation", ACTIVATIONS)
        self.weights = [np.asarray(W, dtype=float) for W in weights]
        self.biases = [np.asarray(b, dtype=float) for b in biases]
        if not self.weights or len(self.weights) != len(self.biases):
            raise ArgumentError(f"weights, biases: expected as many biases as layers (at least one), got "
                                f"{len(self.weights)} and {len(self.biases)}")
        self.x_mean = np.asarray(x_mean, dtype=float).ravel()
        self.nx = self.x_mean.size
        self.x_std = as_array(x_std, "x_std", (self.nx,))
        self.encoder_states = [int(i) for i in encoder_states]
        self.angles = [int(i) for i in angles]
        if np.any(self.x_std <= 0) or any(not 0 <= i < self.nx for i in [*self.encoder_states, *self.angles]):
            raise ArgumentError(f"x_std, encoder_states, angles: expected positive x_std and state indices in "
                                f"[0, {self.nx}), got {self.x_std}, {self.encoder_states}, {self.angles}")
        self.activation, self.include_state = activation, bool(include_state)
        n_in = len(self.encoder_states) + 2 * len(self.angles)
        for layer, (W, b) in enumerate(zip(self.weights, self.biases)):
            if W.ndim != 2 or W.shape[1] != n_in or b.shape != (W.shape[0],):
                raise ArgumentError(f"weights[{layer}]: expected ({b.shape[0] if b.ndim == 1 else '?'}, {n_in}) "
                                    f"with a matching bias, got {W.shape} and {b.shape}")
            n_in = W.shape[0]
        self.k = n_in + (self.nx if self.include_state else 0)

    def _features(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The encoder's input (n, f) and its Jacobian in x, per sample (n, f, nx)."""
        n = X.shape[0]
        Z = (X - self.x_mean) / self.x_std
        a = X[:, self.angles]
        F = np.hstack([Z[:, self.encoder_states], np.sin(a), np.cos(a)])
        J = np.zeros((n, F.shape[1], self.nx))
        r = np.arange(len(self.encoder_states))
        J[:, r, self.encoder_states] = 1.0 / self.x_std[self.encoder_states]
        s, q = len(r) + np.arange(len(self.angles)), len(r) + len(self.angles) + np.arange(len(self.angles))
        J[:, s, self.angles] = np.cos(a)
        J[:, q, self.angles] = -np.sin(a)
        return F, J

    def _checked(self, X) -> np.ndarray:
        return as_array(X, "x", (None, self.nx))

    def lift(self, X) -> np.ndarray:
        """y (n, k) for x (n, nx)."""
        X = self._checked(X)
        h = self._features(X)[0]
        for layer, (W, b) in enumerate(zip(self.weights, self.biases)):
            h = h @ W.T + b
            if layer < len(self.weights) - 1:
                h = _value(self.activation, h)
        return np.hstack([X / self.x_std, h]) if self.include_state else h

    def lift_one(self, x: np.ndarray) -> np.ndarray:
        """y (k,) for one state x (nx,), unchecked: the inner loop of a rollout."""
        a = x[self.angles]
        h = np.concatenate((((x - self.x_mean) / self.x_std)[self.encoder_states], np.sin(a), np.cos(a)))
        for W, b in zip(self.weights[:-1], self.biases[:-1]):
            h = _value(self.activation, W @ h + b)
        h = self.weights[-1] @ h + self.biases[-1]
        return np.concatenate((x / self.x_std, h)) if self.include_state else h

    def jacobian(self, X) -> tuple[np.ndarray, np.ndarray]:
        """(y (n, k), d y / d x (n, k, nx)) for x (n, nx)."""
        X = self._checked(X)
        n = X.shape[0]
        h, J = self._features(X)
        J = J.transpose(1, 0, 2)    # (f, n, nx): each layer is then one matrix product
        for layer, (W, b) in enumerate(zip(self.weights, self.biases)):
            h, J = h @ W.T + b, (W @ J.reshape(W.shape[1], -1)).reshape(W.shape[0], n, self.nx)
            if layer < len(self.weights) - 1:
                h, slope = _activate(self.activation, h)
                J = J * slope.T[:, :, None]
        J = J.transpose(1, 0, 2)
        if not self.include_state:
            return h, J
        state = np.broadcast_to(np.diag(1.0 / self.x_std), (X.shape[0], self.nx, self.nx))
        return np.hstack([X / self.x_std, h]), np.concatenate([state, J], axis=1)

    def function(self, symbolic: str = "MX") -> ca.Function:
        """The same lift as a CasADi Function x (nx) -> y (k): an MX graph of dense matrix
        products (SX on request, which makes larger generated C)."""
        check_choice(symbolic, "symbolic", ("MX", "SX"))
        x = (ca.MX if symbolic == "MX" else ca.SX).sym("x", self.nx)
        z = (x - ca.DM(self.x_mean)) / ca.DM(self.x_std)
        parts = [z[self.encoder_states]] if self.encoder_states else []
        if self.angles:
            a = ca.vertcat(*[x[i] for i in self.angles])
            parts += [ca.sin(a), ca.cos(a)]
        h = ca.vertcat(*parts)
        for layer, (W, b) in enumerate(zip(self.weights, self.biases)):
            h = ca.mtimes(ca.DM(W), h) + ca.DM(b)
            if layer < len(self.weights) - 1:
                h = casadi_activation(self.activation, h)
        y = ca.vertcat(x / ca.DM(self.x_std), h) if self.include_state else h
        return ca.Function("lift", [x], [y], ["x"], ["y"])

    @classmethod
    def stack(cls, networks) -> "DenseLift | None":
        """One state-inclusive network computing [x / x_std; phi_1; ...; phi_M] for networks that
        see the same inputs alike (scaling, encoder states, angles, activation, depth): the first
        layers stacked, the later ones block-diagonal. None when any is missing or they differ."""
        if any(n is None or not n.include_state for n in networks):
            return None
        first = networks[0]
        same = [(n.activation, len(n.weights), n.encoder_states, n.angles) ==
                (first.activation, len(first.weights), first.encoder_states, first.angles)
                and np.array_equal(n.x_mean, first.x_mean) and np.array_equal(n.x_std, first.x_std) for n in networks]
        if not all(same):
            return None
        weights = [np.vstack([n.weights[0] for n in networks])]
        weights += [block_diag(*[n.weights[layer] for n in networks]) for layer in range(1, len(first.weights))]
        biases = [np.concatenate([n.biases[layer] for n in networks]) for layer in range(len(first.weights))]
        return cls(weights, biases, first.activation, first.x_mean, first.x_std, first.encoder_states, first.angles,
                   True)

    # -- persistence (in the LiftedModel's matrices file and header) --------------------------
    def arrays(self) -> dict:
        """The weights as named arrays, for ``numpy.savez``."""
        out = {f"lift_W{i}": W for i, W in enumerate(self.weights)}
        out.update({f"lift_b{i}": b for i, b in enumerate(self.biases)})
        return out

    def header(self) -> dict:
        """The JSON-safe settings that, with :meth:`arrays`, rebuild this lift."""
        return {"layers": len(self.weights), "activation": self.activation, "x_mean": self.x_mean.tolist(),
                "x_std": self.x_std.tolist(), "encoder_states": self.encoder_states, "angles": self.angles,
                "include_state": self.include_state}

    @classmethod
    def from_saved(cls, header: dict, arrays: dict) -> "DenseLift":
        n = int(header["layers"])
        return cls([arrays[f"lift_W{i}"] for i in range(n)], [arrays[f"lift_b{i}"] for i in range(n)],
                   header["activation"], header["x_mean"], header["x_std"], header["encoder_states"],
                   header["angles"], header["include_state"])


def dense_blocks(W: np.ndarray) -> list[tuple[int, int, int, int]]:
    """The dense blocks that hold every nonzero of ``W``: (first row, rows, first column,
    columns) for runs of consecutive rows whose nonzero columns fall in one range.

    A block-diagonal matrix (the later layers of a stacked ensemble, :meth:`DenseLift.stack`)
    gives its diagonal blocks, a dense one a single block; products then skip the zeros between
    blocks, which are most of a stacked network's weights.

    Examples
    --------
    >>> dense_blocks(np.array([[1.0, 2, 0], [3, 0, 0], [0, 0, 4]]))
    [(0, 2, 0, 2), (2, 1, 2, 1)]
    """
    W = np.asarray(W)
    blocks, start, lo, hi = [], 0, None, None
    for r in range(W.shape[0]):
        cols = np.flatnonzero(W[r])
        if not cols.size:       # a row of zeros goes with the block it is in
            continue
        if lo is not None and (cols[0] >= hi or cols[-1] < lo):
            blocks.append((start, r - start, lo, hi - lo))
            start, lo, hi = r, None, None
        lo = cols[0] if lo is None else min(lo, cols[0])
        hi = cols[-1] + 1 if hi is None else max(hi, cols[-1] + 1)
    blocks.append((start, W.shape[0] - start, 0 if lo is None else lo, 0 if lo is None else hi - lo))
    return [tuple(int(v) for v in b) for b in blocks]


class _Layer:
    """W h + b over a batch, on W's dense blocks: one product when W is dense, one batched
    product when its blocks tile it as equal diagonal blocks, else one product a block."""

    def __init__(self, W: np.ndarray, b: np.ndarray):
        self.W, self.b, self.blocks = W, b, dense_blocks(W)
        r, c = self.blocks[0][1], self.blocks[0][3]
        tiled = len(self.blocks) > 1 and all(blk == (i * r, r, i * c, c) for i, blk in enumerate(self.blocks)) and \
            len(self.blocks) * r == W.shape[0] and len(self.blocks) * c == W.shape[1]
        self.stacked = np.stack([W[i * r:(i + 1) * r, i * c:(i + 1) * c] for i in range(len(self.blocks))]) \
            if tiled else None
        self.dense = len(self.blocks) == 1 and self.blocks[0] == (0, W.shape[0], 0, W.shape[1])

    def apply(self, H: np.ndarray) -> np.ndarray:
        """W H for H (in, m): (out, m), without the bias."""
        if self.dense or (self.stacked is None and len(self.blocks) == 1):
            return self.W @ H
        if self.stacked is not None:
            nb, r, c = self.stacked.shape
            return (self.stacked @ H.reshape(nb, c, -1)).reshape(nb * r, -1)
        out = np.zeros((self.W.shape[0], H.shape[1]))
        for r0, nr, c0, nc in self.blocks:
            out[r0:r0 + nr] = self.W[r0:r0 + nr, c0:c0 + nc] @ H[c0:c0 + nc]
        return out


class ReadOutLift:
    """z = S lift(x) for a fixed matrix S (nz, k), without forming lift(x): S is folded into the
    last layer (S_phi W_L, S_phi b_L) and, for a state-inclusive lift, into the state's rows.

    The re-lifted prediction needs only S = [C A; C N_1; ...] times the lift, nz = (1 + nu) nx
    rows where the lift has k (on the cart-pole's stacked three lifts, 8 rows where the last
    layer has 270), and its Jacobian only in the states the encoder sees. Layers run on their
    dense blocks (:func:`dense_blocks`).

    Parameters
    ----------
    network : DenseLift
    S : array_like (nz, k)
    """

    def __init__(self, network: "DenseLift", S):
        S = as_array(S, "S", (None, network.k))
        nx = network.nx
        self.network, self.nx, self.nz, self.activation = network, nx, S.shape[0], network.activation
        S_state, S_phi = (S[:, :nx], S[:, nx:]) if network.include_state else (np.zeros((S.shape[0], nx)), S)
        self.state_term = S_state / network.x_std        # z = state_term x + S_phi phi(x)
        weights = network.weights[:-1] + [S_phi @ network.weights[-1]]
        biases = network.biases[:-1] + [S_phi @ network.biases[-1]]
        self.layers = [_Layer(W, b) for W, b in zip(weights, biases)]
        # the states the encoder's input depends on: the Jacobian's only columns beyond state_term
        self.tangent_states = sorted(set(network.encoder_states) | set(network.angles))

    def _features(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The encoder's input (n, f) and its Jacobian in the tangent states (n, f, nt)."""
        F, J = self.network._features(X)
        return F, J[:, :, self.tangent_states]

    def value(self, X) -> np.ndarray:
        """z (n, nz) for x (n, nx)."""
        X = as_array(X, "x", (None, self.nx))
        H = self._features(X)[0].T
        for i, layer in enumerate(self.layers):
            H = layer.apply(H) + layer.b[:, None]
            if i < len(self.layers) - 1:
                H = _value(self.activation, H)
        return H.T + X @ self.state_term.T

    def value_one(self, x: np.ndarray) -> np.ndarray:
        """z (nz,) for one state x (nx,), unchecked: the plain reference the re-lifted rollouts
        (``koopoc.mpc.fallback``, the C kernel) are tested against."""
        net = self.network
        a = x[net.angles]
        h = np.concatenate((((x - net.x_mean) / net.x_std)[net.encoder_states], np.sin(a), np.cos(a)))[:, None]
        for i, layer in enumerate(self.layers):
            h = layer.apply(h) + layer.b[:, None]
            if i < len(self.layers) - 1:
                h = _value(self.activation, h)
        return h[:, 0] + self.state_term @ x

    def jacobian(self, X) -> tuple[np.ndarray, np.ndarray]:
        """(z (n, nz), d z / d x (n, nz, nx)) for x (n, nx), forward through the layers with one
        tangent per state the encoder sees, every sample in one product a layer."""
        X = as_array(X, "x", (None, self.nx))
        n, nt = X.shape[0], len(self.tangent_states)
        F, J = self._features(X)
        H, T = F.T, J.transpose(1, 0, 2).reshape(F.shape[1], n * nt)     # (f, n), (f, n nt)
        for i, layer in enumerate(self.layers):
            H, T = layer.apply(H) + layer.b[:, None], layer.apply(T)
            if i < len(self.layers) - 1:
                H, slope = _activate(self.activation, H)
                T = (T.reshape(-1, n, nt) * slope[:, :, None]).reshape(-1, n * nt)
        dz = np.broadcast_to(self.state_term, (n, self.nz, self.nx)).copy()
        dz[:, :, self.tangent_states] += T.reshape(self.nz, n, nt).transpose(1, 0, 2)
        return H.T + X @ self.state_term.T, dz
