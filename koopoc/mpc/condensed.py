"""The condensed QP of a linear lifted model, computed with numpy.

Why. :class:`koopoc.KoopmanMPC` used to write its problem with ``casadi.Opti`` and let CasADi
differentiate the graph (y_{k+1} = A y_k + B u_k, N times) for the Hessian, the constraint matrix
and the parameter maps. That graph grows with N and its derivatives superlinearly: on the Dubins
model (34 lifted states, 2 inputs) the build took 1.2 s at N = 40, 8.7 s at 80 and about 60 s at
200. Here the same matrices come from the model's matrices directly, in blocks:

    M_m = O A^m B (the output of an input m steps earlier),  y_k = A^k y_0 + sum_{j<k} A^(k-1-j) B u_j

and the tracking Hessian's blocks H_ij = sum_{k > max(i, j)} M_(k-1-i)' W_k M_(k-1-j) are prefix
sums along its diagonals, so the work is O(N^2) small blocks (plus N products of k x k matrices),
which is the size of the condensed QP itself. CasADi then only sees constant matrices.

What is computed is the QP the ``Opti`` formulation of :class:`koopoc.mpc.engines.OptiProblem` gives, row
for row (tests/test_condensed_qp.py compares the two):

    min_z 1/2 z' H z + g' z   s.t.  lbg <= G z + o <= ubg,   [g; o] = J p + c

with z = [the input blocks, column by column (u of block 0, block 1, ...); the slacks, per step
(slack j of step k at j + n_constrained k) or one per bound]; p = [y_0; vec(ref) (nx, N+1);
vec(ref_lifted) (k, N+1); vec(u_ref) (nu, N); u_prev; offset], and the constraint rows in the order
Opti keeps them: at each step k the rate rows (when ``du_max`` is given and the input moves at k),
then the state rows of each constrained state (hard: x_min <= x <= x_max; soft: x - s - x_max <= 0,
then x_min - x - s <= 0, each where the bound is finite); then -s <= 0 for every slack; then the
input bounds, input by input, block by block.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class CondensedQP:
    """The constant matrices of a condensed QP and its affine maps of the parameters.

    Parameters
    ----------
    H : scipy.sparse.csc_matrix, shape (n_z, n_z)
        The Hessian (of 1/2 z' H z).
    G : scipy.sparse.csc_matrix, shape (n_g, n_z)
        The constraint matrix.
    J : scipy.sparse.csc_matrix, shape (n_z + n_g, n_p)
        The gradient (first n_z rows) and the constraint offset (the rest), linear part.
    c : ndarray, shape (n_z + n_g,)
        Their constant part.
    lbg, ubg : ndarray, shape (n_g,)
        Constraint bounds on G z + offset (-inf / inf where unbounded).
    """

    H: sp.csc_matrix
    G: sp.csc_matrix
    J: sp.csc_matrix
    c: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray


def to_dm(M) -> ca.DM:
    """A scipy sparse (or dense) matrix as a sparse CasADi DM without its numerical zeros (what
    ``casadi.sparsify`` makes of the symbolic build's matrices).

    Parameters
    ----------
    M : scipy.sparse matrix or array_like
        The matrix.

    Returns
    -------
    casadi.DM
    """
    M = sp.csc_matrix(M)
    M.eliminate_zeros()
    M.sort_indices()
    return ca.DM(ca.Sparsity(M.shape[0], M.shape[1], M.indptr.tolist(), M.indices.tolist()), M.data.tolist())


def _powers_times(A: np.ndarray, X: np.ndarray, n: int) -> np.ndarray:
    """[X, A X, A^2 X, ..., A^(n-1) X] stacked, shape (n,) + X.shape."""
    out = np.empty((n,) + X.shape)
    if n:
        out[0] = X
    for m in range(1, n):
        out[m] = A @ out[m - 1]
    return out


def _toeplitz_gram(M: np.ndarray, W: np.ndarray, W_terminal: np.ndarray) -> np.ndarray:
    """H4[i, :, j, :] = sum_{k = max(i, j) + 1}^{N} M_(k-1-i)' W_k M_(k-1-j), W_k = W before the
    last step, W_terminal at k = N; shape (N, nu, N, nu).

    On the diagonal j = i + d the sum runs over m = k-1-j = 0..L (L = N-1-j) of M_(m+d)' W_k M_m
    with the terminal weight at m = L only: a prefix sum of one sequence per diagonal, so the
    whole matrix is N^2 / 2 products of small blocks, not the (N no) x (N nu) matrix product."""
    N, _, nu = M.shape
    H4 = np.zeros((N, nu, N, nu))
    WM, WTM = np.einsum("op,mpn->mon", W, M), np.einsum("op,mpn->mon", W_terminal, M)
    for d in range(N):
        left = M[d:]                                       # M_(m+d), m = 0..N-1-d
        stage = np.einsum("mon,moq->mnq", left, WM[: N - d])
        last = np.einsum("mon,moq->mnq", left, WTM[: N - d])
        before = np.concatenate([np.zeros((1, nu, nu)), np.cumsum(stage, axis=0)[:-1]])   # m < L
        diagonal = (before + last)[::-1]                   # entry i: L = N-1-d-i
        i = np.arange(N - d)
        H4[i, :, i + d, :] = diagonal
        if d:
            H4[i + d, :, i, :] = diagonal.transpose(0, 2, 1)
    return H4


def _group_steps(X: np.ndarray, starts: np.ndarray, axis: int) -> np.ndarray:
    """X with its step axis (of length N) summed over the input blocks that begin at ``starts``:
    a blocked input enters every step of its block."""
    return X if len(starts) == X.shape[axis] else np.add.reduceat(X, starts, axis=axis)


def _stacked_powers(A: np.ndarray, X: np.ndarray, n: int) -> np.ndarray:
    """[X A, X A^2, ..., X A^n] stacked, shape (n,) + X.shape."""
    out = np.empty((n,) + X.shape)
    if n:
        out[0] = X @ A
    for m in range(1, n):
        out[m] = out[m - 1] @ A
    return out


def condense(A, B, C, N: int, block_of, *, nx: int, output, W, W_terminal, R, R_delta, u_min, u_max, du_max,
             constrained, x_min, x_max, soft: bool, per_step: bool, slack_weight: float,
             state_cost: bool) -> CondensedQP:
    """The condensed QP of tracking MPC on y+ = A y + B u (see the module's docstring).

    Parameters
    ----------
    A, B : ndarray
        The lifted model, (k, k) and (k, nu).
    C : ndarray or None
        Read-out x = C y, (nx, k); needed for state constraints.
    N : int
        Horizon.
    block_of : ndarray of int, shape (N,)
        The input block of each step (nondecreasing, from 0).
    nx : int
        State dimension.
    output : ndarray
        What the cost tracks: C for the state cost, the identity for the lifted one.
    W, W_terminal : ndarray
        Tracking weights of steps 1..N-1 and of step N.
    R : ndarray
        Input weight (on u - u_ref).
    R_delta : ndarray or None
        Input rate weight.
    u_min, u_max : ndarray, shape (nu,)
        Input bounds (+-inf: none).
    du_max : ndarray or None
        Input rate bounds.
    constrained : ndarray of int
        The states with a finite bound.
    x_min, x_max : ndarray, shape (nx,)
        State bounds.
    soft : bool
        State bounds with slacks.
    per_step : bool
        One slack per bound and step (else one per bound).
    slack_weight : float
        Weight of the slacks' quadratic and linear penalties.
    state_cost : bool
        The cost tracks ``ref`` with the output offset (else ``ref_lifted``, no offset).

    Returns
    -------
    CondensedQP
    """
    A, B, O = np.asarray(A, float), np.asarray(B, float), np.asarray(output, float)
    W, W_terminal, R = np.asarray(W, float), np.asarray(W_terminal, float), np.asarray(R, float)
    k, nu = B.shape
    no = O.shape[0]
    block_of = np.asarray(block_of)
    n_blocks = int(block_of[-1]) + 1
    moves = np.r_[True, block_of[1:] != block_of[:-1]]        # inside a block u holds: no rate term
    starts = np.flatnonzero(moves)
    constrained = np.asarray(constrained, dtype=int)
    nc = constrained.size
    n_slack_cols = (N if per_step else 1) if soft and nc else 0
    n_u, n_s = nu * n_blocks, nc * n_slack_cols
    n_z = n_u + n_s
    # parameter columns, in the order of the Opti parameters
    c_ref = k
    c_ref_lifted = c_ref + nx * (N + 1)
    c_u_ref = c_ref_lifted + k * (N + 1)
    c_u_prev = c_u_ref + nu * N
    c_offset = c_u_prev + nu
    n_p = c_offset + nx
    steps = np.arange(N)
    # U_t = z[nu block_of[t] + (0..nu-1)]: the blocks' inputs as the N steps' (N nu) x n_u
    spread = sp.csr_matrix((np.ones(N * nu), ((nu * steps[:, None] + np.arange(nu)).ravel(),
                                              (nu * block_of[:, None] + np.arange(nu)).ravel())), shape=(N * nu, n_u))

    AB = _powers_times(A, B, N)                                # A^m B, m = 0..N-1
    M = np.einsum("ok,mkn->mon", O, AB)                        # O A^m B

    # -- cost over the N steps' inputs, then summed into the blocks ------------------------------
    H4 = 2 * _toeplitz_gram(M, W, W_terminal)
    H4[steps, :, steps, :] += 2 * R
    if R_delta is not None:       # ||U_t - U_(t-1)||^2_R_delta where the input moves (U_(-1): u_prev)
        for t in starts:
            H4[t, :, t, :] += 2 * R_delta
            if t:
                H4[t - 1, :, t - 1, :] += 2 * R_delta
                H4[t, :, t - 1, :] -= 2 * R_delta
                H4[t - 1, :, t, :] -= 2 * R_delta
    H_u = _group_steps(_group_steps(H4, starts, 0), starts, 2).reshape(n_u, n_u)
    del H4

    # the tracking gradient at step j: sum_(t >= j) 2 M_(t-j)' W_(t+1) (O y_(t+1) + offset - target_(t+1))
    lag = steps[None, :] - steps[:, None]                      # [j, t]: t - j
    MW = 2 * np.einsum("mon,op->mnp", M, W)
    MW_terminal = 2 * np.einsum("mon,op->mnp", M, W_terminal)
    F = MW[np.clip(lag, 0, N - 1)]                             # (j, t, nu, no)
    F[:, -1] = MW_terminal[np.clip(lag[:, -1], 0, N - 1)]
    F[lag < 0] = 0.0
    # the y_0 part, sum_t F_jt O A^(t+1), by the adjoint recursion L_t = O'W_t O A^t + A' L_(t+1)
    OA = _stacked_powers(A, O, N)                              # O A^t, t = 1..N
    L = np.empty((N, k, k))
    L[N - 1] = O.T @ W_terminal @ OA[N - 1]
    for t in range(N - 2, -1, -1):
        L[t] = O.T @ W @ OA[t] + A.T @ L[t + 1]
    grad_y0 = 2 * np.einsum("kn,tkq->tnq", B, L).reshape(N * nu, k)
    grad_target = -F.transpose(0, 2, 1, 3).reshape(N * nu, N * no)
    grad_offset = F.sum(axis=1).reshape(N * nu, no) if state_cost else None
    del F
    grad_u_prev = np.zeros((N * nu, nu))
    if R_delta is not None:
        grad_u_prev[:nu] = -2 * R_delta
    zeros = lambda width: sp.csr_matrix((N * nu, width))
    target_at = c_ref if state_cost else c_ref_lifted
    J_steps = sp.hstack([sp.csr_matrix(grad_y0), zeros(target_at + no - k), sp.csr_matrix(grad_target),
                         zeros(c_u_ref - target_at - no * (N + 1)), sp.kron(sp.identity(N), -2 * R, format="csr"),
                         sp.csr_matrix(grad_u_prev),
                         sp.csr_matrix(grad_offset) if state_cost else zeros(nx)], format="csr")
    J_grad = sp.vstack([spread.T @ J_steps, sp.csr_matrix((n_s, n_p))], format="csr")
    H = sp.block_diag([sp.csc_matrix(H_u), 2 * slack_weight * sp.identity(n_s, format="csc")], format="csc")
    c_grad = np.r_[np.zeros(n_u), slack_weight * np.ones(n_s)]

    # -- constraints: the rows of each step (rates, then states), then the slacks', the inputs' ----
    # each row: its input part (dense, n_u), slack column (or -1), y_0 part sign (0: none),
    # u_prev part (rate rows of step 0), offset column (or -1), constant, bounds; sorted at the end
    G_u, slack_col, y0_of, sign, u_prev_of, offset_col, const, lo, hi, key = ([] for _ in range(10))
    CA = np.zeros((0, k))
    if du_max is not None:
        spread_d = spread.toarray().reshape(N, nu, n_u)
        for t in starts:
            G_u.append(spread_d[t] - (spread_d[t - 1] if t else 0.0))
            slack_col.append(np.full(nu, -1))
            y0_of.append(np.full(nu, -1))
            sign.append(np.zeros(nu))
            u_prev_of.append(np.arange(nu) if t == 0 else np.full(nu, -1))
            offset_col.append(np.full(nu, -1))
            const.append(np.zeros(nu))
            lo.append(-du_max)
            hi.append(du_max)
            key.append(np.c_[np.full(nu, t), np.zeros(nu), np.arange(nu)])
    if nc:
        Cc = np.asarray(C, float)[constrained]
        Mc = np.einsum("ik,mkn->min", Cc, AB)                  # C_c A^m B
        Gc = Mc[np.clip(-lag, 0, N - 1)]                       # [t, l]: C_c A^(t-l) B for l <= t
        Gc[-lag < 0] = 0.0
        Gc = (Gc.transpose(0, 2, 1, 3).reshape(N * nc, N * nu) @ spread).reshape(N, nc, n_u)
        # the pattern of one step's state rows: (constrained index, sign, constant, bounds)
        pattern = []
        for j, i in enumerate(constrained):
            if not soft:
                pattern.append((j, 1.0, 0.0, x_min[i], x_max[i]))
                continue
            if np.isfinite(x_max[i]):       # x - s - x_max <= 0
                pattern.append((j, 1.0, -x_max[i], -np.inf, 0.0))
            if np.isfinite(x_min[i]):       # x_min - (x + s) <= 0
                pattern.append((j, -1.0, x_min[i], -np.inf, 0.0))
        pj = np.array([p[0] for p in pattern])
        ps = np.array([p[1] for p in pattern])
        n_pat = len(pattern)
        G_u.append((ps[None, :, None] * Gc[:, pj]).reshape(N * n_pat, n_u))
        slack_col.append((n_u + pj[None, :] + nc * steps[:, None] * per_step).ravel() if soft
                         else np.full(N * n_pat, -1))
        y0_of.append(np.repeat(steps, n_pat) * nc + np.tile(pj, N))     # rows of CA (N nc, k)
        sign.append(np.tile(ps, N))
        u_prev_of.append(np.full(N * n_pat, -1))
        offset_col.append(np.tile(c_offset + constrained[pj], N))
        const.append(np.tile([p[2] for p in pattern], N))
        lo.append(np.tile([p[3] for p in pattern], N))
        hi.append(np.tile([p[4] for p in pattern], N))
        key.append(np.c_[np.repeat(steps, n_pat), np.ones(N * n_pat), np.tile(np.arange(n_pat), N)])
        CA = _stacked_powers(A, Cc, N).reshape(N * nc, k)      # C_c A^(t+1): the states after step t
    n_rows = sum(len(c) for c in const)
    if n_rows:
        key = np.vstack(key)
        order = np.lexsort((key[:, 2], key[:, 1], key[:, 0]))
        G_u, slack_col, y0_of, sign, u_prev_of, offset_col, const, lo, hi = (
            np.concatenate(a)[order] for a in (G_u, slack_col, y0_of, sign, u_prev_of, offset_col, const, lo, hi))
        rows = np.arange(n_rows)
        has_slack, has_y0 = slack_col >= 0, y0_of >= 0
        G_main = sp.hstack([sp.csr_matrix(G_u), sp.csr_matrix(
            (-np.ones(has_slack.sum()), (rows[has_slack], slack_col[has_slack] - n_u)), shape=(n_rows, n_s))])
        J_y0 = np.zeros((n_rows, k))
        J_y0[has_y0] = sign[has_y0, None] * CA[y0_of[has_y0]]
        has_prev, has_offset = u_prev_of >= 0, offset_col >= 0
        J_rest = sp.csr_matrix((np.r_[-np.ones(has_prev.sum()), sign[has_offset]],
                                (np.r_[rows[has_prev], rows[has_offset]],
                                 np.r_[c_u_prev + u_prev_of[has_prev], offset_col[has_offset]])), shape=(n_rows, n_p))
        J_main = sp.hstack([sp.csr_matrix(J_y0), sp.csr_matrix((n_rows, n_p - k))]) + J_rest
        blocks_G, blocks_J, parts = [G_main], [J_main], [(const, lo, hi)]
    else:
        blocks_G, blocks_J, parts = [], [], []
    if n_s:                                 # -s <= 0
        blocks_G.append(sp.hstack([sp.csr_matrix((n_s, n_u)), -sp.identity(n_s)]))
        blocks_J.append(sp.csr_matrix((n_s, n_p)))
        parts.append((np.zeros(n_s), np.full(n_s, -np.inf), np.zeros(n_s)))
    for i in range(nu):
        if np.isfinite(u_min[i]) or np.isfinite(u_max[i]):
            blocks_G.append(sp.csr_matrix((np.ones(n_blocks), (np.arange(n_blocks), nu * np.arange(n_blocks) + i)),
                                          shape=(n_blocks, n_z)))
            blocks_J.append(sp.csr_matrix((n_blocks, n_p)))
            parts.append((np.zeros(n_blocks), np.full(n_blocks, u_min[i]), np.full(n_blocks, u_max[i])))
    G = sp.vstack(blocks_G, format="csc") if blocks_G else sp.csc_matrix((0, n_z))
    J = sp.vstack([J_grad] + blocks_J, format="csc")
    c_con, lbg, ubg = (np.concatenate([np.asarray(p[i], float) for p in parts]) if parts else np.zeros(0)
                       for i in range(3))
    return CondensedQP(H=H, G=G, J=J, c=np.r_[c_grad, c_con], lbg=lbg, ubg=ubg)
