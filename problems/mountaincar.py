"""gymnasium's MountainCarContinuous-v0, learned from the environment alone (kp.plants.Gymnasium: no
equations, only env.step): from five seeded resets, drive the car up the right hill to the goal
(position >= 0.45 with velocity >= 0, the environment's own termination) within 400 steps, with
Koopman MPC on the Deep Koopman model and on two EDMD models, beside an energy-pumping rule that
needs no model (push in the direction of the velocity). The force (|u| <= 1) is too weak to climb
directly: the car must swing back and forth. NMPC does not run: the plant is a black box.

The state is the observation (position, velocity), which is the environment's whole state; one
env.step is one unit of its time (the equations are written per step), so dt = 1. Energy in the
report is the sum of u^2 over the steps to the goal; gymnasium's return for an episode that reaches
the goal is 100 - 0.1 times it.

Outcome (as measured): the energy-pumping rule reaches the goal from every start in 106-109 steps;
Koopman MPC (one QP a step, horizon 60) on every model pushes right throughout and never gets
there. With a fixed horizon the QP's plan does pump, but it puts the pumping at the end of the
horizon and starts with a push right; re-planned every step, that first push is all that is ever
applied. The same happens on the exact linearisation about the valley floor at horizons 60 to 220,
so this is the receding fixed-horizon quadratic cost, not only the models' error (a shrinking
horizon on the exact linearisation pumps; on the learned models, whose 50-step error is 0.12 in
position, it did not reach the goal either)."""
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
        training={"num_shifts": 20, "num_shifts_middle": 20, "epochs": 60, "patience": 15, "time_limit": 240.0},
        # no least-squares refit: on this data it made the model's test loss 1000 times worse
        # (1.1e-2 -> 14, one-step MAE 1.1e-3 -> 6.7e-2)
        shipped={1: "models/mountaincar"},
        baselines=(("DMDc", kp.dictionaries.Identity),
                   ("RBF EDMD", lambda: kp.dictionaries.ThinPlateRBF(30, seed=0))),
    ),
    mpc=kp.MPCSpec(horizon=60, Q=(10.0, 1.0), R=(1e-3,), x_min=(-np.inf, -np.inf), x_max=(np.inf, np.inf)),
    task=GoalTask(seeds=(0, 1, 2, 3, 4), target=(0.55, 0.0), goal_low=(0.45, 0.0),
                  goal_high=(np.inf, np.inf), max_steps=400),
    baseline_controllers=(("energy pumping rule", EnergyPumping),),
)
