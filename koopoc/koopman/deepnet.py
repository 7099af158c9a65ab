"""The torch network of a Deep Koopman model: features -> encoder -> y, y+ = A y + B u, C or decoder.

:class:`KoopmanNet` holds the parameters and computes the lift, the step and the matrices; the model
around it (:class:`~koopoc.DeepKoopman`) owns the settings and the data's scaling, the trainer
(:mod:`koopoc.koopman.train`) and the refit (:mod:`koopoc.koopman.refit`) change its parameters.
Importing this module imports torch.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU, "tanh": nn.Tanh}


def _mlp(sizes, activation: str) -> nn.Sequential:
    """Linear layers between ``sizes`` with ``activation`` after all but the last (a linear output)."""
    layers = [nn.Linear(n_in, n_out) for n_in, n_out in zip(sizes[:-1], sizes[1:])]
    between = [[layer, ACTIVATIONS[activation]()] for layer in layers[:-1]]
    return nn.Sequential(*[m for pair in between for m in pair], layers[-1])


def inverse_tanh(v):
    """arctanh of ``v`` clipped just inside (-1, 1): the parameter of a value bounded by tanh
    (starting values, and a refit written back into the bounded form)."""
    return np.arctanh(np.clip(v, -1 + 1e-6, 1 - 1e-6))


def logit(v):
    """The inverse of the sigmoid, of ``v`` clipped just inside (0, 1)."""
    return np.log(np.clip(v, 1e-6, 1 - 1e-6)) - np.log1p(-np.clip(v, 1e-6, 1 - 1e-6))


class KoopmanNet(nn.Module):
    """The torch module: features -> encoder -> y, y+ = A y + B (u / u_std), decoder or C.

    Buffers ``x_mean``, ``x_std``, ``u_std`` hold the scaling (see DeepKoopman's Notes).
    """

    def __init__(self, nx, nu, angles, num_real, num_complex_pairs, widths, activation,
                 include_state, stable, rho_max, input_form="linear", encoder_states=None):
        super().__init__()
        self.nx, self.nu, self.angles = nx, nu, tuple(angles)
        # the states the encoder sees standardised (all by default; see DeepKoopman's ignorable)
        self.encoder_states = tuple(range(nx)) if encoder_states is None else tuple(encoder_states)
        self.num_real, self.num_complex_pairs = num_real, num_complex_pairs
        self.include_state, self.stable, self.rho_max = include_state, stable, rho_max
        self.m = num_real + 2 * num_complex_pairs
        self.k = self.m + (nx if include_state else 0)
        for name, n in (("x_mean", nx), ("x_std", nx), ("u_std", nu)):
            self.register_buffer(name, torch.zeros(n) if name == "x_mean" else torch.ones(n))
        n_features = len(self.encoder_states) + 2 * len(self.angles)
        self.encoder = _mlp([n_features, *widths, self.m], activation)
        # A state-inclusive lift reads x out exactly through C; a decoder network would only make
        # the model's prediction differ from what the MPC's linear read-out sees.
        self.decoder = None if include_state else _mlp([self.m, *reversed(widths), nx], activation)
        # Eigenvalue parameters; under stable=True they pass through bounded maps, under "auto"
        # they are the eigenvalues themselves, clipped (see `eigen_parts` and `project_`).
        bounded = stable in (True, "auto")
        lam = np.linspace(0.8, 0.99, num_real) * (rho_max if bounded else 1.0)
        mu = np.linspace(0.9, 0.99, num_complex_pairs) * (rho_max if bounded else 1.0)
        omega = np.linspace(0.05, 0.5, num_complex_pairs)
        self.real_param = nn.Parameter(torch.tensor(inverse_tanh(lam / rho_max) if stable is True else lam))
        self.radius_param = nn.Parameter(torch.tensor(logit(mu / rho_max) if stable is True else mu))
        self.angle_param = nn.Parameter(torch.tensor(omega))
        if include_state:
            self.state_param = nn.Parameter(torch.full((nx,), float(inverse_tanh(0.99))) if stable is True else torch.eye(nx))
            self.A_xz = nn.Parameter(torch.zeros(nx, self.m))
        # The states the encoder does not see (ignorable ones, periodic angles) enter y+ only as
        # x_i+ = x_i + ...: their columns of A are identity columns and of N_i zero, so shifting
        # them (by anything, or by 2 pi) shifts the prediction alike. 1 marks a free column of y.
        free = torch.ones(self.k)
        free[[i for i in range(nx) if i not in self.encoder_states] if include_state else []] = 0.0
        self.register_buffer("free_columns", free, persistent=False)
        self.B = nn.Parameter((torch.rand(self.k, nu) * 2 - 1) * 0.1)
        # bilinear: full N_i, starting at zero (the linear model), so training adds what the data asks for
        self.N = nn.Parameter(torch.zeros(nu, self.k, self.k)) if input_form == "bilinear" else None
        self.register_parameter("A_dense", None)  # set by a dense least-squares refit; replaces the structured A
        self.register_buffer("C_readout", None)  # least-squares read-out x = C y of a phi-only lift, on request
        self.float()

    # -- dynamics -----------------------------------------------------------------------------
    def read(self, name: str, dtype=None):
        """The parameter or buffer ``name`` (None where unset) as it is, or, with ``dtype``, cast
        to ``dtype`` on the CPU: the matrices below are computed from such casts, so that
        float64 values of a float32 network are read without copying the module."""
        t = getattr(self, name)
        return t if dtype is None or t is None else t.to("cpu", dtype)

    def eigen_parts(self, dtype=None):
        """(real eigenvalues, complex radii mu, complex angles omega) as tensors (``dtype``: see
        :meth:`read`)."""
        real, radius, angle = (self.read(n, dtype) for n in ("real_param", "radius_param", "angle_param"))
        if self.stable is True:
            return self.rho_max * torch.tanh(real), self.rho_max * torch.sigmoid(radius), angle
        if self.stable == "auto":
            # clipped rather than squashed: a limit cycle's modes sit at modulus 1, where tanh and
            # the sigmoid pass a thousandth of the gradient at 0.999 (`project_` keeps the
            # parameters inside, so the clip passes the gradient)
            rho = self.rho_max
            return real.clamp(-rho, rho), radius.clamp(-rho, rho), angle
        return real, radius, angle

    @torch.no_grad()
    def project_(self) -> None:
        """Under ``stable="auto"``, move the parameters into the bounds the forward pass applies
        (eigenvalues clipped to rho_max, A_xx's or a dense A's free block scaled to spectral radius
        rho_max), so that the bounded values are the parameters themselves and their
        gradients pass: projected gradient descent, called after each optimiser step."""
        if self.stable != "auto":
            return
        rho = self.rho_max
        self.real_param.clamp_(-rho, rho)
        self.radius_param.clamp_(-rho, rho)
        if self.include_state:
            self.state_param.copy_(self._bounded(self.state_param, self.free_columns[:self.nx], keep=True))
        if self.A_dense is not None:
            self.A_dense.copy_(self._bounded(self.A_dense, self.free_columns.to(self.A_dense.dtype), keep=True))

    def K(self, dtype=None) -> torch.Tensor:
        """The block-diagonal K(lambda) (m, m): real blocks lambda_i, then mu [[cos, sin], [-sin, cos]]."""
        lam, mu, om = self.eigen_parts(dtype)
        K = torch.zeros(self.m, self.m, dtype=lam.dtype, device=lam.device)
        r = self.num_real
        idx = torch.arange(r, device=lam.device)
        K[idx, idx] = lam
        i = r + 2 * torch.arange(self.num_complex_pairs, device=lam.device)
        c, s = mu * torch.cos(om), mu * torch.sin(om)
        K[i, i], K[i, i + 1], K[i + 1, i], K[i + 1, i + 1] = c, s, -s, c
        return K

    def A_xx(self, dtype=None) -> torch.Tensor:
        """The state rows' block of A on the state (nx, nx)."""
        state = self.read("state_param", dtype)
        if self.stable is True:
            return torch.diag(self.rho_max * torch.tanh(state))
        free = self.read("free_columns", dtype)[:self.nx]
        if self.stable == "auto":
            return self._bounded(state, free)
        return state * free + torch.eye(self.nx, dtype=free.dtype, device=free.device) * (1 - free)

    def _bounded(self, M, free, keep: bool = False) -> torch.Tensor:
        """M with its free columns (``free`` 1) scaled so that the free block M[f, f] has spectral
        radius at most rho_max, and the other columns identity columns (the integrators).

        The identity columns make the matrix block-triangular after a permutation, so its
        eigenvalues are 1 (once per integrator) and those of the free block: scaling the free
        columns bounds exactly the eigenvalues that are learned. The factor is computed without
        gradient (a projection in the forward pass): eigenvalue derivatives are undefined where
        eigenvalues repeat, as at the identity A_xx starts from. ``keep``: the fixed columns keep
        M's values instead of becoming identity columns (for writing the parameter back).
        """
        f = torch.nonzero(free).flatten()
        scale = torch.ones((), dtype=M.dtype, device=M.device)
        if len(f):
            with torch.no_grad():
                rho = torch.linalg.eigvals(M.detach()[f][:, f].double().cpu()).abs().max().item()
            if rho > self.rho_max:
                scale = scale * (self.rho_max / rho)
        fixed = M if keep else torch.eye(len(free), dtype=M.dtype, device=M.device)
        return M * free * scale + fixed * (1 - free)

    def N_masked(self, dtype=None) -> torch.Tensor | None:
        """The bilinear N_i with the columns of unseen states zero (see ``free_columns``)."""
        N = self.read("N", dtype)
        return None if N is None else N * self.read("free_columns", dtype)

    def A(self, dtype=None) -> torch.Tensor:
        """The lifted dynamics (k, k): K, or [[A_xx, A_xz], [0, K]] for a state-inclusive lift
        (``dtype``: see :meth:`read`)."""
        dense = self.read("A_dense", dtype)
        if dense is not None:    # trained further after a dense refit, it keeps the unseen columns
            free = self.read("free_columns", dtype).to(dense.dtype)
            if self.stable == "auto":      # fit's own refit, kept within the bound, trained further
                return self._bounded(dense, free)
            return dense * free + torch.diag(1 - free)
        if not self.include_state:
            return self.K(dtype)
        A_xz = self.read("A_xz", dtype)
        zeros = torch.zeros(self.m, self.nx, dtype=A_xz.dtype, device=A_xz.device)
        return torch.cat([torch.cat([self.A_xx(dtype), A_xz], 1), torch.cat([zeros, self.K(dtype)], 1)], 0)

    def step(self, y, u, A=None):
        """y+ = A y + B (u / u_std) (+ sum_i (u_i / u_std_i) N_i y) for batches y (n, k), u (n, nu)
        in physical units."""
        A = self.A() if A is None else A
        v = u / self.u_std
        out = y @ A.T + v @ self.B.T
        if self.N is not None:
            out = out + torch.einsum("ni,ikl,nl->nk", v, self.N_masked(), y)
        return out

    # -- lift and read-out --------------------------------------------------------------------
    def standardise(self, x):
        return (x - self.x_mean) / self.x_std

    def features(self, x):
        """Encoder input: the standardised encoder states, then sin and cos of the (physical)
        angle states."""
        parts = [self.standardise(x)[..., list(self.encoder_states)]]
        if self.angles:
            a = x[..., list(self.angles)]
            parts += [torch.sin(a), torch.cos(a)]
        return torch.cat(parts, -1)

    def encode(self, x):
        """y = [x / x_std; phi(x)] (state-inclusive) or y = phi(x)."""
        phi = self.encoder(self.features(x))
        # The state rows are x / x_std, not centred: x = C y must stay linear (no offset).
        return torch.cat([x / self.x_std, phi], -1) if self.include_state else phi

    def decode_standardised(self, y):
        """The standardised state (x - x_mean) / x_std read out of y (the losses compare these)."""
        if self.include_state:
            return y[..., :self.nx] - self.x_mean / self.x_std
        return self.decoder(y)

    def decode(self, y):
        return self.x_mean + self.x_std * self.decode_standardised(y)

    def weight_penalty(self):
        """||W||^2: the sum of squared weight matrices (not biases) of encoder and decoder."""
        mods = list(self.encoder) + (list(self.decoder) if self.decoder is not None else [])
        return sum((m.weight ** 2).sum() for m in mods if isinstance(m, nn.Linear))

    def set_scaling(self, x_mean, x_std, u_std):
        for name, v in (("x_mean", x_mean), ("x_std", x_std), ("u_std", u_std)):
            getattr(self, name).copy_(torch.tensor(np.array(v, dtype=float), dtype=getattr(self, name).dtype))
