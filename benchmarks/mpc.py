"""Koopman MPC step latency: each QP solver, the same QP through Opti, NMPC; scaling with the lifted
dimension and the horizon. All figures from one run, on one held-out Dubins trajectory.

    .venv/bin/python benchmarks/mpc.py [--model models/dubins] [--steps 300]

Latency is the wall time of the whole controller call as the closed loop sees it (lift + QP +
Python overhead), median and p95 over the steps of a closed-loop run. Without ``--model`` (or when
the folder does not exist) the lifted model is Polynomial(3) EDMD fitted on the training split.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

import koopoc as kp
from koopoc.koopman.dictionaries import Polynomial, ThinPlateRBF
from koopoc.koopman.edmd import EDMD
from koopoc.report import plain_table

Q, R = [100.0, 100.0, 10.0, 10.0], [1e-2, 1e-2]


class Timed:
    """Wraps a controller and records the wall time of each whole call."""

    def __init__(self, controller, call=None):
        self.controller, self.call, self.times = controller, call or controller, []
        self.horizon = controller.horizon

    @property
    def stats(self):
        return getattr(self.controller, "stats", None)

    def reset(self):
        self.controller.reset()

    def __call__(self, x, reference, u_reference=None):
        start = time.perf_counter()
        u = self.call(x, reference, u_reference)
        self.times.append(time.perf_counter() - start)
        return u


def latency(plant, controller, x_ref, u_ref, steps, call=None):
    timed = Timed(controller, call)
    res = kp.simulate(plant, timed, x_ref[0], x_ref, steps=steps, u_reference=u_ref)
    t = np.array(timed.times) * 1e3
    return float(np.median(t)), float(np.percentile(t, 95)), res.metrics["failed_solves"], res.metrics["mae"]


def latency_along(controller, x_ref, u_ref, steps):
    """Median call time evaluated at the reference's own states (no closed loop, so a model that
    would drift cannot change what is timed)."""
    N, times = controller.horizon, []
    for k in range(steps):
        start = time.perf_counter()
        controller(x_ref[k], x_ref[k: k + N + 1], u_ref[k: k + N])
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e3)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="models/dubins")
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()

    car = kp.plants.DubinsCar(dt=0.01)
    data = kp.data.dubins_bezier(car, n_traj=70, n_points=1000, seed=0)
    train, _, test = data.split((0.8, 0.1, 0.1), seed=0)
    x_ref, u_ref = test[0]
    if Path(args.model, "model.json").exists():
        model, model_name = kp.load(args.model), args.model
    else:
        model, model_name = EDMD(Polynomial(3)).fit(train), "Polynomial(3) EDMD"
    N, steps = 20, args.steps
    print(f"model: {model_name}, lifted dimension {model.k}, horizon N={N}, {steps} closed-loop steps\n")

    rows = []
    for solver in ("daqp", "osqp", "qpoases"):
        mpc = kp.KoopmanMPC(model, N, Q, R, solver=solver)
        rows.append((f"KoopmanMPC {solver}", *latency(car, mpc, x_ref, u_ref, steps)))
    mpc = kp.KoopmanMPC(model, N, Q, R, solver="daqp")
    opti_steps = min(steps, 60)
    rows.append(("same QP through Opti each step (daqp)",
                 *latency(car, mpc, x_ref, u_ref, opti_steps, call=mpc.solve_with_opti)))
    rows.append(("NMPC (IPOPT, true model)", *latency(car, kp.NMPC(car, N, Q, R), x_ref, u_ref, steps)))

    fastest = min(r[1] for r in rows[:3])
    head = ("controller", "median [ms]", "p95 [ms]", "failed", "MAE", "median / fastest KoopmanMPC")
    table = [head] + [(r[0], f"{r[1]:.3f}", f"{r[2]:.3f}", str(r[3]), f"{r[4]:.2e}", f"{r[1] / fastest:.1f}x")
                      for r in rows]
    print(plain_table(table))

    print("\nKoopmanMPC (daqp) median call [ms] at the reference's states, by lifted dimension "
          "(RBF EDMD, state included) and horizon:")
    grid = [("lifted dim",) + tuple(f"N={n}" for n in (10, 20, 50))]
    for k in (20, 80, 320):
        lifted = EDMD(ThinPlateRBF(k - car.nx, seed=0)).fit(train)
        cells = [f"{latency_along(kp.KoopmanMPC(lifted, n, Q, R), x_ref, u_ref, steps):.3f}" for n in (10, 20, 50)]
        grid.append((str(lifted.k), *cells))
    print(plain_table(grid))


if __name__ == "__main__":
    main()
