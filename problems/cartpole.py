"""The cart-pole (thesis section 4.2): Koopman MPC on a Deep Koopman model, and on its bilinear
refit, against NMPC on the true model. Balancing upright at x* = 0 and x* = 1 from tilted starts at
rest (|theta - pi| = 0.3), and the swing-up from rest, whatever its outcome (a constant-B lift
cannot represent the sign flip of the input's effect between hanging and upright; the bilinear
form can). With |F| <= 2 a pole at rest tilted more than 0.283 rad cannot be caught directly (the
best push does not reverse its fall), so from 0.3 rad every controller must let it swing down and
bring it back up: the balancing cases are partial swing-ups.

Data: the thesis's eq. 3.20 swing-up OCPs (T = 5 s, |F| <= 2, |x| <= 1), short random-input
runs started near upright, so that the model has seen the region it must balance in, and short
random-input runs from states across the whole swing, so that it has seen the pole move and be
pushed everywhere, not only along optimal swing-ups.

Model: the Deep Koopman lift with ELU activations (smooth Jacobians, which the sequence of QPs
runs on), blind to the cart's position and 2 pi-periodic in the pole's angle (the plant is both),
trained from three seeds on the data and its mirror image (the plant is symmetric under
negating every state and the force). Each lift's bilinear refit holds the rests (hanging, upright, the cart
anywhere in [-1, 1]) exactly; their state rows are then refitted on the average's 20-step
re-lifted error (``rollout_refit``, the rests still held), and the bilinear Koopman MPC runs on
the average, re-lifted, three QPs a step, with the average's own LQR cost-to-go at upright as
the terminal weight; it ships as a controller folder (``koopoc ship-controller cartpole``). The
linear Koopman MPC runs on the first lift as trained."""
import numpy as np

import koopoc as kp


def swingups_and_upright(plant, seed=0, progress=False, n_ocp=150, n_upright=50, upright_steps=40, n_swing=400,
                         swing_steps=20):
    """OCP swing-ups (thesis algorithm 2) joined with random excitation around upright and from
    states across the whole swing."""
    swingups = kp.data.ocp_sample(plant, n_ocp, horizon_time=5.0, sample_boundary=kp.data.cartpole_swingup_boundary,
                                  seed=seed, progress=progress, workers=2)
    upright = kp.data.random_excitation(plant, n_upright, upright_steps, x0_low=[-0.8, -0.5, np.pi - 0.4, -0.5],
                                        x0_high=[0.8, 0.5, np.pi + 0.4, 0.5], hold=5, seed=seed + 1)
    swing = kp.data.random_excitation(plant, n_swing, swing_steps, x0_low=[-0.8, -1, -np.pi, -7],
                                      x0_high=[0.8, 1, np.pi, 7], hold=1, seed=seed + 2)
    return kp.Trajectories.concatenate([swingups, upright, swing])



problem = kp.Problem(
    name="cartpole",
    plant=kp.plants.CartPole,
    dt=0.05,
    description=__doc__,
    data=kp.DataSpec(swingups_and_upright, params={"n_ocp": 150, "n_upright": 50, "n_swing": 400}, seed=0),
    model=kp.ModelSpec(
        deep={"num_real": 30, "num_complex_pairs": 30, "widths": (80, 80), "include_state": True,
              "activation": "elu", "ignorable": ("x",), "periodic_angles": True, "stable": False},
        # stable, time_limit, a4, select, refit, window_stride, min_epoch_batches, threads,
        # extend_runs: the settings the shipped models were trained with, which are no longer the
        # defaults (issue 21); the upright pole is a growing mode, which stable=False lets the lift
        # have
        training={"num_shifts": 10, "num_shifts_middle": 10, "epochs": 400, "patience": 40, "time_limit": None,
                  "a4": 0.0, "select": "loss", "refit": False, "window_stride": 1, "min_epoch_batches": 0,
                  "threads": None, "extend_runs": None},
        shipped={1: "models/cartpole"},
        bilinear_refit=True,
        ensemble_seeds=(1, 2),
        rollout_refit={"horizon": 20, "stride": 20, "max_iter": 30},
        controllers={1: ("Deep Koopman, bilinear refit, average of 3", "models/cartpole-controller")},
        symmetry=((-1.0, -1.0, -1.0, -1.0), (-1.0,)),     # (x, v, theta, omega, F) -> (-x, ...)
        equilibria=tuple(([p, 0.0, theta, 0.0], [0.0]) for p in np.linspace(-1, 1, 9) for theta in (0.0, np.pi)),
        baselines=(("DMDc", kp.dictionaries.Identity),),
    ),
    mpc=kp.MPCSpec(horizon=30, Q=(10.0, 1.0, 10.0, 1.0), R=(1e-2,), u_min=(-2.0,), u_max=(2.0,),
                   x_min=(-1.0, -np.inf, -np.inf, -np.inf), x_max=(1.0, np.inf, np.inf, np.inf),
                   # three QPs a step, stopped once a QP's step moves the force by less than 1 mN
                   # (2.5e-4 of its 4 N range: at rest the first QP's plan is already converged);
                   # a QP keeps the last Jacobians while the plan has moved less than 40 mN since
                   # (the same closed loops, to the settling time and excursion printed, on 24
                   # cases: docs/guide/cartpole.rst, "Twelfth session")
                   sqp_iterations=3, sqp_tolerance=2.5e-4, sqp_relinearise_above=0.01, bilinear_prediction="relifted",
                   terminal_lqr_at=([0.0, 0.0, np.pi, 0.0], [0.0]),
                   koopman_state_margin=(0.02, 0.0, 0.0, 0.0)),
    task=kp.SetpointTask(cases=(
        ("balance x*=0 from theta=pi-0.3", [0.0, 0.0, np.pi - 0.3, 0.0], [0.0, 0.0, np.pi, 0.0]),
        ("balance x*=0 from theta=pi+0.3", [0.0, 0.0, np.pi + 0.3, 0.0], [0.0, 0.0, np.pi, 0.0]),
        ("balance x*=1 from theta=pi-0.3", [1.0, 0.0, np.pi - 0.3, 0.0], [1.0, 0.0, np.pi, 0.0]),
        ("balance x*=1 from theta=pi+0.3", [1.0, 0.0, np.pi + 0.3, 0.0], [1.0, 0.0, np.pi, 0.0]),
        ("swing-up x*=0 from rest", [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, np.pi, 0.0]),
        ("swing-up x*=1 from rest", [0.0, 0.0, 0.0, 0.0], [1.0, 0.0, np.pi, 0.0]),
    ), duration=8.0, tolerance=(0.05, np.inf, 0.05, np.inf)),
    search_space={"num_shifts": (1, 30), "num_shifts_middle": (1, 30), "num_real": (2, 40),
                  "num_complex_pairs": (0, 40), "lr": (1e-4, 3e-3)},
)
