"""Controller step time with the default BLAS threads and with one, in one run: NMPC on the Dubins
car and Koopman MPC on the shipped Dubins model.

    .venv/bin/python benchmarks/blas_threads.py [--repeats 3] [--steps 400]

Two OpenBLAS copies serve a koopoc process: numpy's and scipy's (the lift, the condensed QP's
numpy algebra), and CasADi's own ``libcasadi-tp-openblas`` (IPOPT's MUMPS, CasADi's linear
algebra), which threadpoolctl does not know by name; this script registers it with threadpoolctl
so that it can be limited too. Each closed loop is timed under three settings, alternating within
every repeat (in rotated order, so that each takes each turn) so that all see the same machine load:

- "default": the threads as the libraries start them (one per core);
- "1 (numpy/scipy)": ``threadpool_limits(1, "blas")`` on the libraries threadpoolctl finds itself;
- "1 (all, CasADi's too)": the same with CasADi's OpenBLAS registered.

A step time is the wall time of one whole controller call (lift, solve, Python overhead) as the
closed loop sees it; the table gives the median and p95 over every step of every repeat, and the
ratio of each median to the default's. Both controllers track the same Bezier reference at
dt = 0.01 with horizon N = 20; the closed-loop MAE shows that the setting does not change the
result.
"""
from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import time

import casadi
import numpy as np
import threadpoolctl

import koopoc as kp
from koopoc.app.report import plain_table

Q, R, N = [100.0, 100.0, 10.0, 10.0], [1e-2, 1e-2], 20
CASADI_OPENBLAS = os.path.join(os.path.dirname(casadi.__file__), "libcasadi-tp-openblas.so.0")


class CasadiOpenBLASController(threadpoolctl.OpenBLASController):
    """CasADi's bundled OpenBLAS, under the file name threadpoolctl does not look for."""

    filename_prefixes = ("libcasadi-tp-openblas",)


class Timed:
    """A controller whose every call is timed from outside."""

    def __init__(self, controller):
        self.controller, self.times, self.horizon = controller, [], controller.horizon

    @property
    def stats(self):
        return getattr(self.controller, "stats", None)

    def reset(self):
        self.controller.reset()

    def __call__(self, x, reference, u_reference=None):
        start = time.perf_counter()
        u = self.controller(x, reference, u_reference)
        self.times.append(time.perf_counter() - start)
        return u


def settings(include_casadi: bool):
    """The three thread settings, by name: a callable giving a fresh context for each."""
    controller = threadpoolctl.ThreadpoolController()   # the libraries threadpoolctl finds itself
    if include_casadi:
        threadpoolctl.register(CasadiOpenBLASController)
    everything = threadpoolctl.ThreadpoolController()
    return {"default": contextlib.nullcontext,
            "1 (numpy/scipy)": lambda: controller.limit(limits=1, user_api="blas"),
            "1 (all, CasADi's too)": lambda: everything.limit(limits=1, user_api="blas")}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=400)
    args = parser.parse_args()

    car = kp.plants.DubinsCar(dt=0.01)
    ref = kp.data.dubins_bezier(car, n_traj=1, n_points=args.steps + N + 1, seed=11)
    x_ref, u_ref = ref[0]
    model = kp.load("models/dubins")
    controllers = {"NMPC (IPOPT), Dubins, N=20": kp.NMPC(car, N, Q, R),
                   f"KoopmanMPC (daqp), models/dubins (k={model.k}), N=20": kp.KoopmanMPC(model, N, Q, R, solver="daqp")}
    for c in controllers.values():   # loads every solver plugin (and CasADi's OpenBLAS) before timing
        kp.simulate(car, c, x_ref[0], x_ref[:N + 11], u_reference=u_ref[:N + 10])
    have_casadi_blas = os.path.exists(CASADI_OPENBLAS)
    if have_casadi_blas:
        ctypes.CDLL(CASADI_OPENBLAS)   # already loaded by IPOPT; this only makes the handle explicit
    modes = settings(have_casadi_blas)
    found = {m: [(os.path.basename(i["filepath"]), i["num_threads"]) for i in c.info() if i["user_api"] == "blas"]
             for m, c in (("default", threadpoolctl.ThreadpoolController()),)}

    times = {(c, m): [] for c in controllers for m in modes}
    mae = {}
    order = list(modes)
    for r in range(args.repeats):
        for name, controller in controllers.items():
            for mode in order[r % len(order):] + order[:r % len(order)]:   # each setting takes each turn
                context = modes[mode]
                timed = Timed(controller)
                with context():
                    res = kp.simulate(car, timed, x_ref[0], x_ref, steps=args.steps, u_reference=u_ref)
                times[name, mode] += timed.times
                mae[name, mode] = res.metrics["mae"]

    rows = [("controller", "BLAS threads", "median [ms]", "p95 [ms]", "median / default", "closed-loop MAE")]
    for name in controllers:
        base = np.median(times[name, "default"])
        for mode in modes:
            t = np.array(times[name, mode])
            rows.append((name, mode, f"{np.median(t) * 1e3:.3f}", f"{np.percentile(t, 95) * 1e3:.3f}",
                         f"{np.median(t) / base:.2f}", f"{mae[name, mode]:.3e}"))
    print(f"BLAS libraries (threads at start): {found['default']}; {os.cpu_count()} CPUs; "
          f"{args.repeats} repeats x {args.steps} steps per setting\n")
    print(plain_table(rows))


if __name__ == "__main__":
    main()
