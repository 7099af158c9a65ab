"""The cart-pole's learned bilinear Koopman MPC on any lifts trained with the problem's settings,
alone or averaged, with any number of QPs a step, against NMPC (issue 5's bar, and how robust
it is).

    .venv/bin/python benchmarks/cartpole_relifted.py [--model FOLDER [FOLDER ...]] [--iterations 2]
    .venv/bin/python benchmarks/cartpole_relifted.py --train runs/cartpole-seed3 --seed 3   # ~4-5 min

``koopoc run cartpole`` runs every controller of problems/cartpole.py on the shipped lifts. This
script runs only its bilinear Koopman MPC (each lift's bilinear refit holding the rests, averaged
over the lifts given, the re-lifted prediction, the terminal LQR weight) on the lifts in
``--model`` (default: the shipped ensemble, ``models/cartpole`` and its ``-seed1``, ``-seed2``
members), with the problem's or ``--iterations`` QPs a step, beside NMPC on the true model, on
the problem's six cases (8 s on the true plant), and prints a table: pass, settling time, step
median, failed solves. ``--train`` fits one more lift on the problem's data from another seed.
"""
from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

import koopoc as kp
from koopoc.koopman.ensemble import average
from koopoc.problem import load_problem, member_folder
from koopoc.run import DEEP, cached_data, fit_models, koopman_mpc
from sqp_true_model import case_table   # this folder is on the path when a benchmark runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--train", metavar="FOLDER", help="train a lift with the problem's settings and save it here")
    group.add_argument("--model", metavar="FOLDER", nargs="+", help="the lifts (default: the shipped ensemble)")
    parser.add_argument("--seed", type=int, default=0, help="with --train: initialisation and training seed")
    parser.add_argument("--iterations", type=int, help="QPs a control step (default: the problem's)")
    args = parser.parse_args()
    problem = load_problem("cartpole")
    if args.iterations is not None:
        if args.iterations < 1:
            parser.error(f"--iterations: expected a positive integer, got {args.iterations}")
        problem = dataclasses.replace(problem, mpc=dataclasses.replace(problem.mpc, sqp_iterations=args.iterations))
    plant, m = problem.plant_at(1), problem.mpc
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
    refits = []
    for folder in folders:     # each lift's bilinear refit, as the problem makes it
        one = dataclasses.replace(problem, model=dataclasses.replace(problem.model, shipped={1: folder},
                                                                     ensemble_seeds=(), baselines=()))
        with tempfile.TemporaryDirectory() as scratch:
            refits.append(fit_models(one, 1, train, val, Path(scratch), retrain=False, progress=False)[f"{DEEP}, bilinear refit"])
    bilinear = refits[0] if len(refits) == 1 else average(refits)
    controllers = {"Koopman MPC (bilinear, re-lifted)": koopman_mpc(problem, plant, bilinear),
                   "NMPC (true model)": kp.NMPC(plant, m.horizon, Q=np.diag(m.Q), R=np.diag(m.R), u_min=m.u_min,
                                                u_max=m.u_max, x_min=m.x_min, x_max=m.x_max)}
    table = case_table(problem, plant, controllers)
    print(f"N = {m.horizon}, {m.sqp_iterations} QP(s) a step, abs(F) <= 2, abs(x) <= 1, "
          f"{problem.task.duration:g} s on the true plant; lifts {', '.join(map(str, folders))}")
    print(table)


if __name__ == "__main__":
    main()
