"""The re-lifted prediction where the C kernel of :mod:`koopoc.mpc.kernel` is not built (no C
compiler, or ``KOOPOC_COMPILE=0``): the same computation, the same numbers to rounding
(tests/test_relifted_speed.py).

The network, in numpy (:class:`NumpyKernel`). A rollout is sequential, each state the network of
the one before, so it runs one state at a time, and on the cart-pole's 240-unit layers numpy's
cost a call (about a microsecond) is most of a step. A step is a dozen calls on buffers allocated
once, written out as one Python function for the network's layers: the standardisation, the
biases, the state's term and C B are folded into the layers' products (each layer's input
carries a trailing 1, the last one the state too), ELU is ``max(h, expm1(min(h, 0)))`` (three
calls, the same values), and each step writes its next state where the next step reads it. The
Jacobians along a plan are one batch, each layer one product over every step and tangent, on one
BLAS thread (OpenBLAS threads a product that size, and on a loaded machine its threads' waits
made a step of the former fallback 113-230 ms where it took 11-15 ms on one thread); along one
of the last ``RECORDS`` rollouts, which is where the sequence of QPs linearises, that rollout's
activations and outputs are reused and only the tangents pushed through (half the batch's time).

The sequence of QPs' small algebra runs in CasADi then (:mod:`koopoc.mpc.casadi_algebra`).

On the shipped cart-pole controller's swing-up the fallback's median step is 1.8 times the
kernel's in the same run (6.1-6.4 ms against 3.4-3.6 ms at load 1.7; the former fallback's 3.3
times with one BLAS thread); its rollouts are two fifths of it and 3.7 times the kernel's, at
numpy's floor of a call an operation. Figures: ``benchmarks/relifted_fallback.py [--parts]``,
``benchmarks/cartpole_relifted.py --path compiled numpy``.
"""
from __future__ import annotations

import math

import numpy as np

from ..blas import one_blas_thread
from ..koopman.network import ReadOutLift
from .base import exact_shape


def _apply_blocks(layer, source: np.ndarray, out: np.ndarray) -> None:
    """out = W h + b for a layer of unequal dense blocks (a ``ReadOutLift`` layer)."""
    out[:] = layer.apply(source[:, None])[:, 0] + layer.b


def _nan_max(a: float, b: float) -> float:
    """max(a, b), NaN where either is (``numpy.maximum``'s)."""
    return a if a != a or a >= b else b


def _nan_min(a: float, b: float) -> float:
    """min(a, b), NaN where either is (``numpy.minimum``'s)."""
    return a if a != a or a <= b else b


RECORDS = 4
"""Rollouts whose activations :class:`NumpyKernel` keeps for the Jacobians along them: a step's
warm start rolls out two plans and linearises about either, then each QP about its line
search's last trial."""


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
        # integers, checked: they are written into the step's generated source below
        self._enc, self._ang = [int(i) for i in net.encoder_states], [int(i) for i in net.angles]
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
        self._hidden_widths = hidden
        self._t, self._zeros = [np.empty(w) for w in hidden], [np.zeros(w) for w in hidden]
        self._layers = []       # (kind, weights, bias or None): what a step computes
        self._tangent_weights = []      # what the Jacobians' tangents go through: no bias, no state term
        for i, layer in enumerate(layers):
            n_in = len(self._g) - 1 - (nx if n_layers == 1 else 0) if i == 0 else hidden[i - 1]
            if i == n_layers - 1:
                W = first if i == 0 else layer.W
                bias = first_bias if i == 0 else layer.b
                self._layers.append(("dense", np.hstack([W, readout.state_term, (bias + cb_rows)[:, None]]), None))
                self._tangent_weights.append(np.ascontiguousarray(W[:, :n_in]))
            elif i == 0:
                self._layers.append(("dense", np.hstack([first, first_bias[:, None]]), None))
                self._tangent_weights.append(first)
            elif layer.stacked is not None:
                nb, r, c = layer.stacked.shape
                self._layers.append(("stacked", layer.stacked, layer.b.reshape(nb, r, 1)))
                self._tangent_weights.append(layer.stacked)
            elif layer.dense:
                self._layers.append(("dense", np.hstack([layer.W, layer.b[:, None]]), None))
                self._tangent_weights.append(layer.W)
            else:
                self._layers.append(("blocks", layer, None))
                self._tangent_weights.append(layer)
        self._n_enc, self._n_ang = n_enc, n_ang
        self._batches, self._columns = {}, {}
        self._records, self._next_record = {}, 0
        self._g_state = self._g[len(self._g) - 1 - nx:-1] if n_layers == 1 else None
        self._step = self._step_function()

    def __deepcopy__(self, memo):
        # built anew: a record's buffers are views into one another (a layer's output is the next
        # one's input), which an attribute-by-attribute copy would cut apart
        import copy

        return NumpyKernel(copy.deepcopy(self.readout, memo), self.CB.copy())

    def _record(self, N: int) -> "_Record":
        """The next of ``RECORDS`` rollouts' buffers (oldest first) for N steps."""
        slot = self._next_record
        self._next_record = (slot + 1) % RECORDS
        if (slot, N) not in self._records:
            self._records[(slot, N)] = _Record(self, N)
        record = self._records[(slot, N)]
        record.done = False
        return record

    def _step_function(self):
        """One step, z (nz,) for the state x (nx,), C B folded into the input rows, as a Python
        function ``step(x, views)`` of the state and a :class:`_Record` step's buffers (the
        features, the state's place among them or None, each activation's scratch, then each
        layer's input, output and activation, flattened), its calls written out for this
        network's layers: a loop over the layers that chose each call was a sixth of the step."""
        ne, na, last = self._n_enc, self._n_ang, len(self._layers) - 1
        # only what the step reads is bound here (weights, biases, zeros, functions); what it writes
        # (the features g, the scratch t_i and the step's own buffers) comes in ``views``
        names = {"sin": math.sin, "cos": math.cos, "nan": math.nan,
                 "minimum": np.minimum, "maximum": np.maximum, "expm1": np.expm1, "tanh": np.tanh,
                 "matmul": np.matmul, "add": np.add, "apply_blocks": _apply_blocks}

        def bound(value, name: str) -> str:
            names[name] = value
            return name
        lines = ["def step(x, views):", "    " + ", ".join(["g", "g_state"] + [f"t{i}" for i in range(last)] +
                                                       [f"s{i}, o{i}, h{i}" for i in range(last + 1)]) + " = views"]
        lines += [f"    g[{p}] = x[{i}]" for p, i in enumerate(self._enc)]
        for p, i in enumerate(self._ang):   # an overflowed state: the prediction goes on non-finite, as numpy's
            lines += [f"    a = float(x[{i}])", "    try:", f"        g[{ne + p}], g[{ne + na + p}] = sin(a), cos(a)",
                      "    except ValueError:", f"        g[{ne + p}] = g[{ne + na + p}] = nan"]
        if self._g_state is not None:
            lines.append("    g_state[:] = x")
        for i, (kind, W, b) in enumerate(self._layers):
            w = bound(W, f"W{i}")
            if kind == "dense":     # the method: np.dot's dispatch is a third of the call
                lines.append(f"    {w}.dot(s{i}, o{i})")
            elif kind == "stacked":
                lines += [f"    matmul({w}, s{i}, out=o{i})", f"    add(o{i}, {bound(b, f'b{i}')}, out=o{i})"]
            else:
                lines.append(f"    apply_blocks({w}, s{i}, o{i})")
            if i == last:
                continue
            # against zeros, not the scalar 0: a third less a call; for ELU, expm1(h) >= h, so the
            # max is h for h > 0 and expm1(h) below
            t, zeros = f"t{i}", bound(self._zeros[i], f"zeros{i}")
            lines += {"elu": [f"    minimum(h{i}, {zeros}, out={t})", f"    expm1({t}, out={t})",
                              f"    maximum(h{i}, {t}, out=h{i})"],
                      "relu": [f"    maximum(h{i}, {zeros}, out=h{i})"],
                      "tanh": [f"    tanh(h{i}, out=h{i})"]}[self.activation]
        exec("\n".join(lines), names)      # the source is built above from the layers' kinds alone
        return names["step"]

    def rollout(self, x0, U) -> np.ndarray:
        """X (N + 1, nx): x0 and the states along U.

        Parameters
        ----------
        x0 : ndarray, shape (nx,)
        U : ndarray, shape (N, nu)
        """
        N = len(U)
        x0, U = exact_shape(x0, "x0", (self.nx,)), exact_shape(U, "U", (N, self.nu))
        weights = np.hstack([np.ones((N, 1)), U])       # x+ = [1, u] (z_0; z_1 + C B e_1; ...)
        record = self._record(N)
        record.states[0] = x0
        step = self._step
        for t, (x, views, z, x_next) in enumerate(record.steps):
            step(x, views)
            weights[t].dot(z, x_next)
        record.done = True
        return record.states.copy()

    def tracked(self, x0, U, gains, targets, u_min, u_max, du_max, u_prev) -> tuple[np.ndarray, np.ndarray]:
        """:func:`koopoc.mpc.prediction.tracked_rollout` on this network: (inputs applied, states).

        Parameters
        ----------
        x0 : ndarray, shape (nx,)
        U : ndarray, shape (N, nu)
            The plan tracked.
        gains : ndarray, shape (N, nu, nx)
        targets : ndarray, shape (N, nx) or longer
            The states the gains track (the first N rows read).
        u_min, u_max : ndarray, shape (nu,)
        du_max : ndarray, shape (nu,), or None
            The rate limit from ``u_prev``, or none.
        u_prev : ndarray, shape (nu,)
        """
        n, nx, nu = len(U), self.nx, self.nu
        x0, U = exact_shape(x0, "x0", (nx,)), exact_shape(U, "U", (n, nu))
        gains = exact_shape(gains, "gains", (n, nu, nx))
        targets = exact_shape(np.asarray(targets)[:n], "targets", (n, nx))
        u_min, u_max, u_last = (exact_shape(v, name, (nu,)) for name, v in (("u_min", u_min), ("u_max", u_max),
                                                                          ("u_prev", u_prev)))
        du = None if du_max is None else exact_shape(du_max, "du_max", (nu,))
        weights = np.ones((n, nu + 1))
        tracked = weights[:, 1:]
        record = self._record(n)
        X = record.states
        X[0] = x0
        if nu == 1:     # in Python floats: a third of a step's numpy calls
            self._tracked_one_input(weights, U[:, 0].tolist(), gains[:, 0], targets, float(u_min[0]),
                                    float(u_max[0]), None if du is None else float(du[0]), float(u_last[0]),
                                    record.steps)
            record.done = True
            return tracked.copy(), X.copy()
        step = self._step
        for t, (x, views, z, x_next) in enumerate(record.steps):
            u = tracked[t]
            gains[t].dot(x - targets[t], u)
            u += U[t]
            if du is None:      # np.clip's order: the lower bound first, NaN kept
                np.minimum(np.maximum(u, u_min, out=u), u_max, out=u)
            else:
                np.minimum(np.maximum(u, np.maximum(u_min, u_last - du), out=u),
                           np.minimum(u_max, u_last + du), out=u)
            u_last = u
            step(x, views)
            weights[t].dot(z, x_next)
        record.done = True
        return tracked.copy(), X.copy()

    def _tracked_one_input(self, weights, U, gains, targets, u_min, u_max, du, u_last, steps) -> None:
        """:meth:`tracked` for one input, the clipping in floats as numpy's (NaN propagated)."""
        step = self._step
        for t, (x, views, z, x_next) in enumerate(steps):
            lo, hi = u_min, u_max
            if du is not None:
                lo, hi = _nan_max(lo, u_last - du), _nan_min(hi, u_last + du)
            u = _nan_min(_nan_max(U[t] + float(gains[t].dot(x - targets[t])), lo), hi)
            weights[t, 1] = u_last = u
            step(x, views)
            weights[t].dot(z, x_next)

    def _batch(self, N: int) -> dict:
        """The Jacobians' arrays for plans of N steps. Each layer's input G (width + 1, m), m =
        N (1 + nt): its first N columns the steps' values, then N for each state the encoder sees
        (its tangents; in blocks of N, so that scaling them by the activation's slope runs along
        rows), its last row 1 on the values and 0 on the tangents (the bias in the product). The
        encoder states' tangents are constant, set here."""
        if N not in self._batches:
            readout, nt = self.readout, len(self.readout.tangent_states)
            m = N * (1 + nt)
            widths = [len(self._g) - (self.nx if len(self._layers) == 1 else 0)] + \
                [w + 1 for w in self._hidden_widths]
            G = [np.zeros((w, m)) for w in widths]
            for g in G:
                g[-1, :N] = 1.0
            tangents = G[0][:, N:].reshape(-1, nt, N)
            for p, i in enumerate(self._enc):
                tangents[p, readout.tangent_states.index(i)] = 1.0
            self._batches[N] = {"G": G, "Z": np.empty((readout.nz, m)),
                                "slope": [np.empty((w, N)) for w in self._hidden_widths]}
        return self._batches[N]

    def _angle_tangents(self, X: np.ndarray, G0: np.ndarray, N: int) -> None:
        """The encoder's input at the N states X into G0's value columns, and the tangents of
        its sin and cos features (the encoder states' are constant)."""
        ne, na, nt = self._n_enc, self._n_ang, len(self.readout.tangent_states)
        G0[:ne, :N] = X[:, self._enc].T
        angles = X[:, self._ang].T
        G0[ne:ne + na, :N], G0[ne + na:ne + 2 * na, :N] = np.sin(angles), np.cos(angles)
        tangents = G0[:, N:].reshape(-1, nt, N)
        for p, i in enumerate(self._ang):
            q = self.readout.tangent_states.index(i)
            tangents[ne + p, q], tangents[ne + na + p, q] = G0[ne + na + p, :N], -G0[ne + p, :N]

    def jacobians(self, X, U) -> tuple[np.ndarray, np.ndarray]:
        """A (N, nx, nx) and B (N, nx, nu) at the first N rows of X, with U: forward through the
        layers, every step's value and tangents in one product a layer. Where X is one of the
        last ``RECORDS`` rollouts (the SQP linearises about the plan it just rolled out), its
        values and activations are that rollout's, and only the tangents are pushed.

        Parameters
        ----------
        X : ndarray, shape (N + 1, nx) or (N, nx)
            The states.
        U : ndarray, shape (N, nu)
            The inputs.
        """
        N, nx, nu = len(U), self.nx, self.nu
        X, U = exact_shape(np.asarray(X)[:N], "X", (N, nx)), exact_shape(U, "U", (N, nu))
        readout, nt = self.readout, len(self.readout.tangent_states)
        record = next((r for r in self._records.values() if r.N == N and r.done
                       and np.array_equal(r.states[:N], X)), None)
        with one_blas_thread():
            Z, values = self._tangents_along(record, X, N) if record is not None else self._full_batch(X, N)
        # x+ = sum_i w_i z_i, w = [1, u], the input rows z_i holding C B e_i (the folded bias)
        w = np.hstack([np.ones((N, 1)), U])
        A = np.einsum("ti,irc->trc", w, readout.state_term.reshape(nu + 1, nx, nx))
        A[:, :, readout.tangent_states] += np.einsum("ti,irqt->trq", w, Z.reshape(nu + 1, nx, nt, N))
        return A, values.reshape(nu + 1, nx, N)[1:].transpose(2, 1, 0).copy()

    def _full_batch(self, X: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
        """(the tangents of z (nz, nt N), z (nz, N)) at the states X, values and tangents together."""
        batch = self._batch(N)
        G, Z = batch["G"], batch["Z"]
        self._angle_tangents(X, G[0], N)
        nt, last = len(self.readout.tangent_states), len(self._layers) - 1
        for i, (kind, W, b) in enumerate(self._layers):
            out, source = (Z if i == last else G[i + 1][:-1]), G[i]
            if kind == "dense":
                np.dot(self._dense_columns(i, source.shape[0]), source, out=out)
            elif kind == "stacked":
                nb, r, c = W.shape
                np.matmul(W, source[:-1].reshape(nb, c, -1), out=out.reshape(nb, r, -1))
                out[:, :N] += b.reshape(-1, 1)
            else:
                out[:] = W.apply(source[:-1]) + np.outer(W.b, source[-1])
            if i < last:
                slope = batch["slope"][i]
                self._activate_with_slope(out[:, :N], slope)
                out[:, N:].reshape(-1, nt, N)[...] *= slope[:, None, :]
        return Z[:, N:], Z[:, :N] + self.readout.state_term @ X.T

    def _tangents_along(self, record: "_Record", X: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_full_batch` for a recorded rollout: its z and activations, the tangents alone."""
        batch = self._batch(N)
        G0 = batch["G"][0]
        self._angle_tangents(X, G0, N)
        nt, last = len(self.readout.tangent_states), len(self._layers) - 1
        T = G0[:-1, N:]
        for i, (kind, W) in enumerate(zip((k for k, _, _ in self._layers), self._tangent_weights)):
            if kind == "dense":
                T = W @ T
            elif kind == "stacked":
                nb, r, c = W.shape
                T = np.matmul(W, T.reshape(nb, c, -1)).reshape(nb * r, -1)
            else:
                T = W.apply(T)
            if i < last:
                T.reshape(-1, nt, N)[...] *= self._slope(record.hidden[i][:N, :self._hidden_widths[i]].T)[:, None, :]
        return T, record.Z[:N].T

    def _slope(self, a: np.ndarray) -> np.ndarray:
        """The activation's derivative from its values a: exp(h) = ELU(h) + 1 where h <= 0 (the
        batch's own slope), 1 above; h > 0 where ReLU(h) > 0; 1 - tanh(h)^2."""
        if self.activation == "elu":
            return np.minimum(a + 1.0, 1.0)
        if self.activation == "relu":
            return (a > 0).astype(float)
        return 1.0 - a * a

    def _dense_columns(self, i: int, n_in: int) -> np.ndarray:
        """Layer i's folded weights for the batch's input [h, 1]: without the state's columns of
        the last layer's (its input [h, x, 1] in a rollout), which the batch adds outside."""
        if i not in self._columns:
            W = self._layers[i][1]
            self._columns[i] = W if W.shape[1] == n_in else \
                np.ascontiguousarray(np.hstack([W[:, :n_in - 1], W[:, -1:]]))
        return self._columns[i]

    def _activate_with_slope(self, h: np.ndarray, slope: np.ndarray) -> None:
        """activation(h) in place (``slope`` its scratch), then its derivative at h into slope
        (:meth:`_slope`, from the activation's values)."""
        if self.activation == "elu":    # max(h, expm1(min(h, 0))), as a step computes it
            np.minimum(h, 0.0, out=slope)
            np.expm1(slope, out=slope)
            np.maximum(h, slope, out=h)
        elif self.activation == "relu":
            np.maximum(h, 0.0, out=h)
        else:
            np.tanh(h, out=h)
        slope[...] = self._slope(h)


class _Record:
    """One rollout's buffers for N steps, kept for the Jacobians along it: each hidden layer's
    activations (N, width + 1), the last with the state too (its input [h, x, 1], N + 1 rows:
    each step's advance writes the next state where the next step reads it), z (N, nz), the
    states ``states`` (N + 1, nx; a view of the last layer's inputs), ``done`` once the rollout
    is, and each step's ``(its state, the buffers it writes (the kernel's features and scratch,
    then input, output and activation or None of every layer) in one tuple, z as (1 + nu, nx),
    the next state)``."""

    def __init__(self, kernel: NumpyKernel, N: int):
        nx, widths = kernel.nx, kernel._hidden_widths
        self.N, self.done = N, False
        self.hidden = [np.empty((N, w + 1)) for w in widths[:-1]] + ([np.empty((N + 1, widths[-1] + nx + 1))]
                                                                    if widths else [])
        for h in self.hidden:
            h[:, -1] = 1.0
        # without a hidden layer the state is part of the first layer's input, shared by the steps
        self.states = self.hidden[-1][:, widths[-1]:-1] if widths else np.empty((N + 1, nx))
        self.Z = np.empty((N, kernel.readout.nz))
        self.steps = []
        g = kernel._g
        for t in range(N):
            views = [g, kernel._g_state, *kernel._t]
            for i, (kind, W, _) in enumerate(kernel._layers):
                last = i == len(kernel._layers) - 1
                source = g if i == 0 else self.hidden[i - 1][t]
                out = self.Z[t] if last else self.hidden[i][t, :widths[i]]
                if kind == "stacked":
                    nb, r, c = W.shape
                    source, out = source[:widths[i - 1]].reshape(nb, c, 1), out.reshape(nb, r, 1)
                elif kind == "blocks":
                    source = source[:widths[i - 1]]
                views += [source, out, None if last else self.hidden[i][t, :widths[i]]]
            self.steps.append((self.states[t], tuple(views), self.Z[t].reshape(kernel.nu + 1, nx),
                               self.states[t + 1]))
