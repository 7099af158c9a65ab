"""Koopman MPC step latency: each QP solver, the same QP through Opti, NMPC; scaling with the lifted
dimension and the horizon; the condensed and the structured QP by horizon. All figures from one
run, on one held-out Dubins trajectory (and the cart-pole for the last table).

    .venv/bin/python benchmarks/mpc.py [--model models/dubins] [--steps 300]
    .venv/bin/python benchmarks/mpc.py --only-qp-forms [--horizons 10 20 40 60 100 200] [--repeats 3]
    .venv/bin/python benchmarks/mpc.py --only-c [--model models/dubins] [--steps 300]
    .venv/bin/python benchmarks/mpc.py --build-times [--horizons 10 20 40 80 200] [--symbolic]

Latency is the wall time of the whole controller call as the closed loop sees it (lift + QP +
Python overhead), median and p95 over the steps of a closed-loop run. Without ``--model`` (or when
the folder does not exist) the lifted model is Polynomial(3) EDMD fitted on the training split.

The C table exports the daqp controller (``kp.export_c``: daqp set up once with and without its
warm start, and set up every step), builds it with the
system compiler and runs it in the closed loop on the car, with and without input bounds, the
Python controller asked at the same states: the C step's own wall time (measured inside the C
program around ``NAME_step``; between two C steps the Python controller runs, as other work would
in a real controller), the same steps replayed back to back (caches warm), the Python call's time,
daqp's mean active-set iterations a step, and the largest difference of their inputs.

``--build-times`` times the ``KoopmanMPC`` build (condensed, daqp) by horizon on the model, bare
and with input, rate and soft state bounds: the whole constructor, its numeric condensation
(``koopoc.mpc.condensed``), the first QP solve (the solver's set-up, part of the build) and a
step's median. ``--symbolic`` adds what the symbolic condensation the build used before took on
the same problem (CasADi differentiating the ``Opti`` graph, ``tests/test_condensed_qp.py``'s
reference): about a minute at N = 200.

The last table puts ``KoopmanMPC(qp_form="condensed")`` (daqp) beside ``qp_form="structured"``
(HPIPM) at each horizon, on the same states: the cart-pole's exact linearisation at the upright
rest (unstable, |lambda| = 1.32) along a closed loop on the nonlinear cart-pole driven by the
structured controller, and the Dubins model at the states of the held-out trajectory. Per form:
the median call over ``--repeats`` runs (and the range of the runs' medians), failed solves, the
inputs outside their bounds (a "solved" QP whose answer breaks its own constraints), and the
largest difference between the two forms' inputs.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

import koopoc as kp
from koopoc.app.report import plain_table
from koopoc.koopman.dictionaries import Polynomial, ThinPlateRBF
from koopoc import one_blas_thread
from koopoc.koopman.edmd import EDMD
from koopoc.mpc.export_c import CController, build
from koopoc.mpc.structured import CONDITION_LIMIT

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


CARTPOLE = dict(Q=[10.0, 1.0, 10.0, 1.0], R=0.1, u_min=-2.0, u_max=2.0, x_min=[-1.0, -np.inf, -np.inf, -np.inf],
                x_max=[1.0, np.inf, np.inf, np.inf])


def back_to_back(program, samples):
    """The C step times [s] of ``samples`` (rows x, reference, u_reference) fed to a fresh example
    process at once: one step after the other, its code and data kept in the caches."""
    text = "\n".join(" ".join(repr(float(v)) for v in row) for row in samples) + "\n"
    done = subprocess.run([str(program)], input=text, capture_output=True, text=True, check=True)
    return np.array([float(line.split()[-2]) for line in done.stdout.splitlines()]) * 1e-9


def c_table(model, plant, x_ref, u_ref, steps, N=20):
    """The exported C controller beside the Python one, in one closed loop each (see the docstring)."""
    head = ("controller (daqp)", "input bounds", "build [s]", "C step median [us]", "C step p95 [us]",
            "back to back median [us]", "Python call median [us]", "Python / C", "steps at a bound",
            "daqp iterations a step", "max |u_C - u_Python|")
    rows = [head]
    with tempfile.TemporaryDirectory() as scratch:
        for bounds, kw in (("none", {}), ("|omega| <= 5, |a| <= 2.5", {"u_min": [-5.0, -2.5], "u_max": [5.0, 2.5]})):
            mpc = kp.KoopmanMPC(model, N, Q, R, solver="daqp", **kw)
            for setup, warm_start in (("once", True), ("once", False), ("every_step", False)):
                start = time.perf_counter()
                folder = build(kp.export_c(mpc, Path(scratch) / f"{setup}-{warm_start}-{len(kw)}", daqp_setup=setup,
                                           warm_start=warm_start))
                build_s = time.perf_counter() - start
                c_times, py_times, iterations, diff, at_bound, x = [], [], [], 0.0, 0, np.array(x_ref[0], float)
                samples = []
                mpc.reset()
                with CController(folder) as c:
                    for k in range(steps):
                        ref, u_window = x_ref[k: k + N + 1], u_ref[k: k + N]
                        samples.append(np.concatenate([x, ref.ravel(), u_window.ravel()]))
                        u = c(x, ref, u_window)
                        c_times.append(c.stats.time)
                        iterations.append(c.stats.iterations)
                        begin = time.perf_counter()
                        u_py = mpc(x, ref, u_window)
                        py_times.append(time.perf_counter() - begin)
                        diff = max(diff, float(np.max(np.abs(u - u_py))))
                        at_bound += bool(kw) and bool(np.any(np.isclose(u_py, kw["u_max"], rtol=0, atol=1e-9)
                                                             | np.isclose(u_py, kw["u_min"], rtol=0, atol=1e-9)))
                        x = plant.step(x, u)
                c_med, py_med = np.median(c_times) * 1e6, np.median(py_times) * 1e6
                warm = np.median(back_to_back(c.program, samples)) * 1e6
                label = f"C, daqp set up {setup.replace('_', ' ')}" + (", warm start" if warm_start else "")
                rows.append((label, bounds, f"{build_s:.1f}", f"{c_med:.1f}",
                             f"{np.percentile(c_times, 95) * 1e6:.1f}", f"{warm:.1f}", f"{py_med:.0f}",
                             f"{py_med / c_med:.1f}x",
                             str(at_bound) if kw else "-",
                             f"{np.mean(iterations):.2f}" if min(iterations) >= 0 else "-", f"{diff:.1e}"))
    return rows


def upright_cartpole():
    """The cart-pole's exact discrete linearisation at the upright rest, in deviations from it."""
    plant = kp.plants.CartPole()
    lin = plant.linearize([0.0, 0.0, np.pi, 0.0], [0.0])
    x = ca.SX.sym("x", 4)
    identity = ca.Function("lift", [x], [x])
    return kp.LiftedModel(identity, identity, A=lin.Ad, B=lin.Bd, C=np.eye(4), dt=plant.dt), plant


def compare_forms(controllers, calls, repeats, u_max):
    """Runs ``calls()`` (a generator of (x, ref, u_ref, apply)) ``repeats`` times; at each state
    calls every controller, timing the call, and feeds the first controller's input to
    ``apply``. Returns per controller: the repeats' medians [ms], failures and inputs beyond
    ``u_max``, counted over all repeats, and the largest input difference to the first."""
    out = {name: {"medians": [], "failed": 0, "outside": 0, "diff": 0.0} for name in controllers}
    for _ in range(repeats):
        times = {name: [] for name in controllers}
        for mpc in controllers.values():
            mpc.reset()
        for x, ref, u_ref, apply in calls():
            inputs = {}
            for name, mpc in controllers.items():
                start = time.perf_counter()
                inputs[name] = mpc(x, ref, u_ref)
                times[name].append(time.perf_counter() - start)
                out[name]["failed"] += not mpc.stats.success
                out[name]["outside"] += bool(np.any(np.abs(inputs[name]) > u_max + 1e-6))
            first = next(iter(controllers))
            for name in controllers:
                out[name]["diff"] = max(out[name]["diff"], float(np.max(np.abs(inputs[name] - inputs[first]))))
            apply(inputs[first])
        for name in controllers:
            out[name]["medians"].append(float(np.median(times[name]) * 1e3))
    return out


def qp_form_table(horizons, repeats, dubins_model, x_ref, u_ref, steps):
    """Condensed and structured step times by horizon, on the cart-pole and on the Dubins model."""
    pole_model, plant = upright_cartpole()
    upright = np.array([0.0, 0.0, np.pi, 0.0])
    head = ("model", "N", "cond(H) condensed", "build [s] c / s", "condensed median [ms] (runs)",
            "structured median [ms] (runs)", "failed c / s", "|u| > bound c / s", "max |u_c - u_s|",
            "structured / condensed")
    rows = [head]
    cases = [("cart-pole upright (linearised)", pole_model, CARTPOLE, 2.0),
             ("Dubins " + str(dubins_model.k), dubins_model, dict(Q=Q, R=R), np.inf)]
    for label, model, weights, u_max in cases:
        for N in horizons:
            built = {}
            for form in ("structured", "condensed"):
                start = time.perf_counter()
                built[form] = kp.KoopmanMPC(model, N, qp_form=form, **weights)
                built[form + "_s"] = time.perf_counter() - start
            condition = built["condensed"].hessian_condition
            controllers = {"structured": built["structured"], "condensed": built["condensed"]}
            if model is pole_model:
                def calls(N=N):
                    state = {"x": upright + [0.3, 0.0, 0.15, 0.0]}
                    for _ in range(steps):
                        def apply(u):
                            state["x"] = plant.step(state["x"], u)
                        yield state["x"] - upright, np.zeros((N + 1, 4)), None, apply
            else:
                def calls(N=N):
                    for k in range(steps):
                        yield x_ref[k], x_ref[k: k + N + 1], u_ref[k: k + N], lambda u: None
            out = compare_forms(controllers, calls, repeats, u_max)
            c, s = out["condensed"], out["structured"]
            med = {name: float(np.median(o["medians"])) for name, o in out.items()}
            rng = {name: f"{min(o['medians']):.3f}-{max(o['medians']):.3f}" for name, o in out.items()}
            build = f"{built['condensed_s']:.1f} / {built['structured_s']:.1f}"
            times = [f"{med[form]:.3f} ({rng[form]})" for form in ("condensed", "structured")]
            rows.append((label, str(N), f"{condition:.1e}", build, *times, f"{c['failed']} / {s['failed']}",
                         f"{c['outside']} / {s['outside']}", f"{c['diff']:.1e}",
                         f"{med['structured'] / med['condensed']:.2f}x"))
            print(f"  {label} N={N} done", flush=True)
    return rows


def build_table(model, horizons, symbolic: bool):
    """Build times of the condensed KoopmanMPC by horizon, bare and bounded (see the docstring)."""
    if symbolic:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from test_condensed_qp import symbolic_matrices
    bounded = dict(u_min=[-2.0, -1.0], u_max=[2.0, 1.0], du_max=[0.5, 0.5], R_delta=1e-3,
                   x_min=[-np.inf, -np.inf, -np.inf, -0.5], x_max=[np.inf, np.inf, np.inf, 2.0])
    head = ("problem", "N", "variables / constraints", "build [s]", "numeric condensation [s]", "first solve [s]",
            "step median [ms]") + (("symbolic condensation [s]", "symbolic / numeric") if symbolic else ())
    rows = [head]
    x = np.array([0.0, 0.0, 0.3, 1.0])
    for label, options in (("bare", {}), ("input, rate, soft state bounds", bounded)):
        for N in horizons:
            start = time.perf_counter()
            mpc = kp.KoopmanMPC(model, N, Q, R, qp_form="condensed", **options)
            build_s = time.perf_counter() - start
            with one_blas_thread():     # as the constructor runs it
                start = time.perf_counter()
                mpc.engine.qp_matrices()
                numeric_s = time.perf_counter() - start
            start = time.perf_counter()
            mpc.condensed_step()["function"](x, np.zeros((model.nx, N + 1)), np.zeros((model.nu, N)), np.zeros(model.nu),
                                             np.zeros(mpc.engine.n_z), np.zeros(model.nx))
            first_s = time.perf_counter() - start
            ref = np.tile([1.0, 1.0, 0.3, 1.0], (N + 1, 1))
            steps = []
            for _ in range(5):
                start = time.perf_counter()
                mpc(x, ref)
                steps.append(time.perf_counter() - start)
            row = (label, str(N), f"{mpc.qp_size['variables']} / {mpc.qp_size['constraints']}", f"{build_s:.3f}",
                   f"{numeric_s:.3f}", f"{first_s:.3f}", f"{np.median(steps) * 1e3:.2f}")
            if symbolic:
                start = time.perf_counter()
                symbolic_matrices(mpc)
                symbolic_s = time.perf_counter() - start
                row += (f"{symbolic_s:.3f}", f"{symbolic_s / numeric_s:.0f}x")
            rows.append(row)
            print(f"  {label} N={N} done", flush=True)
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="models/dubins")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--only-qp-forms", action="store_true", help="only the condensed / structured table")
    parser.add_argument("--horizons", type=int, nargs="+", default=[10, 20, 40, 60, 100, 200])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--qp-form-steps", type=int, default=100)
    parser.add_argument("--only-c", action="store_true", help="only the exported C controller's table")
    parser.add_argument("--build-times", action="store_true", help="only the condensed build times by horizon")
    parser.add_argument("--symbolic", action="store_true", help="with --build-times: the symbolic condensation too")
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
    if args.build_times:
        horizons = args.horizons if "--horizons" in sys.argv else [10, 20, 40, 80, 200]
        print(f"KoopmanMPC build (condensed, daqp) by horizon, {model_name}, lifted dimension {model.k}:")
        return print(plain_table(build_table(model, horizons, args.symbolic)))
    if args.only_qp_forms:
        return print_qp_forms(args, model, x_ref, u_ref)
    if args.only_c:
        return print_c(model, model_name, car, x_ref, u_ref, steps)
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
    print()
    print_c(model, model_name, car, x_ref, u_ref, steps)

    print("\nKoopmanMPC (daqp) median call [ms] at the reference's states, by lifted dimension "
          "(RBF EDMD, state included) and horizon:")
    grid = [("lifted dim",) + tuple(f"N={n}" for n in (10, 20, 50))]
    for k in (20, 80, 320):
        lifted = EDMD(ThinPlateRBF(k - car.nx, seed=0)).fit(train)
        cells = [f"{latency_along(kp.KoopmanMPC(lifted, n, Q, R), x_ref, u_ref, steps):.3f}" for n in (10, 20, 50)]
        grid.append((str(lifted.k), *cells))
    print(plain_table(grid))
    print()
    print_qp_forms(args, model, x_ref, u_ref)


def print_c(model, model_name, plant, x_ref, u_ref, steps):
    print(f"KoopmanMPC exported as C (kp.export_c), {model_name}, N = 20, {steps} closed-loop steps driven by the C "
          "controller, the Python controller asked at the same states:")
    print(plain_table(c_table(model, plant, x_ref, u_ref, steps)))


def print_qp_forms(args, model, x_ref, u_ref):
    print(f"KoopmanMPC condensed (daqp) and structured (HPIPM) QP by horizon, {args.qp_form_steps} calls a run, "
          f"{args.repeats} runs (cond(H): the condensed Hessian's condition number; 'auto' picks structured above "
          f"{CONDITION_LIMIT:.0e}):")
    print(plain_table(qp_form_table(args.horizons, args.repeats, model, x_ref, u_ref, args.qp_form_steps)))


if __name__ == "__main__":
    main()
