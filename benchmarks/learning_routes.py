"""Issue 21 routes on the benchmark's vanderpol data (1,000 x 200): train once, judge post-hoc variants.

    nice -n 10 .venv/bin/python benchmarks/learning_routes.py NAME '{"rollout_shifts": 100}' [--plant vanderpol]
    .venv/bin/python benchmarks/learning_routes.py NAME --eval-only      (judge the saved model again)

Results and the model go to runs/learning_routes/NAME/ (result.json, model/). Measured with it:
the "Routes tried" table of docs/learning.rst.

Trains DeepKoopman(nx, nu, num_real=4, num_complex_pairs=4) at the defaults but for the options given
(refit=False, so that the trained net is kept and every refit variant is judged here), saves it,
and judges on the benchmark's own test sets at 1, 200, 300 steps (prediction_errors' relative error,
same formula as benchmarks/learning.py): the trained model, fit's refit="auto" rule, the dense refit
(ridge 1e-8, 1e-6, 1e-4), the average of trained and refitted A, B, the refit pulled towards the
trained A, B (a ridge on the difference, five weights), the trained model with K's slow modes
(modulus above 0.99) set to modulus 1, and the least-squares refit on the learned lift augmented
with ThinPlateRBF(100, seed=0), i.e. EDMD on [x, phi(x), RBF(x)]. Every variant also gets its validation
rollout error (mean squared standardised over the full validation length, and over its second
half), the figures a rule may see.
"""
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import learning as bench

import koopoc as kp
from koopoc.koopman.refit import free_spectral_radius
from koopoc.koopman.refit import refit as ls_refit

H = (1, 200, 300)
OUT = Path(__file__).resolve().parents[1] / "runs" / "learning_routes"


def data_for(plant):
    spec = bench.PLANTS[plant]
    (n_traj, n_steps), (n_test, test_steps) = spec.get("train", (500, 400)), spec.get("test", (50, 300))
    data = spec["make"](n_traj, n_steps, 0)
    train, val = data.split((0.9, 0.1), seed=0)
    tests = {"test": spec["make"](n_test, test_steps, 1)}
    if plant.startswith("vanderpol"):
        tests["square wave"] = bench.square_wave_test()
    return train, val, tests, spec.get("stride", 10)


class Linear:
    """y = lift(x) (numpy), y+ = A y + B u, x = C y."""

    def __init__(self, lift, A, B, C, x_std, angles=()):
        self.lift, self.A, self.B, self.C, self.x_std, self.angles = lift, A, B, C, x_std, list(angles)

    def errors(self, data, horizons, stride):
        X, U = data.windows(max(horizons), stride)
        Y, out = self.lift(X[:, 0]), []
        for t in range(1, max(horizons) + 1):
            with np.errstate(all="ignore"):
                Y = Y @ self.A.T + U[:, t - 1] @ self.B.T
            if t in horizons:
                e = Y @ self.C.T - X[:, t]
                if self.angles:
                    e[:, self.angles] = np.arctan2(np.sin(e[:, self.angles]), np.cos(e[:, self.angles]))
                r = np.linalg.norm(e) / np.linalg.norm(X[:, t])
                out.append(float(r) if np.isfinite(r) else float("inf"))
        return out

    def val_mse(self, val):
        """rollout_mse over each validation run's full length (one window from its first state)."""
        tot = cnt = tot2 = cnt2 = 0.0
        for x, u in zip(val.x_list, val.u_list):
            y = self.lift(x[:1])
            for t in range(len(u)):
                with np.errstate(all="ignore"):
                    y = y @ self.A.T + u[t:t + 1] @ self.B.T
                e = (y @ self.C.T - x[t + 1:t + 2])[0]
                if self.angles:
                    e[self.angles] = np.arctan2(np.sin(e[self.angles]), np.cos(e[self.angles]))
                tot += float(np.sum((e / self.x_std) ** 2))
                cnt += len(e)
                if t >= len(u) // 2:
                    tot2 += float(np.sum((e / self.x_std) ** 2))
                    cnt2 += len(e)
        v, v2 = tot / cnt, tot2 / cnt2
        return (v if np.isfinite(v) else float("inf")), (v2 if np.isfinite(v2) else float("inf"))


def deep_linear(model):
    net = model.torch_module(torch.float64)

    def lift(X):
        with torch.no_grad():
            return net.encode(torch.tensor(np.asarray(X, float))).numpy()
    lm = model.to_lifted()
    return lift, np.asarray(lm.A), np.asarray(lm.B), np.asarray(lm.C)


def lstsq_fit(Yall, train, ridge=0.0):
    """[A B] by least squares on the training transitions of the features Yall (list per run)."""
    Z = np.concatenate([np.hstack([y[:-1], u]) for y, u in zip(Yall, train.u_list)])
    T = np.concatenate([y[1:] for y in Yall])
    if ridge:
        G = Z.T @ Z
        W = np.linalg.solve(G + ridge * np.trace(G) / len(G) * np.eye(len(G)), Z.T @ T)
    else:
        W = np.linalg.lstsq(Z, T, rcond=None)[0]
    k = T.shape[1]
    return W[:k].T, W[k:].T


def judge(models, val, tests, stride):
    res = {}
    for label, m in models.items():
        t0 = time.perf_counter()
        r = {name: m.errors(d, H, stride) for name, d in tests.items()}
        r["val_mse_full"], r["val_mse_second_half"] = m.val_mse(val)
        r["rho"] = float(np.abs(np.linalg.eigvals(m.A)).max())
        res[label] = r
        print(f"  {label:42s} " + "  ".join(f"{n}: " + " ".join(f"{v:.4g}" for v in r[n]) for n in tests)
              + f"  val {r['val_mse_full']:.4g} ({r['val_mse_second_half']:.4g}) rho {r['rho']:.5f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return res


def variants(model, train, val, rbf_lift):
    lift, A, B, C = deep_linear(model)
    x_std = np.asarray(model.to_lifted().x_std)
    angles = list(model.data_angles)
    out = {"trained": Linear(lift, A, B, C, x_std, angles)}
    for ridge in (1e-8, 1e-6, 1e-4):
        rm = ls_refit(model, train, keep_eigen_form=False, ridge=ridge)
        lm = rm.to_lifted()
        out[f"refit ridge {ridge:g}"] = Linear(lift, np.asarray(lm.A), np.asarray(lm.B), C, x_std, angles)
        if ridge == 1e-8:
            out["refit rho"] = free_spectral_radius(rm)
    Ar, Br = out["refit ridge 1e-08"].A, out["refit ridge 1e-08"].B
    out["mean of trained and refit A, B"] = Linear(lift, (A + Ar) / 2, (B + Br) / 2, C, x_std, angles)
    # the least-squares refit pulled towards the trained [A B]: min |Z W - T|^2 + lam tr(G)/p |W - W_trained|^2
    Yt = [lift(x) for x in train.x_list]
    Z = np.concatenate([np.hstack([y[:-1], u]) for y, u in zip(Yt, train.u_list)])
    T = np.concatenate([y[1:] for y in Yt])
    G, k = Z.T @ Z, A.shape[0]
    W0 = np.vstack([A.T, B.T])
    for lam in (1e-5, 1e-4, 1e-3, 1e-2, 1e-1):
        reg = lam * np.trace(G) / len(G)
        W = np.linalg.solve(G + reg * np.eye(len(G)), Z.T @ T + reg * W0)
        out[f"refit towards trained, lam {lam:g}"] = Linear(lift, W[:k].T, W[k:].T, C, x_std, angles)
    # a floor on the slow modes: K's real eigenvalues and complex radii above 0.99 set to 1
    net, Af = model.net, A.copy()
    off, r = (model.nx if model.include_state else 0), net.num_real
    for j in range(r):
        if Af[off + j, off + j] > 0.99:
            Af[off + j, off + j] = 1.0
    for p in range(net.num_complex_pairs):
        i = off + r + 2 * p
        mu = np.hypot(Af[i, i], Af[i, i + 1])
        if mu > 0.99:
            Af[i:i + 2, i:i + 2] /= mu
    out["trained, slow modes of K set to modulus 1"] = Linear(lift, Af, B, C, x_std, angles)
    # augmented: [x, learned features, RBF(100)] in physical units, [A B] by least squares
    aug = lambda X: np.hstack([np.asarray(X, float), lift(X)[:, model.nx:] if model.include_state else lift(X),
                               rbf_lift(X)[:, model.nx:]])
    Yall = [aug(x) for x in train.x_list]
    Aa, Ba = lstsq_fit(Yall, train)
    k = Aa.shape[0]
    Ca = np.zeros((model.nx, k)); Ca[:, :model.nx] = np.eye(model.nx)
    out["refit on [x, learned, RBF(100)]"] = Linear(aug, Aa, Ba, Ca, x_std, angles)
    return out


def main():
    name = sys.argv[1]
    args = sys.argv[2:]
    plant = args[args.index("--plant") + 1] if "--plant" in args else "vanderpol"
    model_kw = json.loads(args[args.index("--model-kw") + 1]) if "--model-kw" in args else {}
    opts = json.loads(args[0]) if args and not args[0].startswith("--") else {}
    folder = OUT / name
    folder.mkdir(parents=True, exist_ok=True)
    train, val, tests, stride = data_for(plant)
    print(f"{name} on {plant}: train {train.n_samples} samples, val {val.n_samples}", flush=True)
    rbf = kp.EDMD(kp.dictionaries.ThinPlateRBF(100, seed=0)).fit(train)
    rbf_lift = lambda X: rbf.lift(np.asarray(X, float))
    x_std = np.asarray(rbf.x_std) if getattr(rbf, "x_std", None) is not None else train.scaling().x_std
    record = {"name": name, "plant": plant, "opts": opts, "model_kw": model_kw}
    if "--eval-only" in args:
        model = kp.DeepKoopman.load(folder / "model")
        record["train"] = json.loads((folder / "result.json").read_text()).get("train")
    else:
        load0 = os.getloadavg()
        t0 = time.perf_counter()
        model = kp.DeepKoopman(train.nx, train.nu, num_real=4, num_complex_pairs=4, **model_kw)
        model.fit(train, val, **{"refit": False, **opts})
        seconds = time.perf_counter() - t0
        load1 = os.getloadavg()
        model.save(folder / "model")
        info = {k: v for k, v in model.fit_info.items() if isinstance(v, (int, float, str, type(None)))}
        record["train"] = {"seconds": seconds, "load_before": load0, "load_after": load1, "fit_info": info,
                           "history": [{"epoch": h["epoch"], "val_rollout": h["val_rollout"],
                                        "val": h["val"]["unregularised"], "lin": h["val"]["lin"]}
                                       for h in model.history]}
        print(f"trained in {seconds:.0f} s, {info['epochs_run']} epochs, best {info['best_epoch']}, stopped "
              f"{info['stopped']}; load {load0[0]:.1f} -> {load1[0]:.1f}", flush=True)
    models = {"RBF(100) EDMD": Linear(rbf_lift, np.asarray(rbf.A), np.asarray(rbf.B), np.asarray(rbf.C), x_std,
                                      list(rbf.angles or []))}
    vs = variants(model, train, val, rbf_lift)
    refit_rho = vs.pop("refit rho")
    models.update(vs)
    res = judge(models, val, tests, stride)
    # fit's refit="auto" rule: the refit when its validation rollout error is not larger and within rho_max
    auto = res["refit ridge 1e-08"]["val_mse_full"] <= res["trained"]["val_mse_full"] and refit_rho <= 1 + 1e-9
    record.update(results=res, refit_rho=refit_rho, auto_keeps_refit=bool(auto))
    print(f"refit='auto' would keep the refit: {auto} (free rho {refit_rho:.5f})", flush=True)
    (folder / "result.json").write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
