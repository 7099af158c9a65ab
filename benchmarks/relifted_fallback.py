"""The shipped cart-pole controller's step on the re-lifted prediction's routes, in one process:
with the C kernel, without it (``koopoc.mpc.fallback``: what runs where no C compiler is found),
and the fallback as it was before (reproduced here: the folded network one state at a time
through ``ReadOutLift.value_one``, its Jacobians through ``ReadOutLift.jacobian`` on the default
BLAS threads, the condensing, Riccati recursion and cost in ``sqp.py``'s numpy code).

    .venv/bin/python benchmarks/relifted_fallback.py [--routes compiled numpy] [--steps 160] [--repeats 2]
    .venv/bin/python benchmarks/relifted_fallback.py --routes compiled legacy
    .venv/bin/python benchmarks/relifted_fallback.py --parts                 # where a step's time goes

Each route runs its own closed loop of ``models/cartpole-controller`` on the true cart-pole
(dt = 0.05), swinging up from rest to the upright; the routes' controller calls alternate step
by step, the order rotated every step, so that all see the same machine load. It prints each
route's median and p90 step (wall time, and the calling thread's CPU time), the ratio of each
median to the first route's, and the largest difference of its inputs from the first route's.
``--parts`` prints, for each route, the time a step spends in the rollouts, the warm start's
tracked rollout, the Jacobians, the condensing, the Riccati recursion, the nonlinear cost and
the QPs (each part timed around its call). The controllers are called in this script's own
loop, not in ``kp.simulate`` (which runs its loop on one BLAS thread): as a user's loop calls
them. The legacy route's BLAS threads, when it has more than one, then slow every route in the
process: run it beside one other route, or with ``OPENBLAS_NUM_THREADS=1``.
"""
from __future__ import annotations

import argparse
import collections
import os
import time

import numpy as np

import koopoc as kp
from koopoc.mpc.prediction import tracked_rollout

ROUTES = ("compiled", "numpy", "legacy")


class Legacy:
    """The re-lifted prediction's numpy route before ``koopoc.mpc.fallback``, as a kernel."""

    def __init__(self, dynamics):
        self.readout, self.CB, self.k, self.nu = dynamics.readout, dynamics.CB, dynamics.k, dynamics.nu

    def _advance(self, z, u):
        z = z.reshape(self.nu + 1, self.k)
        return z[0] + self.CB @ u + u @ z[1:]

    def rollout(self, x0, U):
        X = np.empty((len(U) + 1, self.k))
        X[0] = x0
        for t in range(len(U)):
            X[t + 1] = self._advance(self.readout.value_one(X[t]), U[t])
        return X

    def tracked(self, x0, U, gains, targets, u_min, u_max, du_max, u_prev):
        def step(x, u):
            return self._advance(self.readout.value_one(np.asarray(x, float)), np.asarray(u, float))
        return tracked_rollout(step, x0, U, gains, targets, u_min, u_max, du_max, u_prev)

    def jacobians(self, X, U):
        n, nx, nu = len(U), self.k, self.nu
        z, dz = self.readout.jacobian(X[:n])
        w = np.hstack([np.ones((n, 1)), U])
        A = np.einsum("ni,nixc->nxc", w, dz.reshape(n, nu + 1, nx, nx))
        return A, self.CB[None] + z.reshape(n, nu + 1, nx)[:, 1:].transpose(0, 2, 1)


def build(route: str, folder: str):
    """The controller on ``route`` (KOOPOC_COMPILE is read when it is built)."""
    saved = os.environ.get("KOOPOC_COMPILE")
    os.environ["KOOPOC_COMPILE"] = "1" if route == "compiled" else "0"
    try:
        controller = kp.load_controller(folder)
    finally:
        if saved is None:
            os.environ.pop("KOOPOC_COMPILE", None)
        else:
            os.environ["KOOPOC_COMPILE"] = saved
    sqp = controller.engine.sqp
    if route == "compiled" and not sqp.dynamics.compiled:
        raise SystemExit("the C kernel does not build here (see the log): no 'compiled' route")
    if route == "legacy":
        sqp.dynamics.fallback = Legacy(sqp.dynamics)
        sqp.algebra, sqp._compiled_cost = "numpy", None
    return controller


def timed_parts(controller, totals: dict) -> None:
    """Wrap the parts of a step of ``controller`` so that their time adds up in ``totals``."""
    sqp = controller.engine.sqp
    dynamics = sqp.dynamics

    def wrap(owner, name, label):
        inner = getattr(owner, name)

        def timed(*args, **kwargs):
            start = time.perf_counter()
            out = inner(*args, **kwargs)
            totals[label] += time.perf_counter() - start
            return out
        setattr(owner, name, timed)
    wrap(dynamics, "rollout", "rollouts")
    wrap(dynamics, "tracked_rollout", "tracked rollout")
    wrap(dynamics, "jacobian_arrays", "Jacobians")
    wrap(sqp, "sensitivities", "sensitivities")       # the Jacobians and the condensing
    wrap(sqp, "feedback_gains", "Riccati recursion")
    wrap(sqp, "_cost", "nonlinear cost")
    wrap(sqp._full, "solve", "QPs")
    if sqp._free is not None:
        wrap(sqp._free, "solve", "QPs")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--routes", nargs="+", choices=ROUTES, default=["compiled", "numpy"])
    parser.add_argument("--steps", type=int, default=160)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--parts", action="store_true", help="where each route's step time goes")
    parser.add_argument("--model", default="models/cartpole-controller", help="a controller folder")
    args = parser.parse_args()
    if args.steps < 1 or args.repeats < 1:
        parser.error(f"--steps, --repeats: expected positive integers, got {args.steps}, {args.repeats}")
    routes, load = args.routes, os.getloadavg()[0]
    wall, cpu = {r: [] for r in routes}, {r: [] for r in routes}
    gap, parts = dict.fromkeys(routes, 0.0), {r: collections.defaultdict(float) for r in routes}
    reference = np.tile([0.0, 0.0, np.pi, 0.0], (31, 1))
    for _ in range(args.repeats):
        plant = kp.plants.CartPole(dt=0.05)
        controllers = {r: build(r, args.model) for r in routes}
        if args.parts:
            for r in routes:
                timed_parts(controllers[r], parts[r])
        x = {r: np.zeros(4) for r in routes}
        for k in range(args.steps):
            u = {}
            for r in routes[k % len(routes):] + routes[:k % len(routes)]:
                c, t = time.thread_time(), time.perf_counter()
                u[r] = controllers[r](x[r], reference)
                wall[r].append(time.perf_counter() - t)
                cpu[r].append(time.thread_time() - c)
            for r in routes:
                gap[r] = max(gap[r], float(np.max(np.abs(u[r] - u[routes[0]]))))
                x[r] = plant.step(x[r], u[r])
    print(f"{args.model}: swing-up from rest, {args.steps} steps x {args.repeats}; load average {load:.2f} before, "
          f"{os.getloadavg()[0]:.2f} after; OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}")
    first_wall, first_cpu = np.median(wall[routes[0]]), np.median(cpu[routes[0]])
    for r in routes:
        w, c = np.array(wall[r]) * 1e3, np.array(cpu[r]) * 1e3
        print(f"{r:9s} step median {np.median(w):7.2f} ms (p90 {np.percentile(w, 90):6.2f}), "
              f"{np.median(w) / first_wall / 1e3:5.2f} x {routes[0]}'s; thread CPU median {np.median(c):6.2f} ms, "
              f"{np.median(c) / first_cpu / 1e3:5.2f} x; max |u - u_{routes[0]}| {gap[r]:.1e}")
    if args.parts:
        n = args.steps * args.repeats
        for r in routes:
            total = sum(wall[r]) / n
            parts[r]["condensing"] = parts[r].pop("sensitivities") - parts[r]["Jacobians"]
            shares = ", ".join(f"{label} {1e3 * t / n:.2f} ms ({100 * t / n / total:.0f} %)"
                               for label, t in sorted(parts[r].items(), key=lambda kv: -kv[1]))
            print(f"{r}: mean step {1e3 * total:.2f} ms: {shares}")


if __name__ == "__main__":
    main()
