"""Plants koopoc does not ship, learned and controlled through the public API with default settings.

    nice -n 5 .venv/bin/python benchmarks/new_plants.py [--plant pendulum-v1] [--out runs/new_plants]
    .venv/bin/python benchmarks/new_plants.py --table [--out runs/new_plants]

The issue's bar: "on a new plant of 2-4 states, the default settings learn a model good enough for
its closed-loop task within 5 minutes on 2 cores". Two plants, three closed-loop tasks:

- ``pendulum-v1``: gymnasium's Pendulum-v1 through ``kp.plants.Gymnasium`` (a black box: only
  env.step; its internal state [th, thdot], th = 0 upright, an angle, |u| <= 2, dt = 0.05 s;
  with 15 sin th against 3 u it can hold itself still only within 0.41 rad of upright). Task:
  from six seeded tilted starts (|th| <= 0.3 rad, |thdot| <= 0.5 rad/s), |th| < 0.05 rad over the
  last second of 5 s. Data: 1,000 runs of 1 s from within 0.6 rad of upright.
- ``pendulum-v1-swingup``: the same plant, the environment's own task: from six seeded starts
  hanging (within 0.3 rad of th = pi), swing up and hold, |th| < 0.05 rad (wrapped) over the last
  second of 10 s. The torque is too weak to lift it directly: it must swing. Data: 500 runs of
  5 s from anywhere on the circle (|thdot| <= 8, the environment's own limit).
- ``duffing``: the damped double-well Duffing oscillator of ``benchmarks/learning.py``
  (x'' + 0.5 x' - x + x^3 = u, |u| <= 1, dt = 0.05 s). Task: from six seeded starts in the left
  well, over the hump into the right well, |q - 1| < 0.05 over the last 2 s of 10 s.

For each: data from ``kp.data.random_excitation`` at its defaults (piecewise-constant inputs held
10 steps, the plant's whole input range) but for the number and length of the runs and the box
of starts, chosen for the task; split 90/10 by trajectory (seed 0). Models:

- Deep Koopman: ``kp.DeepKoopman(nx, nu).fit(train, val)`` (its default lifted size is 4 real
  eigenvalues and 4 complex pairs, the size benchmarks/learning.py runs at). Everything else (epochs, early stopping, the 480 s time budget, the refit, threads) is left at
  its default. Its wall time is the figure against the bar.
- RBF EDMD: ``kp.EDMD(kp.dictionaries.ThinPlateRBF(100, seed=0)).fit(train)``.

Each drives ``kp.KoopmanMPC(model, N, Q, R, plant=plant)`` (the plant's input bounds, every other
option at its default: one QP a step on the lifted predictor) in ``kp.simulate`` from the task's
starts. With ``--relifted`` a third row, not at the defaults: the controller of record of the
shipped mountain car and cart-pole problems, on the same trained lift: its bilinear refit
(``deep.refit(train, input_form="bilinear", keep_eigen_form=False)``, least squares, seconds)
with the re-lifted prediction and three QPs a step (``prediction="relifted", sqp_iterations=3``),
the same cost. The table gives the training (or fitting) wall time, the cases passed, the settling
times of the passed cases and the median of the cases' MPC step p50. Wall times depend on the
machine's load, which is recorded (``os.getloadavg``) before and after each training.

Run plant by plant (``--plant NAME``, results to ``<out>/<name>.json``); ``--table`` prints the
table of the results saved so far.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

import koopoc as kp

sys.path.insert(0, str(Path(__file__).resolve().parent))
from learning import duffing  # noqa: E402  (the plant as benchmarks/learning.py writes it)

TRAIN_SHARE = 0.9
N_STARTS = 6


def pendulum_v1():
    return kp.plants.Gymnasium("Pendulum-v1", state="internal", state_names=("th", "thdot"), input_names=("torque",),
                               angles=("th",), seed=0)


# name: plant, data (random_excitation's run counts and start box), MPC (horizon, Q, R), task
# (starts box drawn with seed 1, target, judged tolerance, judged final seconds, run length in steps)
PLANTS = {
    "pendulum-v1": dict(plant=pendulum_v1, n_traj=1000, n_steps=20, x0_low=[-0.6, -1.5], x0_high=[0.6, 1.5],
                        horizon=20, Q=[10.0, 0.0], R=1e-2,
                        start_low=[-0.3, -0.5], start_high=[0.3, 0.5], target=[0.0, 0.0], tolerance=[0.05, np.inf],
                        judged_s=1.0, steps=100),
    "duffing": dict(plant=duffing, n_traj=500, n_steps=100, x0_low=[-1.5, -1.0], x0_high=[1.5, 1.0],
                    horizon=40, Q=[10.0, 1.0], R=1e-2,
                    start_low=[-1.3, -0.3], start_high=[-0.7, 0.3], target=[1.0, 0.0], tolerance=[0.05, np.inf],
                    judged_s=2.0, steps=200),
    "pendulum-v1-swingup": dict(plant=pendulum_v1, n_traj=500, n_steps=100, x0_low=[-np.pi, -8.0],
                                x0_high=[np.pi, 8.0], horizon=60, Q=[10.0, 0.1], R=1e-3,
                                start_low=[np.pi - 0.3, -0.5], start_high=[np.pi + 0.3, 0.5], target=[0.0, 0.0],
                                tolerance=[0.05, np.inf], judged_s=1.0, steps=200),
}


def _load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def run(name: str, relifted: bool = False) -> dict:
    spec = PLANTS[name]
    plant = spec["plant"]()
    data = kp.data.random_excitation(plant, spec["n_traj"], spec["n_steps"], x0_low=spec["x0_low"],
                                     x0_high=spec["x0_high"], seed=0)
    train, val = data.split((TRAIN_SHARE, 1 - TRAIN_SHARE), seed=0)
    rng = np.random.default_rng(1)
    starts = rng.uniform(spec["start_low"], spec["start_high"], size=(N_STARTS, plant.nx))
    reference = np.tile(spec["target"], (spec["steps"] + 1, 1))
    out = {"plant": name, "nx": plant.nx, "nu": plant.nu, "dt": plant.dt, "train_runs": len(train),
           "val_runs": len(val), "samples": int(data.n_samples), "cpu_count": os.cpu_count(), "models": {}}
    print(f"{name}: {len(train)} + {len(val)} runs of {spec['n_steps']} steps ({data.n_samples} transitions), "
          f"load {_load()}", flush=True)
    learners = {
        "Deep Koopman": lambda: kp.DeepKoopman(plant.nx, plant.nu).fit(train, val),
        "RBF EDMD": lambda: kp.EDMD(kp.dictionaries.ThinPlateRBF(100, seed=0)).fit(train),
    }
    if relifted:
        learners["Deep Koopman, bilinear refit, re-lifted, 3 QPs"] = \
            lambda: deep.refit(train, input_form="bilinear", keep_eigen_form=False)
    for label, learn in learners.items():
        load_before, t0 = _load(), time.perf_counter()
        model = learn()
        seconds = time.perf_counter() - t0
        if label == "Deep Koopman":
            deep = model
        entry = {"train_s": seconds, "load_before": load_before, "load_after": _load()}
        info = getattr(model, "fit_info", None) if label == "Deep Koopman" else None
        if info:
            entry["stopped"] = info.get("stopped")
            entry["epochs_run"] = info.get("epochs_run")
            entry["best_epoch"] = info.get("best_epoch")
        print(f"  {label}: {seconds:.1f} s, load {load_before} -> {entry['load_after']}"
              + (f", stopped by {entry['stopped']} after {entry['epochs_run']} epochs" if info else ""), flush=True)
        options = dict(prediction="relifted", sqp_iterations=3) if "re-lifted" in label else {}
        mpc = kp.KoopmanMPC(model, spec["horizon"], Q=spec["Q"], R=spec["R"], plant=plant, **options)
        cases = []
        for x0 in starts:
            res = kp.simulate(plant, mpc, x0, reference)
            ok = bool(res.holds_over_last(spec["tolerance"], spec["judged_s"]) and not res.diverged
                      and res.metrics["failed_solves"] == 0)
            cases.append({"x0": x0.tolist(), "passed": ok, "settling_s": res.settling_time(spec["tolerance"]),
                          "step_ms_p50": res.metrics["solve_ms_p50"], "final": res.x[-1].tolist()})
            print(f"    from {np.round(x0, 3).tolist()}: {'pass' if ok else 'FAIL'}, settled "
                  f"{res.settling_time(spec['tolerance']):.2f} s, ends at {np.round(res.x[-1], 3).tolist()}, "
                  f"step p50 {res.metrics['solve_ms_p50']:.2f} ms", flush=True)
        entry["cases"] = cases
        out["models"][label] = entry
    return out


def table(results: list[dict]) -> str:
    lines = ["| plant | model | training [s] | load before -> after | cases passed | settled [s] | MPC step p50 [ms] |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        for label, m in r["models"].items():
            passed = [c for c in m["cases"] if c["passed"]]
            settled = [c["settling_s"] for c in passed]
            span = f"{min(settled):.2f}-{max(settled):.2f}" if settled else "-"
            step = float(np.median([c["step_ms_p50"] for c in m["cases"]]))
            stop = f" ({m['stopped']}, {m['epochs_run']} epochs)" if m.get("stopped") else ""
            stop = " (the refit; the lift's training above)" if "refit" in label else stop
            lines.append(f"| {r['plant']} | {label} | {m['train_s']:.1f}{stop} | {m['load_before'][0]} -> "
                         f"{m['load_after'][0]} | {len(passed)} of {len(m['cases'])} | {span} | {step:.2f} |")
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", choices=sorted(PLANTS), action="append",
                        help="run this plant (repeatable; default all)")
    parser.add_argument("--out", default="runs/new_plants", help="folder of the results (one JSON a plant)")
    parser.add_argument("--table", action="store_true", help="print the table of the saved results and stop")
    parser.add_argument("--relifted", action="store_true",
                        help="also the bilinear refit of the trained lift, re-lifted, three QPs a step (not a default)")
    args = parser.parse_args()
    out = Path(args.out)
    if not args.table:
        out.mkdir(parents=True, exist_ok=True)
        for name in args.plant or sorted(PLANTS):
            result = run(name, args.relifted)
            (out / f"{name}.json").write_text(json.dumps(result, indent=1))
    saved = [json.loads(p.read_text()) for p in sorted(out.glob("*.json"))]
    print(table(saved))


if __name__ == "__main__":
    main()
