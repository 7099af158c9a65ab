"""Partial, noisy observations: the cart-pole held upright with only its position and angle measured.

The rates are not measured and the sensors are noisy (5 mm, 0.01 rad). A Kalman filter on the
lifted model (process covariance from the model's one-step residuals on its training data)
gives Koopman MPC the state it acts on, beside the same controller given the full state. A
bilinear model runs on its time-varying counterpart. With the angle alone the pole is still held
up, the cart's position (which the angle does not reveal) no longer. Last, a time-delay lift
learned from the position and angle alone predicts as far as the full-state model does.

    .venv/bin/python examples/07_partial_observation.py
"""
import numpy as np
from _common import size

import koopoc as kp

pole = kp.plants.CartPole(dt=0.05)
upright = np.array([0.0, 0.0, np.pi, 0.0])
spread = np.array([0.3, 0.3, 0.2, 0.3])
data = kp.data.random_excitation(pole, size(200, 60), 10, x0_low=upright - spread, x0_high=upright + spread,
                                 u_low=-1, u_high=1, hold=3, seed=0)
train, test = data.split((0.8, 0.2), seed=0)

# An affine lift (the state and a constant: gravity's pull is affine in theta around pi) with
# the upright rest held fixed, linear or bilinear in the force.
lift = kp.dictionaries.Polynomial(1, include_constant=True)
models = {form: kp.EDMD(lift, equilibria=[(upright, [0.0])], input_form=form, regularization=1e-9).fit(train)
          for form in ("linear", "bilinear")}

measured, noise = ["x", "theta"], [0.005, 0.01]
steps = size(100, 60)
reference = np.tile(upright, (steps + 1, 1))
judged = [0.05, np.inf, 0.05, np.inf]               # |x| < 5 cm and |theta - pi| < 0.05 rad
starts = [upright + [0.2, 0.0, 0.15, 0.0], upright + [-0.1, 0.2, -0.1, 0.3]]

print(f"cart-pole upright, {steps * pole.dt:.1f} s from {len(starts)} starts; measured {measured} with noise "
      f"std {noise}; judged over the last second (|x| < 0.05 m, |theta - pi| < 0.05 rad)")
for form, model in models.items():
    mpc = kp.KoopmanMPC(model, 20, Q=[10, 1, 10, 1], R=1e-2, u_min=-2, u_max=2)
    # the constant gain (linear model only), and the covariance propagated from the training
    # states' spread, which corrects the first guess (upright at rest) faster
    filters = {"time-varying KF": kp.KalmanFilter(model, measured, noise_std=noise, data=train, x0=upright,
                                                  steady_state=False)}
    if not model.bilinear:
        filters = {"steady-state KF": kp.KalmanFilter(model, measured, noise_std=noise, data=train, x0=upright),
                   **filters}
    for i, x0 in enumerate(starts):
        rows = [("full state", kp.simulate(pole, mpc, x0, reference))]
        for name, kf in filters.items():
            for seed in range(size(3, 1)):
                rows.append((f"{name}, seed {seed}", kp.simulate(pole, mpc, x0, reference, measurement=measured,
                                                                 noise_std=noise, seed=seed, estimator=kf)))
        for name, res in rows:
            rmse = res.metrics.get("estimate_rmse_per_state")
            rates = "" if rmse is None else f", rate estimate RMSE {rmse['xdot']:.3f} m/s, {rmse['thetadot']:.3f} rad/s"
            print(f"  {form:8s} start {i}  {name:26s} holds upright: {res.holds_over_last(judged, 1.0)!s:5s} "
                  f"settled {res.settling_time(judged):.2f} s, MAE {res.metrics['mae']:.4f}{rates}")

# The angle alone: the pole is still held up, but the cart's position, which the pole's motion
# does not reveal (the dynamics do not depend on it), is weighted lightly and no longer held.
model = models["linear"]
mpc = kp.KoopmanMPC(model, 20, Q=[1, 1, 10, 1], R=1e-2, u_min=-2, u_max=2)
kf = kp.KalmanFilter(model, ["theta"], noise_std=0.01, data=train, x0=upright)
print("only the angle measured (steady-state KF, Q_x = 1), judged on the angle:")
for i, x0 in enumerate(starts):
    for seed in range(size(3, 1)):
        res = kp.simulate(pole, mpc, x0, reference, measurement=["theta"], noise_std=0.01, seed=seed, estimator=kf)
        print(f"  start {i}, seed {seed}: pole upright over the last second: "
              f"{res.holds_over_last([np.inf, np.inf, 0.05, np.inf], 1.0)!s:5s} the cart ends at "
              f"x = {res.x[-1, 0]:+.3f} m (largest |x| {np.abs(res.x[:, 0]).max():.3f} m)")

# A time-delay lift from the measured position and angle alone: with d = 1 (no history) the rates
# are missing and the prediction fails; two or more samples of history hold them.
horizon = 5
errors = {}
full = models["linear"]
for x, u in test:
    errors.setdefault("full state", []).append(np.abs(full.predict(x[3], u[3:3 + horizon])[-1] - x[3 + horizon])[[0, 2]])
for d in (1, 2, 4):
    delay = kp.dictionaries.Delay(d, lift, observed=measured)
    model = kp.EDMD(delay, regularization=1e-9).fit(train)
    for z, u in delay.embed(test):       # z_k starts at k = d - 1: the same times as above
        k = 3 - (d - 1)
        errors.setdefault(f"delay d={d}", []).append(np.abs(model.predict(z[k], u[k:k + horizon])[-1]
                                                            - z[k + horizon])[:2])
print(f"{horizon}-step prediction error on {len(test)} held-out runs (mean |x|, |theta|), from the states at k = 3:")
for name, err in errors.items():
    e = np.mean(err, axis=0)
    print(f"  {name:11s} {e[0]:.4f} m  {e[1]:.4f} rad")
