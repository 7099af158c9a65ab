"""The cart-pole swing-up on a *learned* bilinear model, re-lifted each step (issue 5's bar).

    .venv/bin/python benchmarks/cartpole_relifted.py --train runs/cartpole-elu   # ~16 min on 2 cores
    .venv/bin/python benchmarks/cartpole_relifted.py --model runs/cartpole-elu [--iterations 1]

``--train`` fits a Deep Koopman lift with ELU activations (smooth Jacobians for the sequence of
QPs), blind to the cart's position and 2 pi-periodic in the pole's angle (``ignorable=("x",)``,
``periodic_angles=True``), on the problem's data (train split) plus 400 twenty-step runs of random inputs from states
across the whole swing, and saves it. Then, on that lift:

- a bilinear least-squares refit of A, B, N on it (``refit(input_form="bilinear")``) that holds
  the plant's rests exactly (hanging and upright at rest, cart anywhere in [-1, 1]);
- ``kp.KoopmanMPC(prediction="relifted")`` at the problem's horizon, the tracked warm start, and
  the model's own LQR cost-to-go at upright as the terminal weight,

against NMPC on the true model at the same horizon, on the problem's six cases, applied to the
true plant for 8 s. Prints a table (pass, settling time, step median, failed solves).
"""
from __future__ import annotations

import argparse
import time

import control
import numpy as np

import koopoc as kp
from koopoc.problem import load_problem
from koopoc.run import cached_data
from sqp_true_model import case_table   # this folder is on the path when a benchmark runs


def enlarged_data(problem, plant):
    """The problem's training split plus random-input runs from states across the whole swing."""
    train, val, _ = cached_data(problem, 1).split(problem.data.split, seed=problem.data.seed)
    swing = kp.data.random_excitation(plant, 400, 20, x0_low=[-0.8, -1, -np.pi, -7], x0_high=[0.8, 1, np.pi, 7],
                                      hold=1, seed=11)
    return kp.Trajectories.concatenate([train, swing]), val


def train_lift(problem, plant, folder: str, epochs: int) -> None:
    import torch

    torch.set_num_threads(2)
    data, val = enlarged_data(problem, plant)
    deep = kp.DeepKoopman(plant.nx, plant.nu, **{**problem.model.deep, "activation": "elu", "periodic_angles": True,
                                                 "ignorable": ("x",)})
    start = time.perf_counter()
    deep.fit(data, val, **{**problem.training_at(1), "epochs": epochs})
    print(f"trained in {time.perf_counter() - start:.0f} s; saved to {deep.save(folder)}")


def relifted_mpc(problem, plant, folder: str, iterations: int = 1):
    from koopoc.koopman.deep import DeepKoopman

    rests = [([p, 0.0, th, 0.0], [0.0]) for p in np.linspace(-1, 1, 9) for th in (0.0, np.pi)]
    model = DeepKoopman.load(folder).refit(enlarged_data(problem, plant)[0], keep_eigen_form=False,
                                           input_form="bilinear", equilibria=rests).to_lifted()
    m, N = problem.mpc, problem.mpc.horizon
    Q, R = np.diag(m.Q), np.diag(m.R)
    upright = kp.KoopmanMPC(model, N, Q=Q, R=R, prediction="relifted")._sqp.dynamics
    A, B = upright.jacobians_along(np.tile([0.0, 0.0, np.pi, 0.0], (N + 1, 1)), np.zeros((N, plant.nu)))[0]
    P = control.dare(A, B, Q, R)[0]
    return kp.KoopmanMPC(model, N, Q=Q, Q_terminal=P, R=R, u_min=m.u_min, u_max=m.u_max, x_min=m.x_min,
                         x_max=m.x_max, prediction="relifted", sqp_iterations=iterations)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--train", metavar="FOLDER", help="train the ELU lift and save it here")
    group.add_argument("--model", metavar="FOLDER", help="a lift trained with --train")
    parser.add_argument("--epochs", type=int, default=400, help="training epochs at most (early stopping)")
    parser.add_argument("--iterations", type=int, default=1, help="QPs a control step (default 1)")
    args = parser.parse_args()
    if args.epochs < 1 or args.iterations < 1:
        parser.error(f"--epochs, --iterations: expected positive integers, got {args.epochs}, {args.iterations}")
    problem = load_problem("cartpole")
    plant, m = problem.plant_at(1), problem.mpc
    if args.train:
        train_lift(problem, plant, args.train, args.epochs)
        return
    controllers = {"Koopman MPC (bilinear, re-lifted)": relifted_mpc(problem, plant, args.model, args.iterations),
                   "NMPC (true model)": kp.NMPC(plant, m.horizon, Q=np.diag(m.Q), R=np.diag(m.R), u_min=m.u_min,
                                                u_max=m.u_max, x_min=m.x_min, x_max=m.x_max)}
    table = case_table(problem, plant, controllers)
    print(f"N = {m.horizon}, abs(F) <= 2, abs(x) <= 1, {problem.task.duration:g} s on the true plant; lift {args.model}")
    print(table)

if __name__ == "__main__":
    main()
