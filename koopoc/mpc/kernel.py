"""The C kernel: the re-lifted network's rollouts and Jacobians and the sequence of QPs' small
dense algebra, compiled once a process with the system's C compiler (``cc``/``gcc``, or ``$CC``)
and called through ctypes.

:func:`kernel_library` builds it (or says why not); :class:`Kernel` holds one folded network
(:class:`koopoc.koopman.network.ReadOutLift`) packed for its calls (rollout, the warm start's
tracked rollout, the Jacobian batch); :func:`condense`, :func:`riccati_gains`,
:func:`gauss_newton_terms` and :class:`CompiledCost` are the sequence of QPs' algebra
(:mod:`koopoc.mpc.sqp`), each returning None (or False) where the kernel is not built, so that
the caller takes its CasADi or numpy route (:mod:`koopoc.mpc.casadi_algebra`,
:mod:`koopoc.mpc.fallback`). Each is tested against its numpy reference
(tests/test_relifted_speed.py).
"""
from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import tempfile

import numpy as np

from ..resources import cache_dir
from .base import exact_shape

# -- the C kernel ------------------------------------------------------------------------------
# One source for every network: the layout (integers) and numbers (doubles) of a folded network
# are passed at each call, so it compiles once a process, in under a second. CasADi's generated C
# for the same dense products walks sparsity patterns one nonzero at a time; here each block of a
# layer is column-major, so a product is a run of contiguous multiply-adds the compiler
# vectorises. Its ELU uses its own exp (a degree-13 polynomial after range reduction, a few ulp),
# which vectorises where libm's expm1 is one call per unit (half of a rollout's time). No
# -ffast-math: it would let the compiler assume that no value is inf or NaN, and overflow must
# reach Python as a non-finite prediction.
KERNEL_SOURCE = r"""
#include <math.h>
#include <stdint.h>
#include <string.h>

enum { NX, NU, NF, NT, NENC, NANG, NL, ACT, NZ, MAXW, NHEAD };

typedef struct {
    int nx, nu, nf, nt, nenc, nang, nl, act, nz, maxw;
    const int *enc, *ang, *tan, *width, *nblocks, *blocks;
    const double *mean, *std, *sx, *cb, *b, *w;
} net_t;

/* ip: NHEAD sizes, then enc[nenc], ang[nang], tan[nt], width[nl + 1], nblocks[nl], and per block
   (first row, rows, first column, columns); dp: mean[nx], std[nx], sx[nz][nx], cb[nx][nu], the
   biases of every layer, then every block's weights, column-major. */
static void parse(const int *ip, const double *dp, net_t *n) {
    n->nx = ip[NX]; n->nu = ip[NU]; n->nf = ip[NF]; n->nt = ip[NT]; n->nenc = ip[NENC];
    n->nang = ip[NANG]; n->nl = ip[NL]; n->act = ip[ACT]; n->nz = ip[NZ]; n->maxw = ip[MAXW];
    const int *p = ip + NHEAD;
    n->enc = p; p += n->nenc;
    n->ang = p; p += n->nang;
    n->tan = p; p += n->nt;
    n->width = p; p += n->nl + 1;
    n->nblocks = p; p += n->nl;
    n->blocks = p;
    n->mean = dp; n->std = dp + n->nx; n->sx = n->std + n->nx; n->cb = n->sx + n->nz * n->nx;
    n->b = n->cb + n->nx * n->nu;
    int nb = 0;
    for (int l = 0; l < n->nl; ++l) nb += n->width[l + 1];
    n->w = n->b + nb;
}

/* exp(h) for h <= 0: h = n ln 2 + r, |r| <= ln 2 / 2, exp(r) by Horner, times 2^n built in the
   exponent bits (n from the 1.5 2^52 rounding trick). */
static inline double exp_nonpositive(double h) {
    h = h < -708.0 ? -708.0 : h;
    double t = h * 1.4426950408889634 + 6755399441055744.0;
    double n = t - 6755399441055744.0;
    double r = (h - n * 6.93147180369123816490e-01) - n * 1.90821492927058770002e-10;
    double p = 1.6059043836821613e-10;
    p = p * r + 2.08767569878680990e-09;
    p = p * r + 2.50521083854417188e-08;
    p = p * r + 2.75573192239858907e-07;
    p = p * r + 2.75573192239858907e-06;
    p = p * r + 2.48015873015873016e-05;
    p = p * r + 1.98412698412698413e-04;
    p = p * r + 1.38888888888888889e-03;
    p = p * r + 8.33333333333333333e-03;
    p = p * r + 4.16666666666666667e-02;
    p = p * r + 1.66666666666666667e-01;
    p = p * r + 0.5;
    p = p * r + 1.0;
    p = p * r + 1.0;
    int64_t bits;
    memcpy(&bits, &t, sizeof bits);
    bits = (bits - 0x4338000000000000LL + 1023) << 52;
    double scale;
    memcpy(&scale, &bits, sizeof scale);
    return p * scale;
}

/* out (nr, m) += W G for a column-major block W (nr, nc) and G (nc, m) row-major (m a multiple of
   8): tiles of R rows (6, then 4, 2, 1 for the rest) by 8 columns of out held in registers over
   the sum, each entry adding in order of j. GCC's and Clang's vector types make a tile 2 R 4-wide
   registers (a third faster than the same loops on arrays, which the vectoriser shuffles; six rows,
   twelve registers, keep both FMA units busy); other compilers take the arrays (as does any
   build with KOOPOC_PORTABLE defined, which the tests compile to check that code too). */
#if defined(__GNUC__) && !defined(KOOPOC_PORTABLE)
typedef double v4 __attribute__((vector_size(32)));
static inline v4 load4(const double *p) { v4 v; memcpy(&v, p, sizeof v); return v; }
static inline void store4(double *p, v4 v) { memcpy(p, &v, sizeof v); }
static inline __attribute__((always_inline)) void tile(const int R, int nr, int nc, int m, const double *restrict W,
                                                       const double *restrict G, double *restrict o) {
    v4 a[12];
    for (int r = 0; r < R; ++r) { a[2 * r] = load4(o + r * m); a[2 * r + 1] = load4(o + r * m + 4); }
    for (int j = 0; j < nc; ++j) {
        const double *g = G + j * m, *w = W + j * nr;
        v4 g0 = load4(g), g1 = load4(g + 4);
        for (int r = 0; r < R; ++r) {
            v4 wr = {w[r], w[r], w[r], w[r]};
            a[2 * r] += wr * g0;
            a[2 * r + 1] += wr * g1;
        }
    }
    for (int r = 0; r < R; ++r) { store4(o + r * m, a[2 * r]); store4(o + r * m + 4, a[2 * r + 1]); }
}
#else
static void tile(const int R, int nr, int nc, int m, const double *restrict W, const double *restrict G,
                 double *restrict o) {
    double acc[6][8];
    for (int r = 0; r < R; ++r)
        for (int q = 0; q < 8; ++q) acc[r][q] = o[r * m + q];
    for (int j = 0; j < nc; ++j)
        for (int r = 0; r < R; ++r)
            for (int q = 0; q < 8; ++q) acc[r][q] += W[j * nr + r] * G[j * m + q];
    for (int r = 0; r < R; ++r)
        for (int q = 0; q < 8; ++q) o[r * m + q] = acc[r][q];
}
#endif

static void block_gemm(int nr, int nc, int m, const double *restrict W, const double *restrict G,
                       double *restrict out) {
    int i = 0;
    for (; i + 6 <= nr; i += 6)
        for (int c = 0; c < m; c += 8) tile(6, nr, nc, m, W + i, G + c, out + i * m + c);
    for (; i + 4 <= nr; i += 4)
        for (int c = 0; c < m; c += 8) tile(4, nr, nc, m, W + i, G + c, out + i * m + c);
    for (; i + 2 <= nr; i += 2)
        for (int c = 0; c < m; c += 8) tile(2, nr, nc, m, W + i, G + c, out + i * m + c);
    for (; i < nr; ++i)
        for (int c = 0; c < m; c += 8) tile(1, nr, nc, m, W + i, G + c, out + i * m + c);
}

/* activation(h) into h, its slope into s (when s is not NULL), over m values; one loop per
   activation, so that each vectorises */
static void activate(int act, double *restrict h, double *restrict s, int m) {
    if (act == 0) {
        if (s) for (int i = 0; i < m; ++i) s[i] = h[i] > 0 ? 1.0 : 0.0;
        for (int i = 0; i < m; ++i) h[i] = h[i] > 0 ? h[i] : 0.0;
    } else if (act == 1) {
        if (s)
            for (int i = 0; i < m; ++i) {
                double x = h[i], e = exp_nonpositive(x < 0 ? x : 0.0);
                s[i] = x > 0 ? 1.0 : e;
                h[i] = x > 0 ? x : e - 1.0;
            }
        else
            for (int i = 0; i < m; ++i) {
                double x = h[i], e = exp_nonpositive(x < 0 ? x : 0.0);
                h[i] = x > 0 ? x : e - 1.0;
            }
    } else {
        for (int i = 0; i < m; ++i) h[i] = tanh(h[i]);
        if (s) for (int i = 0; i < m; ++i) s[i] = 1.0 - h[i] * h[i];
    }
}

/* out[0..nr) += W h for a column-major block W (nr, nc): runs of R 4-wide registers of out (8,
   then 4, 2, 1, then single rows) held over the sum, each out[i] adding the columns in order */
#if defined(__GNUC__) && !defined(KOOPOC_PORTABLE)
static inline __attribute__((always_inline)) void column_run(const int R, int nr, int nc, const double *restrict W,
                                                             const double *restrict h, double *restrict o) {
    v4 a[8];
    for (int r = 0; r < R; ++r) a[r] = load4(o + 4 * r);
    for (int j = 0; j < nc; ++j) {
        const double *w = W + j * nr;
        v4 hj = {h[j], h[j], h[j], h[j]};
        for (int r = 0; r < R; ++r) a[r] += load4(w + 4 * r) * hj;
    }
    for (int r = 0; r < R; ++r) store4(o + 4 * r, a[r]);
}

static void block_product(int nr, int nc, const double *restrict W, const double *restrict h,
                          double *restrict out) {
    int i = 0;
    for (; i + 32 <= nr; i += 32) column_run(8, nr, nc, W + i, h, out + i);
    for (; i + 16 <= nr; i += 16) column_run(4, nr, nc, W + i, h, out + i);
    for (; i + 8 <= nr; i += 8) column_run(2, nr, nc, W + i, h, out + i);
    for (; i + 4 <= nr; i += 4) column_run(1, nr, nc, W + i, h, out + i);
    for (; i < nr; ++i) {
        double a = out[i];
        for (int j = 0; j < nc; ++j) a += W[j * nr + i] * h[j];
        out[i] = a;
    }
}
#else
static void block_product(int nr, int nc, const double *restrict W, const double *restrict h,
                          double *restrict out) {
    for (int j = 0; j < nc; ++j) {
        const double *a = W + j * nr;
        double ha = h[j];
        for (int i = 0; i < nr; ++i) out[i] += a[i] * ha;
    }
}
#endif

/* the encoder's input for x: standardised encoder states, then sin and cos of the angles */
static void features(const net_t *n, const double *x, double *f) {
    for (int p = 0; p < n->nenc; ++p) f[p] = (x[n->enc[p]] - n->mean[n->enc[p]]) / n->std[n->enc[p]];
    for (int p = 0; p < n->nang; ++p) {
        f[n->nenc + p] = sin(x[n->ang[p]]);
        f[n->nenc + n->nang + p] = cos(x[n->ang[p]]);
    }
}

/* z = S lift(x) for one state: each block a run of column axpys */
static void forward_one(const net_t *n, const double *x, double *z, double *work) {
    double *h = work, *g = work + n->maxw;
    features(n, x, h);
    const int *blk = n->blocks;
    const double *w = n->w, *b = n->b;
    for (int l = 0; l < n->nl; ++l) {
        int wo = n->width[l + 1], last = l == n->nl - 1;
        double *restrict out = last ? z : g;
        memcpy(out, b, sizeof(double) * wo);
        for (int k = 0; k < n->nblocks[l]; ++k, blk += 4) {
            block_product(blk[1], blk[3], w, h + blk[2], out + blk[0]);
            w += blk[1] * blk[3];
        }
        b += wo;
        if (!last) {
            activate(n->act, out, 0, wo);
            double *swap = h; h = g; g = swap;
        }
    }
    for (int r = 0; r < n->nz; ++r)
        for (int c = 0; c < n->nx; ++c) z[r] += n->sx[r * n->nx + c] * x[c];
}

static void advance(const net_t *n, const double *z, const double *u, double *x_next) {
    for (int r = 0; r < n->nx; ++r) {
        double acc = z[r];
        for (int i = 0; i < n->nu; ++i) acc += n->cb[r * n->nu + i] * u[i];
        for (int i = 0; i < n->nu; ++i) acc += u[i] * z[(i + 1) * n->nx + r];
        x_next[r] = acc;
    }
}

int relift_work_size(const int *ip, int steps) {
    int m = (steps * (1 + ip[NT]) + 7) / 8 * 8;
    int rollout = ip[NZ] + ip[MAXW] * 2, jacobians = m + ip[MAXW];   /* relift_jacobians: slope (m), f */
    return 2 * ip[MAXW] * (m > 1 ? m : 1) + (rollout > jacobians ? rollout : jacobians);
}

/* X (N + 1, nx): x0 and the states along U (N, nu) */
void relift_rollout(const int *ip, const double *dp, const double *x0, const double *U, int N, double *X,
                    double *work) {
    net_t n;
    parse(ip, dp, &n);
    double *z = work + 2 * n.maxw;
    memcpy(X, x0, sizeof(double) * n.nx);
    for (int t = 0; t < N; ++t) {
        forward_one(&n, X + t * n.nx, z, work);
        advance(&n, z, U + t * n.nu, X + (t + 1) * n.nx);
    }
}

/* The plan U tracked from x0: u_t = clip(U_t + K_t (x_t - T_t)) in [lo, hi], the rate limit du
   (NULL: none) from u_prev included; the inputs applied into V (N, nu), the states into X. */
void relift_tracked(const int *ip, const double *dp, const double *x0, const double *U, const double *K,
                    const double *T, const double *u_min, const double *u_max, const double *du,
                    const double *u_prev, int N, double *V, double *X, double *work) {
    net_t n;
    parse(ip, dp, &n);
    int nx = n.nx, nu = n.nu;
    double *z = work + 2 * n.maxw;
    const double *last = u_prev;
    memcpy(X, x0, sizeof(double) * nx);
    for (int t = 0; t < N; ++t) {
        const double *x = X + t * nx;
        double *v = V + t * nu;
        for (int i = 0; i < nu; ++i) {
            double lo = u_min[i], hi = u_max[i];
            if (du) {
                double a = last[i] - du[i], c = last[i] + du[i];
                lo = a > lo || a != a ? a : lo;
                hi = c < hi || c != c ? c : hi;
            }
            double acc = 0;
            for (int c = 0; c < nx; ++c) acc += K[(t * nu + i) * nx + c] * (x[c] - T[t * nx + c]);
            double u = U[t * nu + i] + acc;
            u = u < lo ? lo : u;
            u = u > hi ? hi : u;
            v[i] = u;
        }
        last = v;
        forward_one(&n, x, z, work);
        advance(&n, z, v, X + (t + 1) * nx);
    }
}

/* A (N, nx, nx) = d x+ / d x, B (N, nx, nu) = d x+ / d u at the first N rows of X with U (N, nu).
   Every step's value and tangents (one per state the encoder sees) form the columns of one
   matrix G (width, N (1 + nt)): the N values, then each tangent's N columns (so that scaling them
   by the activation's slope runs along a row, as in the numpy fallback); a layer is then one
   product, row by row. */
void relift_jacobians(const int *ip, const double *dp, const double *X, const double *U, int N, double *A,
                      double *B, double *work) {
    net_t n;
    parse(ip, dp, &n);
    /* m: the rows' stride, padded to whole tiles of block_gemm (the pad columns stay zero) */
    int nx = n.nx, nu = n.nu, nt = n.nt, nf = n.nf, m = (N * (1 + nt) + 7) / 8 * 8;
    double *G = work, *H = work + n.maxw * m, *slope = H + n.maxw * m, *f = slope + m;
    memset(G, 0, sizeof(double) * nf * m);
    for (int s = 0; s < N; ++s) {
        const double *x = X + s * nx;
        features(&n, x, f);
        for (int p = 0; p < nf; ++p) {
            G[p * m + s] = f[p];
            for (int q = 0; q < nt; ++q) G[p * m + N + q * N + s] = 0.0;
        }
        for (int q = 0; q < nt; ++q) {
            int i = n.tan[q];
            for (int p = 0; p < n.nenc; ++p)
                if (n.enc[p] == i) G[p * m + N + q * N + s] = 1.0 / n.std[i];
            for (int p = 0; p < n.nang; ++p)
                if (n.ang[p] == i) {
                    G[(n.nenc + p) * m + N + q * N + s] = cos(x[i]);
                    G[(n.nenc + n.nang + p) * m + N + q * N + s] = -sin(x[i]);
                }
        }
    }
    const int *blk = n.blocks;
    const double *w = n.w, *b = n.b;
    for (int l = 0; l < n.nl; ++l) {
        int wo = n.width[l + 1];
        memset(H, 0, sizeof(double) * wo * m);
        for (int k = 0; k < n.nblocks[l]; ++k, blk += 4) {
            block_gemm(blk[1], blk[3], m, w, G + blk[2] * m, H + blk[0] * m);
            w += blk[1] * blk[3];
        }
        for (int r = 0; r < wo; ++r)
            for (int s = 0; s < N; ++s) H[r * m + s] += b[r];
        b += wo;
        if (l < n.nl - 1)
            for (int r = 0; r < wo; ++r) {
                double *row = H + r * m;
                activate(n.act, row, slope, N);
                for (int q = 0; q < nt; ++q)
                    for (int s = 0; s < N; ++s) row[N + q * N + s] *= slope[s];
            }
        double *swap = G; G = H; H = swap;
    }
    /* G: z's values and tangents, without the state's term */
    for (int s = 0; s < N; ++s) {
        const double *x = X + s * nx, *u = U + s * nu;
        double *As = A + s * nx * nx, *Bs = B + s * nx * nu;
        for (int r = 0; r < nx; ++r) {
            for (int c = 0; c < nx; ++c) {
                double acc = n.sx[r * nx + c];
                for (int i = 0; i < nu; ++i) acc += u[i] * n.sx[((i + 1) * nx + r) * nx + c];
                As[r * nx + c] = acc;
            }
            for (int q = 0; q < nt; ++q) {
                double acc = G[r * m + N + q * N + s];
                for (int i = 0; i < nu; ++i) acc += u[i] * G[((i + 1) * nx + r) * m + N + q * N + s];
                As[r * nx + n.tan[q]] += acc;
            }
            for (int i = 0; i < nu; ++i) {
                int row = (i + 1) * nx + r;
                double zi = G[row * m + s];
                for (int c = 0; c < nx; ++c) zi += n.sx[row * nx + c] * x[c];
                Bs[r * nu + i] = n.cb[r * nu + i] + zi;
            }
        }
    }
}

/* The sequence of QPs' small dense algebra, for any dynamics with few states (the re-lifted
   prediction's y is x): numpy's per-call overhead is most of these at k = 4.
   Condensing: M (N, k, N nu), M[t] = d y_{t+1} / d U, from A (N, k, k) and B (N, k, nu). */
void sqp_condense(int N, int k, int nu, const double *A, const double *B, double *M) {
    int w = N * nu;
    memset(M, 0, sizeof(double) * N * k * w);
    for (int t = 0; t < N; ++t) {
        double *Mt = M + t * k * w;
        const double *At = A + t * k * k, *Bt = B + t * k * nu;
        if (t) {
            const double *Mp = M + (t - 1) * k * w;
            for (int r = 0; r < k; ++r)
                for (int j = 0; j < k; ++j) {
                    double a = At[r * k + j];
                    for (int c = 0; c < t * nu; ++c) Mt[r * w + c] += a * Mp[j * w + c];
                }
        }
        for (int r = 0; r < k; ++r)
            for (int i = 0; i < nu; ++i) Mt[r * w + t * nu + i] = Bt[r * nu + i];
    }
}

/* The time-varying LQR gains K (N, nu, k) of A, B with stage weights Q (N, k, k) on y_{t+1} and
   R (nu, nu) on u_t: P = Q_{N-1}; for t = N-1..0: K_t = -(R + B'PB)^{-1} B'PA,
   P = A'(PA + PB K_t), symmetrised, + Q_{t-1}. work: 3 k k + 2 k nu + 2 nu nu + nu k doubles.
   Returns 1 where R + B'PB is not positive definite (its Cholesky factor fails): the caller then
   takes the least-squares route. */
int sqp_riccati(int N, int k, int nu, const double *A, const double *B, const double *Q, const double *R,
                double *K, double *work) {
    double *P = work, *PA = P + k * k, *P2 = PA + k * k, *PB = P2 + k * k, *S = PB + k * nu,
           *L = S + nu * nu, *b = L + nu * nu;
    memcpy(P, Q + (N - 1) * k * k, sizeof(double) * k * k);
    for (int t = N - 1; t >= 0; --t) {
        const double *At = A + t * k * k, *Bt = B + t * k * nu;
        double *Kt = K + t * nu * k;
        for (int r = 0; r < k; ++r)
            for (int i = 0; i < nu; ++i) {
                double a = 0;
                for (int j = 0; j < k; ++j) a += P[r * k + j] * Bt[j * nu + i];
                PB[r * nu + i] = a;
            }
        for (int i = 0; i < nu; ++i)
            for (int q = 0; q < nu; ++q) {
                double a = R[i * nu + q];
                for (int j = 0; j < k; ++j) a += Bt[j * nu + i] * PB[j * nu + q];
                S[i * nu + q] = a;
            }
        for (int i = 0; i < nu; ++i)
            for (int c = 0; c < k; ++c) {
                double a = 0;
                for (int j = 0; j < k; ++j) a += PB[j * nu + i] * At[j * k + c];
                b[i * k + c] = a;
            }
        for (int i = 0; i < nu; ++i)        /* S = L L' */
            for (int q = 0; q <= i; ++q) {
                double a = S[i * nu + q];
                for (int j = 0; j < q; ++j) a -= L[i * nu + j] * L[q * nu + j];
                if (i == q) {
                    if (!(a > 0)) return 1;
                    L[i * nu + i] = sqrt(a);
                } else {
                    L[i * nu + q] = a / L[q * nu + q];
                }
            }
        for (int c = 0; c < k; ++c) {       /* K_t[:, c] = -S^{-1} b[:, c] */
            for (int i = 0; i < nu; ++i) {
                double a = b[i * k + c];
                for (int j = 0; j < i; ++j) a -= L[i * nu + j] * Kt[j * k + c];
                Kt[i * k + c] = a / L[i * nu + i];
            }
            for (int i = nu - 1; i >= 0; --i) {
                double a = Kt[i * k + c];
                for (int j = i + 1; j < nu; ++j) a -= L[j * nu + i] * Kt[j * k + c];
                Kt[i * k + c] = a / L[i * nu + i];
            }
            for (int i = 0; i < nu; ++i) Kt[i * k + c] = -Kt[i * k + c];
        }
        for (int r = 0; r < k; ++r)         /* PA + PB K */
            for (int c = 0; c < k; ++c) {
                double a = 0;
                for (int j = 0; j < k; ++j) a += P[r * k + j] * At[j * k + c];
                for (int i = 0; i < nu; ++i) a += PB[r * nu + i] * Kt[i * k + c];
                PA[r * k + c] = a;
            }
        for (int r = 0; r < k; ++r)         /* A' (PA + PB K) */
            for (int c = 0; c < k; ++c) {
                double a = 0;
                for (int j = 0; j < k; ++j) a += At[j * k + r] * PA[j * k + c];
                P2[r * k + c] = a;
            }
        if (t)
            for (int r = 0; r < k; ++r)
                for (int c = 0; c < k; ++c)
                    P[r * k + c] = 0.5 * (P2[r * k + c] + P2[c * k + r]) + Q[(t - 1) * k * k + r * k + c];
    }
    return 0;
}

/* The Gauss-Newton QP's Hessian and gradient in the inputs: H[a + b ld] = R2[a n + b] +
   2 sum_t (G_t' W_t G_t)[a, b] and g[a] = 2 sum_t (G_t' W_t e_t)[a], n = N nu, for G (N, nz, n)
   the condensed sensitivities of the tracked outputs, zero from column (t + 1) nu on (the inputs
   after t); H column-major with leading dimension ld. work: nz n + n n doubles. Each product
   G_t' (W_t G_t) is summed over z into a block S (c, c) along its contiguous columns (so that
   the loop over a vectorises), each entry in the order of z, then added to H. */
void sqp_gauss_newton(int N, int nz, int nu, const double *G, const double *W, const double *e, const double *R2,
                      int ld, double *H, double *g, double *work) {
    int n = N * nu;
    double *S = work + nz * n;
    for (int b = 0; b < n; ++b)
        for (int a = 0; a < n; ++a) H[a + b * ld] = R2[a * n + b];
    memset(g, 0, sizeof(double) * n);
    for (int t = 0; t < N; ++t) {
        int c = (t + 1) * nu;
        const double *Gt = G + t * nz * n, *Wt = W + t * nz * nz, *et = e + t * nz;
        for (int z = 0; z < nz; ++z) {
            double we = 0;
            for (int w = 0; w < nz; ++w) we += Wt[z * nz + w] * et[w];
            for (int a = 0; a < c; ++a) g[a] += 2.0 * Gt[z * n + a] * we;
            for (int b = 0; b < c; ++b) {
                double s = 0;
                for (int w = 0; w < nz; ++w) s += Wt[z * nz + w] * Gt[w * n + b];
                work[z * n + b] = s;
            }
        }
        memset(S, 0, sizeof(double) * c * c);
        for (int z = 0; z < nz; ++z) {
            const double *Gz = Gt + z * n, *wz = work + z * n;
            for (int b = 0; b < c; ++b) {
                double *Sb = S + b * c, v = wz[b];
                for (int a = 0; a < c; ++a) Sb[a] += Gz[a] * v;
            }
        }
        for (int b = 0; b < c; ++b) {
            double *Hb = H + b * ld;
            const double *Sb = S + b * c;
            for (int a = 0; a < c; ++a) Hb[a] += 2.0 * Sb[a];
        }
    }
}

/* The nonlinear cost of a plan (koopoc.mpc.sqp.SequentialQP.cost): e_t = out y_t - r_t for
   t = 1..N (out: (nz, k), or the identity where NULL; the angle components wrapped to
   (-pi, pi] as atan2(sin e, cos e)), sum e' W_t e + du' R du (du = u - u_ref), the rate term
   where Rd is not NULL, and the soft penalty w (v^2 + v) on the violations v of lo <= Cc y <= hi;
   inf where a state is not finite. */
double sqp_cost(int N, int k, int nz, int nu, int nc, const double *Y, const double *U, const double *out,
                const double *ref, int n_ang, const int *angles, const double *W, const double *R,
                const double *u_ref, const double *Rd, const double *u_prev, const double *Cc, const double *lo,
                const double *hi, int soft, double w, double *e) {
    for (int i = 0; i < (N + 1) * k; ++i)
        if (!isfinite(Y[i])) return INFINITY;
    double J = 0;
    for (int t = 0; t < N; ++t) {
        const double *y = Y + (t + 1) * k, *r = ref + t * nz, *Wt = W + t * nz * nz;
        for (int z = 0; z < nz; ++z) {
            double a = 0;
            if (out) for (int j = 0; j < k; ++j) a += out[z * k + j] * y[j];
            else a = y[z];
            e[z] = a - r[z];
        }
        for (int q = 0; q < n_ang; ++q) e[angles[q]] = atan2(sin(e[angles[q]]), cos(e[angles[q]]));
        for (int z = 0; z < nz; ++z) {
            double a = 0;
            for (int v = 0; v < nz; ++v) a += Wt[z * nz + v] * e[v];
            J += e[z] * a;
        }
        const double *u = U + t * nu, *ur = u_ref + t * nu, *up = t ? U + (t - 1) * nu : u_prev;
        for (int i = 0; i < nu; ++i)
            for (int j = 0; j < nu; ++j) {
                J += (u[i] - ur[i]) * R[i * nu + j] * (u[j] - ur[j]);
                if (Rd) J += (u[i] - up[i]) * Rd[i * nu + j] * (u[j] - up[j]);
            }
        if (soft)
            for (int c = 0; c < nc; ++c) {
                double a = 0;
                for (int j = 0; j < k; ++j) a += Cc[c * k + j] * y[j];
                double v = (a > hi[c] ? a - hi[c] : 0.0) + (lo[c] > a ? lo[c] - a : 0.0);
                J += w * (v * v + v);
            }
    }
    return J;
}
"""

_ACTIVATION_CODES = {"relu": 0, "elu": 1, "tanh": 2}
_library = None


def kernel_library():
    """The compiled kernel (a ctypes library, built once a process) and '' or, when it did not
    build, None and the reason. ``$KOOPOC_COMPILE=0`` turns it off; ``$CC`` names the compiler
    (default: cc, else gcc on the path). It is compiled into a private temporary folder that is
    removed once the library is loaded: nothing compiled is read from anywhere else. The folder is
    made in the system's temporary folder, or, where a library does not load from there (a /tmp
    mounted noexec), in koopoc's cache (:func:`koopoc.resources.cache_dir`).

    Returns
    -------
    library : ctypes.CDLL or None
    reason : str
        Why it did not build; '' when it did.
    """
    global _library
    if os.environ.get("KOOPOC_COMPILE", "1").strip() == "0":
        return None, "turned off by KOOPOC_COMPILE=0"
    if _library is None:
        _library = _build_library()
    return _library


def _build_library():
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc or not shutil.which(cc):
        return None, f"no C compiler found ({'CC=' + cc if cc else 'neither cc nor gcc on the path'})"
    # the system's temporary folder first; where it is mounted noexec (a compiled library there
    # does not load), a private folder made the same way under koopoc's cache
    reasons = []
    for parent in (None, cache_dir()):
        try:
            if parent is not None:
                parent.mkdir(parents=True, exist_ok=True)
            folder = tempfile.mkdtemp(prefix="koopoc-relift-", dir=parent)
        except OSError as exc:
            reasons.append(f"no private folder in {parent or tempfile.gettempdir()} ({exc})")
            continue
        try:
            library, reason, compiled = _compile_in(cc, folder)
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        if library is not None or not compiled:
            return library, reason      # built, or the compiler failed (another folder cannot help)
        reasons.append(reason)
    return None, "; ".join(reasons)


def _compile_in(cc: str, folder: str, defines=()):
    """(library or None, reason, whether it compiled: a failure then was the load's alone) for the
    kernel compiled in ``folder``, with the preprocessor ``defines`` (names) set."""
    source, library = os.path.join(folder, "relift.c"), os.path.join(folder, "relift.so")
    with open(source, "w") as f:
        f.write(KERNEL_SOURCE)
    reason = ""
    for flags in (["-O3", "-march=native"], ["-O3"]):     # -march=native is not every compiler's
        try:
            done = subprocess.run([cc, *flags, *(f"-D{name}" for name in defines), "-fno-math-errno",
                                   "-fno-trapping-math", "-shared", "-fPIC", source, "-o", library, "-lm"],
                                  capture_output=True, text=True, timeout=120)
        except (OSError, subprocess.SubprocessError) as exc:
            return None, f"{cc} did not run ({exc})", False
        if done.returncode == 0:
            try:
                return _bind(ctypes.CDLL(library)), "", True
            except OSError as exc:
                return None, f"the compiled kernel did not load from {folder} ({exc})", True
        lines = (done.stderr or done.stdout).strip().splitlines()
        reason = f"{cc} {' '.join(flags)} failed: {lines[-1] if lines else f'exit status {done.returncode}'}"
    return None, reason, False


def _bind(library):
    # pointers go as plain addresses (c_void_p): ctypes' typed pointers cost about 15 us each to
    # make, which was a millisecond a control step
    ptr, i = ctypes.c_void_p, ctypes.c_int
    library.relift_work_size.argtypes, library.relift_work_size.restype = [ptr, i], i
    library.relift_rollout.argtypes = [ptr, ptr, ptr, ptr, i, ptr, ptr]
    library.relift_tracked.argtypes = [ptr] * 10 + [i, ptr, ptr, ptr]
    library.relift_jacobians.argtypes = [ptr, ptr, ptr, ptr, i, ptr, ptr, ptr]
    library.sqp_condense.argtypes = [i, i, i, ptr, ptr, ptr]
    library.sqp_riccati.argtypes = [i, i, i] + [ptr] * 6
    library.sqp_riccati.restype = i
    library.sqp_gauss_newton.argtypes = [i, i, i] + [ptr] * 4 + [i, ptr, ptr, ptr]
    library.sqp_gauss_newton.restype = None
    library.sqp_cost.argtypes = [i] * 5 + [ptr] * 4 + [i] + [ptr] * 9 + [i, ctypes.c_double, ptr]
    library.sqp_cost.restype = ctypes.c_double
    for name in ("relift_rollout", "relift_tracked", "relift_jacobians", "sqp_condense"):
        getattr(library, name).restype = None
    return library


SMALL_STATE = 16
"""Up to this many (lifted) states the sequence of QPs condenses and runs its Riccati recursion in
the C kernel: numpy's per-call overhead is most of these products at k = 4, and BLAS wins only
for large k."""


def condense(A: np.ndarray, B: np.ndarray, library="auto") -> np.ndarray | None:
    """M (N, k, N nu) with M[t] = d y_{t+1} / d U from A (N, k, k) and B (N, k, nu), in the C
    kernel (``library``; "auto": :func:`kernel_library`'s); None where it is not built or k
    exceeds ``SMALL_STATE``."""
    library = kernel_library()[0] if library == "auto" else library
    N, k, nu = B.shape
    if library is None or k > SMALL_STATE:
        return None
    A, B = np.ascontiguousarray(A, dtype=float), np.ascontiguousarray(B, dtype=float)
    M = np.empty((N, k, N * nu))
    library.sqp_condense(N, k, nu, _pointer(A), _pointer(B), _pointer(M))
    return M


class CompiledCost:
    """The sequence of QPs' nonlinear cost in the C kernel, for fixed weights and bounds (see
    :meth:`koopoc.mpc.sqp.SequentialQP.cost`, its reference); ``None`` from :meth:`build` where the
    kernel is not built. numpy's dozen calls a cost were most of the line search's time."""

    def __init__(self, library, output, weights, angles, R, R_delta, C_con, x_lo, x_hi, soft, slack_weight):
        self.library = library
        self.nz, self.k = output.shape
        identity = output.shape[0] == output.shape[1] and np.array_equal(output, np.eye(output.shape[0]))
        self.output = None if identity else np.ascontiguousarray(output, dtype=float)
        self.weights, self.R = (np.ascontiguousarray(a, dtype=float) for a in (weights, R))
        self.R_delta = None if R_delta is None else np.ascontiguousarray(R_delta, dtype=float)
        self.angles = np.ascontiguousarray(angles, dtype=np.intc)
        self.C_con = np.ascontiguousarray(C_con, dtype=float).reshape(-1, self.k)
        self.lo, self.hi = (np.ascontiguousarray(np.broadcast_to(b, (len(self.C_con),)), dtype=float)
                            for b in (x_lo, x_hi))
        self.soft, self.slack_weight = int(bool(soft)), float(slack_weight)
        self.nu = self.R.shape[0]
        self._fixed = [None if self.output is None else _pointer(self.output), _pointer(self.angles),
                       _pointer(self.weights), _pointer(self.R),
                       None if self.R_delta is None else _pointer(self.R_delta), _pointer(self.C_con),
                       _pointer(self.lo), _pointer(self.hi)]
        self._slots = {}

    def __call__(self, Y, U, reference, u_reference, u_prev) -> float:
        N = len(U)
        if N not in self._slots:
            self._slots[N] = _Slots(Y=(N + 1, self.k), U=(N, self.nu), reference=(N, self.nz),
                                    u_reference=(N, self.nu), u_prev=(self.nu,), e=(self.nz,))
        s = self._slots[N]
        for name, value in (("Y", Y), ("U", U), ("reference", reference), ("u_reference", u_reference),
                            ("u_prev", u_prev)):
            s.arrays[name][...] = value
        a, (out, angles, W, R, Rd, Cc, lo, hi) = s.address, self._fixed
        return self.library.sqp_cost(N, self.k, self.nz, self.nu, len(self.C_con), a["Y"], a["U"], out,
                                     a["reference"], len(self.angles), angles, W, R, a["u_reference"], Rd,
                                     a["u_prev"], Cc, lo, hi, self.soft, self.slack_weight, a["e"])


def gauss_newton_terms(G, W, e, nu: int, R2, H, g, library="auto") -> bool:
    """Into H[:n, :n] (a column-major view) and g[:n], n = N nu: R2 + 2 sum_t G_t' W_t G_t and
    2 sum_t G_t' W_t e_t, for the condensed sensitivities G (N, nz, n) of the tracked outputs, in
    the C kernel (``library``; "auto": :func:`kernel_library`'s); False (nothing written) where
    it is not built. The reference is the numpy code of :meth:`koopoc.mpc.sqp.SequentialQP.iterate`."""
    library = kernel_library()[0] if library == "auto" else library
    N, nz, n = G.shape
    if library is None or not H.flags.f_contiguous or H.shape[0] < n or n != N * nu:
        return False
    G, W, e, R2 = (np.ascontiguousarray(a, dtype=float) for a in (G, W, e, R2))
    work = np.empty(nz * n + n * n)
    library.sqp_gauss_newton(N, nz, nu, _pointer(G), _pointer(W), _pointer(e), _pointer(R2), H.shape[0],
                             _pointer(H), _pointer(g), _pointer(work))
    return True


def riccati_gains(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, library="auto") -> np.ndarray | None:
    """The time-varying LQR gains K (N, nu, k) of (A_t, B_t) with stage weights Q (N, k, k) and R,
    in the C kernel (``library``; "auto": :func:`kernel_library`'s;
    :meth:`koopoc.mpc.sqp.SequentialQP.feedback_gains` is the reference); None where it is not
    built, k exceeds ``SMALL_STATE``, or some R + B'PB is not positive definite."""
    library = kernel_library()[0] if library == "auto" else library
    N, k, nu = B.shape
    if library is None or k > SMALL_STATE:
        return None
    arrays = [np.ascontiguousarray(a, dtype=float) for a in (A, B, Q, R)]
    K, work = np.empty((N, nu, k)), np.empty(3 * k * k + 2 * k * nu + 2 * nu * nu + nu * k)
    if library.sqp_riccati(N, k, nu, *[_pointer(a) for a in arrays], _pointer(K), _pointer(work)):
        return None
    return K


def _pointer(a: np.ndarray) -> int:
    """The address of a contiguous array's data, for the kernel's calls."""
    return a.ctypes.data


_FIELDS = {"X_in": "X", "du": "du_max"}
"""The arguments whose slot in :class:`Kernel` has another name than the call's parameter."""


class Kernel:
    """A folded network (:class:`koopoc.koopman.network.ReadOutLift`) and C B packed for the C
    kernel, with its calls."""

    def __init__(self, library, readout, CB: np.ndarray):
        net, nx = readout.network, readout.nx
        widths = [readout.layers[0].W.shape[1]] + [layer.W.shape[0] for layer in readout.layers]
        blocks = [b for layer in readout.layers for b in layer.blocks]
        head = [nx, CB.shape[1], widths[0], len(readout.tangent_states), len(net.encoder_states), len(net.angles),
                len(readout.layers), _ACTIVATION_CODES[readout.activation], readout.nz, max(widths)]
        self.ints = np.ascontiguousarray(
            head + net.encoder_states + net.angles + readout.tangent_states + widths +
            [len(layer.blocks) for layer in readout.layers] + [v for b in blocks for v in b], dtype=np.intc)
        weights = [layer.W[r0:r0 + nr, c0:c0 + nc].ravel(order="F")
                   for layer in readout.layers for r0, nr, c0, nc in layer.blocks]
        self.doubles = np.ascontiguousarray(np.concatenate(
            [net.x_mean, net.x_std, readout.state_term.ravel(), CB.ravel(), *[layer.b for layer in readout.layers],
             *weights]), dtype=float)
        self.library, self.nx, self.nu = library, nx, CB.shape[1]
        self._ip, self._dp = _pointer(self.ints), _pointer(self.doubles)
        self._slots = {}

    def _slots_for(self, N: int) -> "_Slots":
        """The kernel's arguments for plans of N steps, at fixed addresses (an address costs a few
        microseconds to take from numpy, and a step makes dozens of calls)."""
        if N not in self._slots:
            nx, nu = self.nx, self.nu
            self._slots[N] = _Slots(
                work=(self.library.relift_work_size(self._ip, N),), x0=(nx,), U=(N, nu), X=(N + 1, nx),
                X_in=(N, nx), gains=(N, nu, nx), targets=(N, nx), u_min=(nu,), u_max=(nu,), du=(nu,),
                u_prev=(nu,), V=(N, nu), A=(N, nx, nx), B=(N, nx, nu))
        return self._slots[N]

    def _inputs(self, N: int, **values) -> "_Slots":
        slots = self._slots_for(N)
        for name, value in values.items():
            target = slots.arrays[name]
            target[...] = exact_shape(value, _FIELDS.get(name, name), target.shape)     # named as the caller passed it
        return slots

    def rollout(self, x0, U) -> np.ndarray:
        N = len(U)
        s = self._inputs(N, x0=x0, U=U)
        a = s.address
        self.library.relift_rollout(self._ip, self._dp, a["x0"], a["U"], N, a["X"], a["work"])
        return s.arrays["X"].copy()

    def tracked(self, x0, U, gains, targets, u_min, u_max, du_max, u_prev) -> tuple[np.ndarray, np.ndarray]:
        N = len(U)
        s = self._inputs(N, x0=x0, U=U, gains=gains, targets=np.asarray(targets)[:N], u_min=u_min, u_max=u_max,
                         u_prev=u_prev, **({} if du_max is None else {"du": du_max}))
        a = s.address
        self.library.relift_tracked(self._ip, self._dp, a["x0"], a["U"], a["gains"], a["targets"], a["u_min"],
                                    a["u_max"], None if du_max is None else a["du"], a["u_prev"], N, a["V"], a["X"],
                                    a["work"])
        return s.arrays["V"].copy(), s.arrays["X"].copy()

    def jacobians(self, X, U) -> tuple[np.ndarray, np.ndarray]:
        N = len(U)
        s = self._inputs(N, X_in=np.asarray(X)[:N], U=U)
        a = s.address
        self.library.relift_jacobians(self._ip, self._dp, a["X_in"], a["U"], N, a["A"], a["B"], a["work"])
        return s.arrays["A"].copy(), s.arrays["B"].copy()


class _Slots:
    """Zeroed arrays of the given shapes and their addresses."""

    def __init__(self, **shapes):
        self.arrays = {name: np.zeros(shape) for name, shape in shapes.items()}
        self.address = {name: a.ctypes.data for name, a in self.arrays.items()}
