"""gymnasium's MountainCarContinuous-v0, learned from the environment alone (kp.plants.Gymnasium: no
equations, only env.step): from five seeded resets, drive the car up the right hill to the goal
(position >= 0.45 with velocity >= 0, the environment's own termination) within 400 steps, with
Koopman MPC on the Deep Koopman model, its bilinear refit and two EDMD models, beside an
energy-pumping rule that needs no model (push in the direction of the velocity). The force
(|u| <= 1) is too weak to climb directly: the car must swing back and forth. NMPC does not run:
the plant is a black box.

The state is the observation (position, velocity), which is the environment's whole state; one
env.step is one unit of its time (the equations are written per step), so dt = 1. Energy in the
report is the sum of u^2 over the steps to the goal; gymnasium's return for an episode that reaches
the goal is 100 - 0.1 times it.

Controller of record: Koopman MPC on the bilinear refit of the Deep Koopman lift (A, B and N
fitted by least squares on the learned lift), predicting re-lifted (x+ = C(A lift(x) + B u +
u N lift(x)), a nonlinear model on x), three QPs a step, horizon 60, with a terminal weight on
position 100 times the stage weight (Q_terminal = (1000, 0) beside Q = (10, 1)). It ships as a
controller folder (``koopoc ship-controller mountaincar``) that ``koopoc run`` loads.

Outcome (as measured): the energy-pumping rule reaches the goal from every start in 106-109 steps;
the controller of record in 71-75, with less energy (about 72 against 107). What makes it: the
terminal weight, on a nonlinear predictor. With the stage cost alone, pushing right keeps the car
nearer the target over a 60-step horizon than swinging left first, so the plan starts with a push
right and, re-planned every step, never swings; a heavy weight on the end of the plan makes only
plans that end at the goal cheap, and within 60 steps those swing left first. The same cost on the
models' own lifted linear predictors (the Deep Koopman model as trained, DMDc, RBF EDMD), whose
50-step error is 0.12 in position, reaches the goal in none of the cases; with a terminal weight
10 times the stage weight, or a horizon of 40, the re-lifted refit reaches it in 1-2 of 5."""
import numpy as np

import koopoc as kp
from koopoc.problem import GoalTask

ENV = "MountainCarContinuous-v0"


def mountaincar(dt=1.0):
    return kp.plants.Gymnasium(ENV, dt=1.0, state_names=("position", "velocity")).with_dt(dt)


class EnergyPumping:
    """Push with the full force in the direction of the velocity (rightwards from rest): every
    push adds mechanical energy, so the swings grow until the car crosses the goal."""

    horizon, stats = 0, None

    def __init__(self, plant):
        self.u_max = float(plant.u_max[0])

    def reset(self):
        pass

    def __call__(self, x, reference, u_reference=None):
        return np.array([self.u_max if x[1] >= 0 else -self.u_max])


problem = kp.Problem(
    name="mountaincar",
    plant=mountaincar,
    dt=1.0,
    description=__doc__,
    data=kp.DataSpec(kp.data.random_excitation,
                     params={"n_traj": 300, "n_steps": 200, "x0_low": [-1.2, -0.07], "x0_high": [0.6, 0.07],
                             "hold": 20},
                     seed=0),
    model=kp.ModelSpec(
        deep={"num_real": 4, "num_complex_pairs": 4, "widths": (32, 32), "include_state": True, "activation": "elu"},
        # extend_runs=None: the setting the shipped model was trained with, no longer the default
        training={"num_shifts": 20, "num_shifts_middle": 20, "epochs": 60, "patience": 15, "time_limit": 240.0,
                  "extend_runs": None},
        # no least-squares refit: on this data it made the model's test loss 1000 times worse
        # (1.1e-2 -> 14, one-step MAE 1.1e-3 -> 6.7e-2)
        shipped={1: "models/mountaincar"},
        bilinear_refit=True,
        controllers={1: ("Deep Koopman, bilinear refit", "models/mountaincar-controller")},
        baselines=(("DMDc", kp.dictionaries.Identity),
                   ("RBF EDMD", lambda: kp.dictionaries.ThinPlateRBF(30, seed=0))),
    ),
    # the terminal weight on position, 100 x the stage weight, is what makes the plan swing (10 x
    # reached the goal in 2 of 5 cases); sqp_iterations and the re-lifted prediction apply to the
    # bilinear refit, the linear models get one QP a step on their lifted predictor
    mpc=kp.MPCSpec(horizon=60, Q=(10.0, 1.0), R=(1e-3,), Q_terminal=(1000.0, 0.0), x_min=(-np.inf, -np.inf),
                   x_max=(np.inf, np.inf), sqp_iterations=3, bilinear_prediction="relifted"),
    task=GoalTask(seeds=(0, 1, 2, 3, 4), target=(0.55, 0.0), goal_low=(0.45, 0.0),
                  goal_high=(np.inf, np.inf), max_steps=400),
    baseline_controllers=(("energy pumping rule", EnergyPumping),),
)
