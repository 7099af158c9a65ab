"""The cart-pole's learned bilinear Koopman MPC on any lifts trained with the problem's settings,
alone or averaged, with any number of QPs a step and horizon, against NMPC (issue 5's bar, how
robust it is, and issue 17's: its step time).

    .venv/bin/python benchmarks/cartpole_relifted.py [--model FOLDER [FOLDER ...]] [--iterations 2]
    .venv/bin/python benchmarks/cartpole_relifted.py --extra --iterations 1 2 --horizon 20 30
    .venv/bin/python benchmarks/cartpole_relifted.py --extra --relinearise-above 0 0.01 --tolerance 1e-10 2.5e-4
    .venv/bin/python benchmarks/cartpole_relifted.py --extra --path compiled numpy    # the two prediction paths
    .venv/bin/python benchmarks/cartpole_relifted.py --train runs/cartpole-seed3 --seed 3   # ~4-5 min

``koopoc run cartpole`` runs every controller of problems/cartpole.py on the shipped lifts. This
script runs only its bilinear Koopman MPC (each lift's bilinear refit holding the rests, their
state rows refitted together on the average's 20-step error (the problem's ``rollout_refit``),
averaged over the lifts given, the re-lifted prediction, the terminal LQR weight) on the lifts in
``--model`` (default: the shipped ensemble, ``models/cartpole`` and its ``-seed1``, ``-seed2``
members), beside NMPC on the true model at the problem's horizon, on the problem's six cases and,
with ``--extra``, six it does not have (other targets and starts, the cart's bound nearer), 8 s
each on the true plant. Every combination of ``--iterations`` (QPs a step),
``--relinearise-above`` (the plan's drift after which a QP linearises anew), ``--tolerance``
(their stopping test), ``--horizon`` and ``--path`` (the re-lifted prediction in the compiled C
kernel, in numpy, or through CasADi's lift, ``koopoc.mpc.prediction``) is one Koopman MPC
configuration, all in the same run as NMPC.
It prints, per case, pass, settling time, step median, failed solves and the cart's largest
excursion, then one row per controller: cases passed, the median step over every step of every
case, and its ratio to NMPC's; the machine's load before and after (read ratios, not times, on a
busy machine). ``--train`` fits one more lift on the problem's data from another seed.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
import time
from pathlib import Path

import numpy as np

import koopoc as kp
from koopoc.app.cache import cached_data
from koopoc.app.problems import load_problem
from koopoc.app.report import plain_table
from koopoc.app.run import koopman_mpc, task_passed
from koopoc.koopman.ensemble import average
from koopoc.problem import member_folder

PI = np.pi
EXTRA_CASES = (     # the cases beyond the problem's six that docs/guide/cartpole.rst reports
    ("swing-up x*=0.5 from rest", [0.0, 0.0, 0.0, 0.0], [0.5, 0.0, PI, 0.0]),
    ("swing-up x*=-1 from rest", [0.0, 0.0, 0.0, 0.0], [-1.0, 0.0, PI, 0.0]),
    ("swing-up x*=-0.5 from x=0.5", [0.5, 0.0, 0.0, 0.0], [-0.5, 0.0, PI, 0.0]),
    ("balance x*=0.5 from theta=pi+0.2", [0.5, 0.0, PI + 0.2, 0.0], [0.5, 0.0, PI, 0.0]),
    ("balance x*=-1 from theta=pi-0.3", [-1.0, 0.0, PI - 0.3, 0.0], [-1.0, 0.0, PI, 0.0]),
    ("upright x=-0.8 to x*=0.8", [-0.8, 0.0, PI, 0.0], [0.8, 0.0, PI, 0.0]),
)
PATHS = ("compiled", "numpy", "casadi")


def without_network(model):
    """The same model without its numpy network: the re-lifted prediction then goes through its
    CasADi lift (``ReliftedPrediction``), the reference path."""
    return kp.LiftedModel(model.lift_function, model.decode_function, model.A, model.B, model.C, dt=model.dt,
                          N=model.N, state_names=model.state_names, input_names=model.input_names,
                          angles=model.angles)


def averaged_refits(problem, folders, train, val):
    """Each lift's bilinear refit holding the rests, their state rows refitted together on the
    average's multi-step error where the problem asks for it, averaged: as ``fit_models`` makes
    the problem's controller, for any lifts."""
    from koopoc.koopman.deep import DeepKoopman
    from koopoc.koopman.rollout_refit import rollout_refit

    spec = problem.model
    fit_train, equilibria = spec.augmented(train), spec.equilibria or None
    refits = [DeepKoopman.load(f).refit(fit_train, input_form="bilinear", keep_eigen_form=False, equilibria=equilibria)
              for f in folders]
    if spec.rollout_refit is not None:
        refits = rollout_refit(refits, fit_train, equilibria=equilibria, val=spec.augmented(val), **spec.rollout_refit)
        print("rollout refit:", {k: v for k, v in refits[0].fit_info["rollout_refit"].items() if k != "reason"})
    refits = [r.to_lifted() for r in refits]
    return refits[0] if len(refits) == 1 else average(refits)


def build(problem, plant, model, path: str):
    """The problem's Koopman MPC on ``model`` with its re-lifted prediction on ``path``."""
    if path == "casadi":
        return koopman_mpc(problem, plant, without_network(model))
    saved = os.environ.get("KOOPOC_COMPILE")
    if path == "numpy":
        os.environ["KOOPOC_COMPILE"] = "0"      # read when the prediction is built (koopoc.mpc.prediction)
    try:
        return koopman_mpc(problem, plant, model)
    finally:
        if saved is None:
            os.environ.pop("KOOPOC_COMPILE", None)
        else:
            os.environ["KOOPOC_COMPILE"] = saved


def run_cases(problem, plant, controller, cases) -> list[dict]:
    """``controller`` on each case: pass, settling time, step times, failed solves, max |x|."""
    steps = int(round(problem.task.duration / plant.dt))
    out = []
    for label, x0, target in cases:
        res = kp.simulate(plant, controller, np.asarray(x0, float), np.tile(target, (steps + 1, 1)), steps=steps)
        out.append({"case": label, "passed": task_passed(problem, res),
                    "settled": res.settling_time(problem.task.tolerance),
                    "p50": res.metrics["solve_ms_p50"], "times": [s.time for s in res.stats],
                    "failed": res.metrics["failed_solves"], "max_x": float(np.max(np.abs(res.x[:, 0])))})
    return out


def load_text() -> str:
    return "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--train", metavar="FOLDER", help="train a lift with the problem's settings and save it here")
    group.add_argument("--model", metavar="FOLDER", nargs="+", help="the lifts (default: the shipped ensemble)")
    parser.add_argument("--seed", type=int, default=0, help="with --train: initialisation and training seed")
    parser.add_argument("--iterations", type=int, nargs="+", help="QPs a control step (default: the problem's)")
    parser.add_argument("--relinearise-above", type=float, nargs="+",
                        help="a QP linearises anew after a move above this fraction of the force's range "
                             "(default: the problem's; 0: every QP)")
    parser.add_argument("--tolerance", type=float, nargs="+",
                        help="the QPs' stopping test, a fraction of the force's range (default: the problem's)")
    parser.add_argument("--horizon", type=int, nargs="+", help="Koopman MPC's horizons (default: the problem's)")
    parser.add_argument("--path", choices=PATHS, nargs="+", default=["compiled"],
                        help="the re-lifted prediction's path (default: compiled, numpy where no compiler builds)")
    parser.add_argument("--extra", action="store_true", help="also the six cases the problem does not have")
    args = parser.parse_args()
    problem = load_problem("cartpole")
    plant, m = problem.plant_at(1), problem.mpc
    iterations, horizons = args.iterations or [m.sqp_iterations], args.horizon or [m.horizon]
    relinearise, tolerances = args.relinearise_above or [m.sqp_relinearise_above], args.tolerance or [m.sqp_tolerance]
    for name, values in (("--iterations", iterations), ("--horizon", horizons)):
        if any(v < 1 for v in values):
            parser.error(f"{name}: expected positive integers, got {values}")
    train, val, _ = cached_data(problem, 1).split(problem.data.split, seed=problem.data.seed)
    if args.train:
        import torch

        from koopoc.koopman.deep import DeepKoopman

        torch.set_num_threads(2)
        start = time.perf_counter()
        deep = DeepKoopman(plant.nx, plant.nu, **problem.model.deep_settings(args.seed))
        deep.fit(problem.model.augmented(train), problem.model.augmented(val), **problem.training_at(1))
        print(f"trained in {time.perf_counter() - start:.0f} s; saved to {deep.save(args.train)}")
        return
    shipped = problem.model.shipped[1]
    folders = args.model or [shipped, *[member_folder(shipped, s) for s in problem.model.ensemble_seeds]]
    missing = [f for f in folders if not Path(f, "model.json").exists()]
    if missing:
        parser.error(f"--model: expected Deep Koopman folders, got {', '.join(missing)} without a model.json")
    bilinear = averaged_refits(problem, folders, train, val)
    cases = problem.task.cases + (EXTRA_CASES if args.extra else ())
    print(f"{len(cases)} cases, {problem.task.duration:g} s each on the true plant, abs(F) <= 2, abs(x) <= 1; "
          f"lifts {', '.join(map(str, folders))}; {load_text()}")
    results = {}
    for k, lin, tol, N, path in itertools.product(iterations, relinearise, tolerances, horizons, args.path):
        mpc_spec = dataclasses.replace(m, sqp_iterations=k, sqp_relinearise_above=lin, sqp_tolerance=tol, horizon=N)
        controller = build(dataclasses.replace(problem, mpc=mpc_spec), plant, bilinear, path)
        if path == "compiled" and not controller.engine.sqp.dynamics.compiled:
            print("the C kernel did not build here: 'compiled' runs in numpy (see the log)")
        linearised = ("" if lin is None else f", relinearised above {lin:g}") + \
            ("" if tol is None else f", tol {tol:g}")
        results[f"Koopman MPC, {k} QP(s){linearised}, N = {N}, {path}"] = run_cases(problem, plant, controller, cases)
    nmpc = kp.NMPC(plant, m.horizon, Q=np.diag(m.Q), R=np.diag(m.R), u_min=m.u_min, u_max=m.u_max,
                   x_min=m.x_min, x_max=m.x_max)
    results[f"NMPC (true model), N = {m.horizon}"] = run_cases(problem, plant, nmpc, cases)
    rows = [[r["case"], name, "yes" if r["passed"] else "NO", "-" if not np.isfinite(r["settled"]) else f"{r['settled']:.2f}",
             f"{r['p50']:.2f}", str(r["failed"]), f"{r['max_x']:.3f}"]
            for i in range(len(cases)) for name, rs in results.items() for r in rs[i:i + 1]]
    print(plain_table([["case", "controller", "passes", "settled [s]", "step p50 [ms]", "failed", "max |x| [m]"],
                       *rows]))
    nmpc_median = float(np.median([t for r in results[f"NMPC (true model), N = {m.horizon}"] for t in r["times"]])) * 1e3
    summary = []
    for name, rs in results.items():
        median = float(np.median([t for r in rs for t in r["times"]])) * 1e3
        summary.append([name, f"{sum(r['passed'] for r in rs)} of {len(rs)}", f"{median:.2f}",
                        f"{median / nmpc_median:.3f}", f"{max(r['max_x'] for r in rs):.3f}"])
    print(plain_table([["controller", "passed", "median step [ms]", "of NMPC's", "max |x| [m]"], *summary]))
    print(load_text())


if __name__ == "__main__":
    main()
