"""The Dubins car (thesis section 4.1): track held-out Bezier trajectories with Koopman MPC on the
Deep Koopman model, beside Polynomial(3) EDMD, RBF EDMD, DMDc, a bilinear EDMD on the car's own
features and NMPC on the true model, at the data's dt and five times it.

The car-feature lift y = (x, y, theta, v, cos theta, sin theta, v cos theta, v sin theta) makes the
continuous-time car exactly bilinear in y and u (the inputs turn and speed up the velocity), so its
bilinear EDMD, re-lifted every step, is the controller that tracks at both intervals: with no
bounds on the car, one Gauss-Newton step a control step by a Riccati recursion (koopoc/mpc/rti.py).
"""
import casadi as ca

import koopoc as kp

D = kp.dictionaries


def car_features(x):
    """The state, then cos and sin of the heading and the velocity's two components."""
    theta, v = x[2], x[3]
    return ca.vertcat(x, ca.cos(theta), ca.sin(theta), v * ca.cos(theta), v * ca.sin(theta))


problem = kp.Problem(
    name="dubins",
    plant=kp.plants.DubinsCar,
    dt=0.01,
    description=__doc__,
    data=kp.DataSpec(kp.data.dubins_bezier, params={"n_traj": 70, "n_points": 1000}, seed=0,
                     points_param="n_points"),
    model=kp.ModelSpec(
        # stable, time_limit, a4, select, refit, window_stride, min_epoch_batches, threads,
        # extend_runs: the settings the shipped models were trained with, which are no longer the
        # defaults (issue 21)
        deep={"num_real": 10, "num_complex_pairs": 10, "widths": (80, 80), "include_state": True, "stable": False},
        training={"num_shifts": 7, "num_shifts_middle": 7, "epochs": 60, "time_limit": None, "a4": 0.0,
                  "select": "loss", "refit": False, "window_stride": 1, "min_epoch_batches": 0, "threads": None,
                  "extend_runs": None},
        refit=True,
        shipped={1: "models/dubins", 5: "models/dubins-x5"},
        controllers={1: ("car-feature EDMD, bilinear", "models/dubins-controller"),
                     5: ("car-feature EDMD, bilinear", "models/dubins-controller-x5")},
        baselines=(("Polynomial(3) EDMD", lambda: D.Polynomial(3)),
                   ("RBF EDMD", lambda: D.ThinPlateRBF(50, seed=0)),
                   ("DMDc", D.Identity),
                   ("car-feature EDMD, bilinear", lambda: D.Custom(car_features, 8, includes_state=True, name="car"),
                    {"input_form": "bilinear"})),
    ),
    mpc=kp.MPCSpec(horizon=20, Q=(100.0, 100.0, 10.0, 10.0), R=(1e-2, 1e-2), use_input_reference=True,
                   bilinear_prediction="relifted", jit=True),
    task=kp.TrackingTask(n_references=5, intervals=(1, 5), mae_max=1.32e-3),
    search_space={"num_shifts": (1, 30), "num_shifts_middle": (1, 30), "num_real": (2, 30),
                  "num_complex_pairs": (0, 30), "widths": [(40, 40), (80, 80), (128, 128)],
                  "lr": (1e-4, 3e-3)},
    sweep_training={"epochs": 40},
)
