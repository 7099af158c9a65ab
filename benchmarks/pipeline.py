"""Pipeline schedule control: per-step latency of Koopman MPC and of NMPC on the line's equations,
at the same control interval, horizon and weights, and how each keeps one schedule change.

    .venv/bin/python benchmarks/pipeline.py [--model models/pipeline] [--horizon 60] [--minutes 60]

Both controllers run the true line (simulated at 1 s) from the steady state at 800 m3/h with a
change to 900 m3/h after 20 minutes. Latency is the wall time of the whole controller call (for
Koopman MPC: measurement, lift, QP; for NMPC: IPOPT from the shifted previous solution), median and
p95 over the run's steps; the ratio is of medians measured in this one run.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

import koopoc as kp
from koopoc.app.report import plain_table
from koopoc.pipeline import Schedule, ScheduleMPC, ScheduleNMPC, run_schedule


class Timed:
    """Wraps a controller and records the wall time of each whole call."""

    def __init__(self, controller):
        self.controller, self.horizon, self.times = controller, controller.horizon, []

    @property
    def stats(self):
        return self.controller.stats

    def reset(self):
        self.controller.reset()

    def __call__(self, x, reference, u_reference=None):
        start = time.perf_counter()
        u = self.controller(x, reference)
        self.times.append(time.perf_counter() - start)
        return u


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="models/pipeline")
    parser.add_argument("--horizon", type=int, default=60)
    parser.add_argument("--minutes", type=int, default=60)
    args = parser.parse_args()
    line = kp.pipeline.Pipeline()
    model = kp.load(args.model)
    x0 = line.steady_state(kp.pipeline.dispatch.common_frequency(line, 800.0).f)
    schedule = Schedule([0, 1200], [800.0, 900.0])
    weights = dict(flow_weight=1e-2, move_weight=1.0, spread_weight=1.0)
    start = time.perf_counter()
    nmpc = ScheduleNMPC(line, args.horizon, dt=model.dt, **weights)
    build_nmpc = time.perf_counter() - start
    start = time.perf_counter()
    koopman = ScheduleMPC.for_line(model, line, args.horizon, move_blocks=max(1, args.horizon // 5), **weights)
    build_koopman = time.perf_counter() - start
    rows = []
    medians = {}
    for name, controller, build in (("Koopman MPC (DAQP)", koopman, build_koopman), ("NMPC (IPOPT)", nmpc, build_nmpc)):
        timed = Timed(controller)
        run = run_schedule(line, timed, schedule, x0, args.minutes * 60, control_interval=int(model.dt))
        ms = np.array(timed.times) * 1e3
        medians[name] = np.median(ms)
        m = run.metrics
        rows.append([name, f"{build:.1f}", f"{np.median(ms):.2f}", f"{np.percentile(ms, 95):.2f}",
                     ", ".join(f"{p['settling_s']:.0f}" for p in m["periods"]), str(m["all_settled"]),
                     f"{m['mean_abs_error_pct']:.3f}", f"{m['energy_kwh']:.0f}", str(m["maop_violation_s"]),
                     str(m["suction_violation_s"]), str(m["failed_solves"])])
    print(f"horizon {args.horizon} x {model.dt:g} s, {len(timed.times)} steps each")
    print(plain_table([["controller", "build s", "step p50 ms", "step p95 ms", "settling s", "settled", "error %",
                        "energy kWh", "MAOP s", "suction s", "failed"]] + rows))
    names = list(medians)
    print(f"\nmedian step ratio NMPC / Koopman MPC: {medians[names[1]] / medians[names[0]]:.0f}x")


if __name__ == "__main__":
    main()
