"""EDMD fit time and open-loop prediction error on the Dubins data, against the former fit route;
and the thin-plate RBF's distance scaling (``standardize``) measured on three plants.

    .venv/bin/python benchmarks/edmd_fit.py [--repeats 5] [--old-repeats 3] [--rbf-centers 100]
    .venv/bin/python benchmarks/edmd_fit.py --rbf-study [--seeds 3]

Data: ``kp.data.dubins_bezier(n_traj=70, n_points=1000, seed=0)`` split (0.8, 0.1, 0.1) with
seed 0 (55,944 training transitions). Each fit is the whole ``EDMD(dictionary).fit(train)``,
timed as the median over repeats, once with the BLAS threads as they are (OpenBLAS starts one per
core) and once inside ``threadpoolctl.threadpool_limits(1, "blas")``, the two alternating within
each repeat so that both see the same machine load. Prediction errors are
``koopoc.koopman.evaluate.prediction_errors`` on the test split (MAE over windows and states, in
physical units, the heading error wrapped).

"old route" is the fit as it was before the numpy features and the Gram solve, run in the same
process: the same ``EDMD.fit`` with the lift evaluated through the dictionary's CasADi Function
(``map``) and the regression through ``numpy.linalg.lstsq`` on the column-scaled tall matrix,
at whatever BLAS threads are set. Its last column is the largest difference between the two
routes' [A B], relative to the largest entry.

``--rbf-study`` fits ThinPlateRBF with and without ``standardize`` on the Dubins data, a forced
Van der Pol oscillator and the cart-pole (random excitation), for several centre counts and
centre seeds, and prints the median MAE and standardized RMSE at 1, 10 and 50 steps; then the
closed-loop tracking MAE of Koopman MPC on ThinPlateRBF(50) EDMD of either kind on five Dubins
test trajectories.
"""
from __future__ import annotations

import argparse
import contextlib
import time
from unittest import mock

import numpy as np
from threadpoolctl import threadpool_limits

import koopoc as kp
from koopoc.app.report import plain_table
from koopoc.koopman import edmd as edmd_module
from koopoc.koopman.evaluate import prediction_errors

HORIZONS = (1, 10, 50)


def dubins_split():
    data = kp.data.dubins_bezier(n_traj=70, n_points=1000, seed=0)
    return data.split((0.8, 0.1, 0.1), seed=0)


def old_least_squares(Z, T, regularization=0.0):
    """The former solve: SVD-based lstsq on the column-scaled (stacked) tall system."""
    Z, T = np.asarray(Z, dtype=float), np.asarray(T, dtype=float)
    norms = np.linalg.norm(Z, axis=0)
    norms = np.where(norms > 0, norms, 1.0)
    Zs = Z / norms
    if regularization > 0:
        Zs = np.vstack([Zs, np.diag(np.sqrt(regularization) / norms)])
        T = np.vstack([T, np.zeros((Z.shape[1], T.shape[1]))])
    Ws, _, rank, _ = np.linalg.lstsq(Zs, T, rcond=None)
    return Ws / norms[:, None], int(rank)


def old_features(self, X, k):
    """The former lift: the dictionary's CasADi Function mapped over the states."""
    return np.asarray(self.lift_function(X.shape[1]).map(X.shape[0])(X.T)).T


@contextlib.contextmanager
def old_route():
    with mock.patch.object(edmd_module, "least_squares", old_least_squares), \
            mock.patch.object(edmd_module.EDMD, "_features", old_features), \
            mock.patch.object(edmd_module, "one_blas_thread", contextlib.nullcontext):
        yield


def timed_fits(make, train, repeats, route):
    """(median s with the default threads, median s with one BLAS thread, the last model)."""
    times = {None: [], 1: []}
    model = None
    for _ in range(repeats):
        for limit in (None, 1):
            with route(), threadpool_limits(limits=limit, user_api="blas"):
                start = time.perf_counter()
                model = kp.EDMD(make()).fit(train)
                times[limit].append(time.perf_counter() - start)
    return float(np.median(times[None])), float(np.median(times[1])), model


def fit_table(args):
    train, _, test = dubins_split()
    cases = [("DMDc (Identity)", lambda: kp.dictionaries.Identity()),
             ("Polynomial(3)", lambda: kp.dictionaries.Polynomial(3)),
             (f"ThinPlateRBF({args.rbf_centers})", lambda: kp.dictionaries.ThinPlateRBF(args.rbf_centers))]
    kp.EDMD(kp.dictionaries.Polynomial(2)).fit(train[:2])   # imports and first-call costs out of the timings
    rows = [("dictionary", "route", "fit, default threads", "fit, 1 BLAS thread", "default / 1 thread",
             *(f"MAE {h} steps" for h in HORIZONS), "max |d[A B]| / max |[A B]|")]
    for name, make in cases:
        got = {}
        for label, route, repeats in (("koopoc", contextlib.nullcontext, args.repeats),
                                      ("old route", old_route, args.old_repeats)):
            t_default, t_one, model = timed_fits(make, train, repeats, route)
            errs = prediction_errors(model, test, horizons=HORIZONS)
            got[label] = (t_default, t_one, model, errs)
        AB_old = np.hstack([got["old route"][2].A, got["old route"][2].B])
        for label, (t_default, t_one, model, errs) in got.items():
            diff = np.abs(np.hstack([model.A, model.B]) - AB_old).max() / np.abs(AB_old).max()
            rows.append((name, label, f"{t_default * 1e3:.1f} ms", f"{t_one * 1e3:.1f} ms", f"{t_default / t_one:.2f}",
                         *(f"{e:.3e}" for e in errs["mae"]), "-" if label == "old route" else f"{diff:.1e}"))
        speed = got["old route"][0] / got["koopoc"][0], got["old route"][1] / got["koopoc"][1]
        rows.append((name, "old / koopoc", f"{speed[0]:.1f}x", f"{speed[1]:.1f}x", "", "", "", "", ""))
    print(f"EDMD fit on {train.n_samples} Dubins transitions; medians of {args.repeats} (koopoc) and "
          f"{args.old_repeats} (old route) fits\n")
    print(plain_table(rows))


def study_data():
    dubins = dubins_split()
    vdp = kp.plants.VanDerPol(dt=0.02, u_min=-2.0, u_max=2.0)
    vdp_data = kp.data.random_excitation(vdp, 100, 200, x0_low=[-1.5, -1.5], x0_high=[1.5, 1.5], hold=10, seed=0)
    pole = kp.plants.CartPole(dt=0.05)
    pole_data = kp.data.random_excitation(pole, 400, 60, x0_low=[-0.5, -1, -np.pi, -5], x0_high=[0.5, 1, np.pi, 5],
                                          hold=5, seed=0)
    return [("Dubins (bezier, 70 x 1000, dt 0.01)", dubins),
            ("Van der Pol (100 x 200, dt 0.02)", vdp_data.split((0.8, 0.1, 0.1), seed=0)),
            ("cart-pole (400 x 60, dt 0.05)", pole_data.split((0.8, 0.1, 0.1), seed=0))]


def rbf_study(args):
    rows = [("plant", "n_centers", "standardize", *(f"MAE {h}" for h in HORIZONS),
             *(f"std. RMSE {h}" for h in HORIZONS), "MAE 10: std / raw")]
    for plant, (train, _, test) in study_data():
        for n in (25, 50, 100):
            mae10 = {}
            for standardize in (True, False):
                errs = [prediction_errors(kp.EDMD(kp.dictionaries.ThinPlateRBF(n, seed=s, standardize=standardize))
                                          .fit(train), test, horizons=HORIZONS) for s in range(args.seeds)]
                mae = np.median([e["mae"] for e in errs], axis=0)
                srmse = np.median([e["rmse_standardized"] for e in errs], axis=0)
                mae10[standardize] = mae[1]
                rows.append((plant, str(n), str(standardize), *(f"{v:.2e}" for v in mae), *(f"{v:.2e}" for v in srmse),
                             f"{mae10[True] / mae10[False]:.2f}" if not standardize else ""))
    print(f"ThinPlateRBF, centres in the data's bounding box; medians over {args.seeds} centre seeds; test split\n")
    print(plain_table(rows))

    train, _, test = study_data()[0][1]
    car = kp.plants.DubinsCar(dt=0.01)
    loop = [("standardize", *(f"reference {i}" for i in range(5)), "median")]
    for standardize in (True, False):
        model = kp.EDMD(kp.dictionaries.ThinPlateRBF(50, seed=0, standardize=standardize)).fit(train)
        maes = []
        for i in range(5):
            x_ref, u_ref = test[i]
            mpc = kp.KoopmanMPC(model, 20, [100.0, 100.0, 10.0, 10.0], [1e-2, 1e-2])
            maes.append(kp.simulate(car, mpc, x_ref[0], x_ref, u_reference=u_ref).metrics["mae"])
        loop.append((str(standardize), *(f"{m:.2e}" for m in maes), f"{np.median(maes):.2e}"))
    print("\nClosed loop: KoopmanMPC (N = 20) on ThinPlateRBF(50, seed=0) EDMD tracking the first five Dubins "
          "test trajectories, tracking MAE\n")
    print(plain_table(loop))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--old-repeats", type=int, default=3)
    parser.add_argument("--rbf-centers", type=int, default=100)
    parser.add_argument("--rbf-study", action="store_true")
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args()
    rbf_study(args) if args.rbf_study else fit_table(args)


if __name__ == "__main__":
    main()
