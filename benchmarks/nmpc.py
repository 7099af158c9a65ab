"""NMPC per-step time and data-generation throughput, printed as a table.

    .venv/bin/python benchmarks/nmpc.py [--repeats 3]

Step times are the wall time of each controller call (Python overhead included) over whole
closed-loop runs; the table gives the median and p95 over all steps of all repeats.
Throughput is trajectories per second, the median over repeats.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

import koopoc as kp
from koopoc.app.report import plain_table


def nmpc_step_times(plant, nmpc, x0, ref, u_ref=None, repeats=3):
    times, failed = [], 0
    for _ in range(repeats):
        res = kp.simulate(plant, nmpc, x0, ref, u_reference=u_ref)
        times += [s.time for s in res.stats]
        failed += res.metrics["failed_solves"]
    t = np.array(times) * 1e3
    return np.median(t), np.percentile(t, 95), failed, len(t)


def throughput(make, n, repeats=3):
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        data = make()
        rates.append(len(data) / (time.perf_counter() - start))
    return float(np.median(rates)), len(data), n


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    rows = []
    for dt in (0.01, 0.05):
        car = kp.plants.DubinsCar(dt=dt)
        ref = kp.data.dubins_bezier(car, n_traj=1, n_points=int(round(10 / dt)) + 1, seed=11)
        x_ref, u_ref = ref[0]
        nmpc = kp.NMPC(car, 20, Q=[100, 100, 10, 10], R=[1e-2, 1e-2])
        p50, p95, failed, n = nmpc_step_times(car, nmpc, x_ref[0], x_ref, u_ref, args.repeats)
        rows.append((f"NMPC Dubins N=20, dt={dt}", f"{p50:.2f} ms", f"{p95:.2f} ms", f"{n} steps, {failed} failed"))
    pole = kp.plants.CartPole(dt=0.05)
    nmpc = kp.NMPC(pole, 60, Q=[10, 1, 10, 1], R=1e-2)
    ref = np.tile([0.0, 0.0, np.pi, 0.0], (161, 1))
    p50, p95, failed, n = nmpc_step_times(pole, nmpc, np.zeros(4), ref, None, args.repeats)
    rows.append(("NMPC cart-pole swing-up N=60, dt=0.05", f"{p50:.2f} ms", f"{p95:.2f} ms", f"{n} steps, {failed} failed"))

    rate, got, want = throughput(lambda: kp.data.dubins_bezier(n_traj=70, n_points=1000, seed=0), 70, args.repeats)
    rows.append(("dubins_bezier 70 x 1000 points", f"{rate:.1f} traj/s", "", f"{got} of {want} kept"))
    for workers in (1, 2):
        rate, got, want = throughput(lambda: kp.data.ocp_sample(
            pole, 8, horizon_time=5.0, sample_boundary=kp.data.cartpole_swingup_boundary, seed=0,
            workers=workers), 8, args.repeats)
        rows.append((f"ocp_sample cart-pole T=5 s, workers={workers}", f"{rate:.2f} traj/s", "", f"{got} of {want} solved"))

    print(plain_table([("benchmark", "median", "p95", "notes")] + rows))


if __name__ == "__main__":
    main()
