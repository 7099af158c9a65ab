"""Latent versus re-lifted open-loop prediction of the same models on learning_routes.py's data.

    nice -n 10 .venv/bin/python benchmarks/relifted_learning.py [--plant vanderpol] [--edmd]
        [--deep runs/learning_routes/NAME/model ...] [--deep-refit] [--out FILE.json]

Latent (the Koopman predictor, what benchmarks/learning.py and learning_routes.py judge):
y0 = lift(x0), y+ = A y + B u (+ sum_i u_i N_i y), x_hat = C y. Re-lifted (Koopman MPC's
``prediction="relifted"``, :func:`koopoc.mpc.prediction.relifted_prediction`): the state read out
at each step is lifted again, x+ = C (A lift(x) + B u (+ sum_i u_i N_i lift(x))). Both need a lift
that includes the state (EDMD's dictionaries here do, readout "exact"; Deep Koopman's default
``include_state``). Judged on ``learning_routes.data_for(plant)``'s test sets with its relative error
(Frobenius norm of the errors at step t over all test windows over that of the true states, angle
errors wrapped) at 1, 100, 200, 250 and 300 steps. The rollouts are batched over the windows here
and checked against ``relifted_prediction(model, 300).rollout`` on five windows (the largest absolute
difference is printed), which also gives the time of one 300-step re-lifted rollout against a latent one.

``--edmd``: DMDc, Polynomial(3) EDMD and RBF(100) EDMD fitted at their defaults on the training runs.
``--deep FOLDER``: a saved DeepKoopman; with ``--deep-refit`` also its dense least-squares refit
(``refit(train, keep_eigen_form=False, ridge=1e-8)``, the refit fit's ``refit="auto"`` weighs).

Measured on vanderpol (1,000 x 200; relative error at 300 steps, test runs / square wave):
RBF(100) EDMD latent 0.437 / 0.371, re-lifted 0.0072 / 0.0085; Polynomial(3) latent 0.620 / 0.576,
re-lifted 0.012 / 0.014; Deep Koopman at its defaults (``DeepKoopman(2, 1, num_real=4, num_complex_pairs=4,
seed=S).fit(train, val)``), seeds 0-4: latent 0.62-0.86 / 0.73-0.97, re-lifted 0.43-0.64 / 0.43-0.77 (seed 0:
0.800 / 0.915 latent, 0.431 / 0.447 re-lifted). One 300-step rollout: re-lifted 0.29 ms (deep, C kernel) and 1.7 ms
(RBF, CasADi), latent LiftedPrediction 1.5-1.8 ms.
"""
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import learning_routes as lr

import koopoc as kp
from koopoc.mpc.prediction import LiftedPrediction, relifted_prediction

H = (1, 100, 200, 250, 300)


class Model:
    """A LiftedModel's matrices and a batched numpy lift."""

    def __init__(self, label, lifted, lift, angles=()):
        self.label, self.lm, self.lift, self.angles = label, lifted, lift, list(angles)
        self.A, self.B, self.C = np.asarray(lifted.A), np.asarray(lifted.B), np.asarray(lifted.C)
        self.N = None if lifted.N is None else np.asarray(lifted.N)

    def advance(self, Y, U):
        Yn = Y @ self.A.T + U @ self.B.T
        for i in range(U.shape[1] if self.N is not None else 0):
            Yn = Yn + U[:, i:i + 1] * (Y @ self.N[i].T)
        return Yn

    def rollout(self, X0, U, relifted):
        """(m, T + 1, nx) predictions from the starts X0 (m, nx) under U (m, T, nu)."""
        Xh, Y, out = np.array(X0, dtype=float), self.lift(X0), [np.array(X0, dtype=float)]
        with np.errstate(all="ignore"):
            for t in range(U.shape[1]):
                if relifted:
                    Xh = self.advance(self.lift(Xh), U[:, t]) @ self.C.T
                    Xh[~np.isfinite(Xh).all(axis=1)] = np.nan     # a diverged window stays diverged
                else:
                    Y = self.advance(Y, U[:, t])
                    Xh = Y @ self.C.T
                out.append(Xh)
        return np.stack(out, 1)

    def errors(self, data, stride, relifted):
        X, U = data.windows(max(H), stride)
        P = self.rollout(X[:, 0], U, relifted)
        out = {}
        for t in H:
            e = P[:, t] - X[:, t]
            if self.angles:
                e[:, self.angles] = np.arctan2(np.sin(e[:, self.angles]), np.cos(e[:, self.angles]))
            r = np.linalg.norm(e) / np.linalg.norm(X[:, t])
            out[t] = float(r) if np.isfinite(r) else float("inf")
        return out


def check_and_time(m, data, stride, n=5, reps=50):
    """relifted_prediction's rollout against the batched one on n windows; median times (ms) of one
    300-step rollout: re-lifted (relifted_prediction) and latent (LiftedPrediction)."""
    X, U = data.windows(max(H), stride)
    t0 = time.perf_counter()
    rp = relifted_prediction(m.lm, U.shape[1])
    built = time.perf_counter() - t0
    lp = LiftedPrediction(m.lm)
    ref = np.stack([rp.rollout(X[i, 0], U[i]) for i in range(n)])
    diff = float(np.nanmax(np.abs(ref - m.rollout(X[:n, 0], U[:n], True))))

    def median_ms(f):
        f()
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t)
        return 1e3 * float(np.median(ts))
    return {"route": type(rp).__name__ + (f" compiled={rp.compiled}" if hasattr(rp, "compiled") else ""),
            "max_abs_diff": diff, "built_s": built,
            "relifted_ms": median_ms(lambda: rp.rollout(X[0, 0], U[0])),
            "latent_ms": median_ms(lambda: lp.rollout(m.lm.lift(X[0, 0]), U[0]))}


def main():
    args = sys.argv[1:]
    torch.set_num_threads(1)
    plant = args[args.index("--plant") + 1] if "--plant" in args else "vanderpol"
    deeps = [args[i + 1] for i, a in enumerate(args) if a == "--deep"]
    train, val, tests, stride = lr.data_for(plant)
    models = []
    if "--edmd" in args:
        D = kp.dictionaries
        for label, d in (("DMDc", D.Identity()), ("Polynomial(3) EDMD", D.Polynomial(3)),
                         ("RBF(100) EDMD", D.ThinPlateRBF(100, seed=0))):
            e = kp.EDMD(d).fit(train)
            models.append(Model(label, e, lambda X, e=e: e.lift(np.asarray(X, float)), e.angles or ()))
    for folder in deeps:
        dk = kp.DeepKoopman.load(folder)
        models.append(Model(f"Deep Koopman {folder}", dk.to_lifted(), lr.deep_linear(dk)[0], dk.data_angles))
        if "--deep-refit" in args:
            rm = dk.refit(train, keep_eigen_form=False, ridge=1e-8)
            models.append(Model(f"Deep Koopman {folder}, dense refit 1e-8", rm.to_lifted(), lr.deep_linear(rm)[0],
                                dk.data_angles))
    res = {}
    for m in models:
        r = {mode: {name: m.errors(d, stride, mode == "relifted") for name, d in tests.items()}
             for mode in ("latent", "relifted")}
        for mode in ("latent", "relifted"):
            print(f"{m.label:48s} {mode:9s} " + "  ".join(
                f"{name}: " + " ".join(f"{v:.3g}" for v in r[mode][name].values()) for name in tests), flush=True)
        r["check"] = check_and_time(m, tests["test"], stride)
        c = r["check"]
        print(f"  {c['route']}: max |relifted_prediction - batched| {c['max_abs_diff']:.2g}; one 300-step rollout "
              f"re-lifted {c['relifted_ms']:.2f} ms, latent {c['latent_ms']:.2f} ms (built in {c['built_s']:.2f} s)",
              flush=True)
        res[m.label] = r
    if "--out" in args:
        Path(args[args.index("--out") + 1]).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
