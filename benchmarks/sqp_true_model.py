"""Koopman MPC's sequence of QPs, given the *true* cart-pole instead of a learned model: does the
method swing up when the model is exact? Separates the algorithm from the model's accuracy.

    .venv/bin/python benchmarks/sqp_true_model.py [--terminal-heavy] [--iterations 1] [--mass-error 0.01]
                                                  [--warm-start shifted] [--horizon 40]

The plant is wrapped as a "lifted model" whose lift is the identity and whose step and Jacobians
are the plant's own (RK4), so ``kp.KoopmanMPC`` runs its bilinear path (condensed Gauss-Newton QPs,
real-time iteration) on exact dynamics, with the cart-pole problem's weights (Q on every step);
``--terminal-heavy`` weighs steps 1..N-1 with Q / 10 and step N with 10 Q instead. NMPC (IPOPT) on
the same cost beside it. Each case of problems/cartpole.py runs 8 s on the true plant.
``--mass-error e`` gives both controllers a model whose pole mass is (1 + e) times the plant's:
how exact must a model be for this task? ``--warm-start shifted`` replays the previous plan as it
is instead of tracking it (``kp.KoopmanMPC(warm_start=...)``); ``--horizon`` replaces the problem's N
(30) for both controllers.
"""
from __future__ import annotations

import argparse

import casadi as ca
import numpy as np

import koopoc as kp
from koopoc.app.problems import load_problem
from koopoc.app.report import plain_table
from koopoc.app.run import task_passed


class TruePlantModel(kp.LiftedModel):
    """The plant in LiftedModel's clothes: y = x, y+ = F(x, u), exact discrete Jacobians. N is a
    zero placeholder so that Koopman MPC takes its sequential-QP path, which uses only
    ``advance`` and ``jacobians``."""

    def __init__(self, plant):
        x = ca.SX.sym("x", plant.nx)
        identity = ca.Function("lift", [x], [x])
        super().__init__(identity, identity, np.eye(plant.nx), np.zeros((plant.nx, plant.nu)), np.eye(plant.nx),
                         dt=plant.dt, N=np.zeros((plant.nu, plant.nx, plant.nx)), state_names=plant.state_names,
                         input_names=plant.input_names, angles=plant.angles, kind="true plant")
        self.plant = plant

    def advance(self, Y, U):
        return np.stack([self.plant.step(y, u) for y, u in zip(Y, U)])

    def jacobians(self, y, u):
        lin = self.plant.linearize(y, u)
        return lin.Ad, lin.Bd


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--terminal-heavy", action="store_true", help="Q / 10 on steps 1..N-1, 10 Q at N")
    parser.add_argument("--iterations", type=int, default=1, help="QPs per step (default 1: real-time iteration)")
    parser.add_argument("--mass-error", type=float, default=0.0, help="relative error of the models' pole mass")
    parser.add_argument("--warm-start", choices=("tracked", "shifted"), default="tracked",
                        help="where each step's first QP starts (default: the previous plan, tracked)")
    parser.add_argument("--horizon", type=int, help="control intervals ahead (default: the problem's)")
    args = parser.parse_args()
    if not args.mass_error > -1:
        parser.error(f"--mass-error: expected a fraction above -1 (a positive pole mass), got {args.mass_error}")
    problem = load_problem("cartpole")
    plant, m = problem.plant_at(1), problem.mpc
    horizon = m.horizon if args.horizon is None else args.horizon
    if horizon < 1:
        parser.error(f"--horizon: expected a positive number of control intervals, got {horizon}")
    model = plant if not args.mass_error else \
        kp.plants.CartPole(dt=plant.dt, **dict(plant.params, m=plant.params["m"] * (1 + args.mass_error)))
    Q = Q_terminal = np.diag(m.Q)
    if args.terminal_heavy:
        Q, Q_terminal = Q / 10, 10 * Q
    weights = dict(Q=Q, Q_terminal=Q_terminal, R=np.diag(m.R), u_min=m.u_min, u_max=m.u_max, x_min=m.x_min,
                   x_max=m.x_max)
    controllers = {"SQP on the plant's equations": kp.KoopmanMPC(TruePlantModel(model), horizon,
                                                                 sqp_iterations=args.iterations,
                                                                 warm_start=args.warm_start, **weights),
                   "NMPC (IPOPT)": kp.NMPC(model, horizon, **weights)}
    table = case_table(problem, plant, controllers)
    print(f"N = {horizon}, Q = {np.diag(Q).tolist()} on steps 1..N-1, {np.diag(Q_terminal).tolist()} at N, "
          f"{args.iterations} QP(s) a step, warm start {args.warm_start}, the models' pole mass {1 + args.mass_error:g} times the plant's")
    print(table)


def case_table(problem, plant, controllers: dict) -> str:
    """Each controller on each of the problem's cases, applied to ``plant``: pass, settling time,
    median step and failed solves, as a plain table."""
    steps = int(round(problem.task.duration / plant.dt))
    rows = []
    for label, x0, target in problem.task.cases:
        for name, controller in controllers.items():
            res = kp.simulate(plant, controller, np.asarray(x0, float), np.tile(target, (steps + 1, 1)), steps=steps)
            settled = res.settling_time(problem.task.tolerance)
            rows.append([label, name, "yes" if task_passed(problem, res) else "NO",
                         "-" if not np.isfinite(settled) else f"{settled:.2f}", f"{res.metrics['solve_ms_p50']:.2f}",
                         str(res.metrics["failed_solves"])])
    return plain_table([["case", "controller", "passes", "settled [s]", "step p50 [ms]", "failed"], *rows])


if __name__ == "__main__":
    main()
