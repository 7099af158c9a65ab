"""Learning with defaults: DMDc, Polynomial EDMD, RBF EDMD and Deep Koopman on five plants.

    nice -n 10 .venv/bin/python benchmarks/learning.py --plant vanderpol [--out runs/learning]
    .venv/bin/python benchmarks/learning.py --table [--out runs/learning]

Each plant gets about 200,000 samples, split 90/10 into training and validation runs by
trajectory: random piecewise-constant inputs (``kp.data.random_excitation`` at its defaults but
for the ranges) in 500 runs of 400 steps, so that the validation runs cover the 300-step
horizon judged; the Van der Pol oscillator also in the issue's 1,000 runs of 200 steps
(``vanderpol``; ``vanderpol_400`` is the 500 x 400 one); the Dubins car in 200 Bezier
trajectories of 1,000 points (``kp.data.dubins_bezier``). The test set comes from the same
generator with another seed: 50 runs of 300 steps (10 Bezier trajectories). Every model is left
at its defaults:

- DMDc: ``EDMD(Identity())``; Polynomial EDMD: ``EDMD(Polynomial(3))``; RBF EDMD:
  ``EDMD(ThinPlateRBF(100, seed=0))`` (the issue's baseline), fitted on the training runs;
- Deep Koopman: ``DeepKoopman(nx, nu, num_real=4, num_complex_pairs=4).fit(train, val)``: the
  lifted size the issue's user chose, everything else (stability, shifts, selection, refit, time
  budget, threads) at its default.

The figure is ``prediction_errors``' relative error (the Frobenius norm of the open-loop errors
over that of the true states, angle errors wrapped) at 1, 10, 100 and 300 steps over every
test window (starts every 10 steps; every 100 on the Dubins car's 1,000-point trajectories), an
overflowing prediction counted as diverged. The Van der Pol oscillator is also judged on the
issue's own test: 50 starts in [-1, 1]^2 under a square-wave input (+-1, switching every 30
steps). Two plants are written here, not shipped by koopoc: a damped double-well Duffing
oscillator and a two-link arm in a vertical plane, both ``kp.Plant`` CasADi models.

Run plant by plant (``--plant NAME``, results to ``<out>/<name>.json``); ``--table`` prints the
markdown table of the results saved so far.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import casadi as ca
import numpy as np

import koopoc as kp
from koopoc.koopman.evaluate import open_loop_errors

HORIZONS = (1, 10, 100, 300)


def duffing(dt=0.05):
    """x'' + 0.5 x' - x + x^3 = u: two wells at x = +-1, a hump at 0."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    xdot = ca.vertcat(x[1], -0.5 * x[1] + x[0] - x[0] ** 3 + u[0])
    return kp.Plant(xdot, dt, x=x, u=u, state_names=("q", "qdot"), input_names=("u",), u_min=-1.0, u_max=1.0,
                    name="duffing")


def two_link_arm(dt=0.01):
    """A planar two-link arm in a vertical plane (q = 0 hanging), joint torques, viscous damping.

    Links of 1 kg and 0.5 m with their centres of mass at mid-length, I = m l^2 / 12; the mass
    matrix and Coriolis terms of the standard double pendulum; damping 0.5 N m s on each joint,
    torques within +-1 N m.
    """
    m1 = m2 = 1.0
    l1 = l2 = 0.5
    c1, c2 = l1 / 2, l2 / 2
    I1, I2 = m1 * l1 ** 2 / 12, m2 * l2 ** 2 / 12
    g, b = 9.81, 0.5
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    q1, q2, w1, w2 = x[0], x[1], x[2], x[3]
    a = I1 + I2 + m1 * c1 ** 2 + m2 * (l1 ** 2 + c2 ** 2)
    bb, d = m2 * l1 * c2, I2 + m2 * c2 ** 2
    M = ca.vertcat(ca.horzcat(a + 2 * bb * ca.cos(q2), d + bb * ca.cos(q2)), ca.horzcat(d + bb * ca.cos(q2), d))
    h = bb * ca.sin(q2)
    coriolis = ca.vertcat(-h * w2 * (2 * w1 + w2), h * w1 ** 2)
    gravity = ca.vertcat((m1 * c1 + m2 * l1) * g * ca.sin(q1) + m2 * c2 * g * ca.sin(q1 + q2),
                         m2 * c2 * g * ca.sin(q1 + q2))
    qdd = ca.solve(M, u - coriolis - gravity - b * ca.vertcat(w1, w2))
    return kp.Plant(ca.vertcat(w1, w2, qdd), dt, x=x, u=u, state_names=("q1", "q2", "w1", "w2"),
                    input_names=("tau1", "tau2"), u_min=[-1.0, -1.0], u_max=[1.0, 1.0], angles=("q1", "q2"),
                    name="two_link_arm")


def excitation(plant, low, high, u_low=None, u_high=None):
    def make(n_traj, n_steps, seed):
        return kp.data.random_excitation(plant, n_traj, n_steps, x0_low=low, x0_high=high, u_low=u_low,
                                         u_high=u_high, seed=seed)
    return make


def dubins_data(n_traj, n_steps, seed):
    return kp.data.dubins_bezier(kp.plants.DubinsCar(), n_traj=n_traj, n_points=n_steps + 1, seed=seed)


# make(n_traj, n_steps, seed); train: (n_traj, n_steps) of the training and validation data;
# test: of the test data; stride: between test windows
PLANTS = {
    "dubins": dict(make=dubins_data, train=(200, 999), test=(10, 999), stride=100),
    "cartpole": dict(make=excitation(kp.plants.CartPole(), [-0.8, -1, -np.pi, -7], [0.8, 1, np.pi, 7])),
    "vanderpol": dict(make=excitation(kp.plants.VanDerPol(), -1, 1, -1, 1), train=(1000, 200)),
    "vanderpol_400": dict(make=excitation(kp.plants.VanDerPol(), -1, 1, -1, 1)),
    "duffing": dict(make=excitation(duffing(), -2, 2)),
    "two_link_arm": dict(make=excitation(two_link_arm(), [-1, -1, -1, -1], [1, 1, 1, 1])),
}


def square_wave_test():
    """The issue's test: 50 starts in [-1, 1]^2, u = +-1 switching every 30 steps, 300 steps."""
    plant = kp.plants.VanDerPol()
    x0 = np.random.default_rng(1).uniform(-1, 1, (50, 2))
    U = np.tile(((-1.0) ** np.round(np.arange(300) / 30))[None, :, None], (50, 1, 1))
    return kp.Trajectories.from_plant(plant, plant.simulate(x0, U), U)


def run(name: str, smoke: bool = False) -> dict:
    spec = PLANTS[name]
    t0 = time.perf_counter()
    (n_traj, n_steps), (n_test, test_steps) = spec.get("train", (500, 400)), spec.get("test", (50, 300))
    if smoke:     # a check that the script runs: a tenth of the runs, a 20 s training budget
        n_traj, n_test = max(n_traj // 10, 10), max(n_test // 5, 2)
    data = spec["make"](n_traj, n_steps, 0)
    train, val = data.split((0.9, 0.1), seed=0)
    tests = {"test": spec["make"](n_test, test_steps, 1)}
    if name.startswith("vanderpol"):
        tests["square wave"] = square_wave_test()
    stride = spec.get("stride", 10)
    out = {"plant": name, "samples": {"train": int(train.n_samples), "val": int(val.n_samples)},
           "data_time_s": time.perf_counter() - t0, "models": {}, "load_before": os.getloadavg()}
    D = kp.dictionaries
    candidates = {"DMDc": lambda: kp.EDMD(D.Identity()).fit(train),
                  "Polynomial(3) EDMD": lambda: kp.EDMD(D.Polynomial(3)).fit(train),
                  "RBF(100) EDMD": lambda: kp.EDMD(D.ThinPlateRBF(100, seed=0)).fit(train)}

    def deep():
        model = kp.DeepKoopman(train.nx, train.nu, num_real=4, num_complex_pairs=4)
        model.fit(train, val, **({"time_limit": 20.0} if smoke else {}))
        info = {k: v for k, v in model.fit_info.items() if isinstance(v, (int, float, str, type(None)))}
        info["refit_kept"] = model.fit_info.get("refit", {}).get("kept")
        info["spectral_radius"] = float(np.abs(model.eigenvalues()).max())
        return model.to_lifted(), info

    candidates["Deep Koopman"] = deep
    for label, make in candidates.items():
        start = time.perf_counter()
        made = make()
        model, info = made if isinstance(made, tuple) else (made, {})
        seconds = time.perf_counter() - start
        errors = {}
        for test_name, test in tests.items():
            e = open_loop_errors(model, test, HORIZONS, stride)
            errors[test_name] = {key: e[key] for key in ("relative", "diverged_at", "n_windows")}
        out["models"][label] = {"train_time_s": seconds, "k": int(model.k), "errors": errors, "info": info}
        print(f"{name}: {label}: {seconds:.0f} s, relative error at {HORIZONS}: "
              + ", ".join(f"{v:.3g}" for v in errors["test"]["relative"]), flush=True)
    out["load_after"] = os.getloadavg()
    out["cpus"] = os.cpu_count()
    return out


def table(results: list[dict]) -> str:
    def fmt(v):
        return "diverged" if not np.isfinite(v) else f"{v:.3g}"

    rows = ["| plant | test | model | " + " | ".join(f"{h} step" + ("s" if h > 1 else "") for h in HORIZONS)
            + " | training [s] |", "|---" * (len(HORIZONS) + 4) + "|"]
    for r in results:
        for test_name in next(iter(r["models"].values()))["errors"]:
            for label, m in r["models"].items():
                rel = m["errors"][test_name]["relative"]
                rows.append(f"| {r['plant']} | {test_name} | {label} | " + " | ".join(fmt(v) for v in rel)
                            + f" | {m['train_time_s']:.0f} |")
    return "\n".join(rows)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", choices=sorted(PLANTS), action="append", help="run this plant (repeatable)")
    parser.add_argument("--table", action="store_true", help="print the table of the saved results")
    parser.add_argument("--out", default="runs/learning", help="folder of the per-plant results")
    parser.add_argument("--smoke", action="store_true", help="small sizes and a 20 s budget: does it run")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in args.plant or []:
        result = run(name, smoke=args.smoke)
        (out / f"{name}.json").write_text(json.dumps(result, indent=1))
    if args.table or not args.plant:
        results = [json.loads((out / f"{n}.json").read_text()) for n in PLANTS if (out / f"{n}.json").exists()]
        print(table(results))


if __name__ == "__main__":
    main()
