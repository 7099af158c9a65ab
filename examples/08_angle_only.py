"""The angle alone, noisy: a pendulum held upright by Koopman MPC that never measures its rate.

A torque-limited pendulum (|tau| <= 5 N m: it can hold itself still only within 0.53 rad of
upright) starts tilted by up to 0.5 rad, some starts moving, and must be within 0.05 rad of
upright over the last of 5 s. Three controllers, each Koopman MPC (N = 20) with the same cost (10 theta^2 +
0.01 tau^2 a step, the rate not weighed) on a model learned by EDMD with a linear lift:

- full state: the model learned from the measured angle and rate, the controller shown the
  true state;
- Kalman filter: the same model, the controller shown the steady-state Kalman filter's estimate
  from the angle alone, with sensor noise of 0.01 rad;
- delay coordinates: a model learned from the noisy angle and the torque alone (no rate in the
  data either), its state the delay vector [theta_k, ..., theta_{k-d+1}, tau_{k-1}, ...], which
  kp.DelayObserver assembles from the same noisy measurements; the controller weighs only the
  current angle (weights of zero on the delayed entries). With d = 1 (no history) the model has
  no rate and the same controller does not hold the pendulum; d = 2 and 3 do.

Unlike the cart-pole's position (examples/07), the pendulum's whole state is observable from its
angle, so the angle alone is enough for the task. With --deep, Deep Koopman delay models
(DeepKoopman(1, 1, delays=d), default training settings, 1-2 minutes each) run beside them.

    .venv/bin/python examples/08_angle_only.py [--deep]
"""
import sys

import casadi as ca
import numpy as np
from _common import size

import koopoc as kp

x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)       # (angle from upright, rate), torque per inertia
g, l, b = 9.81, 1.0, 0.1
pendulum = kp.Plant(ca.vertcat(x[1], g / l * ca.sin(x[0]) - b * x[1] + u[0]), dt=0.05, x=x, u=u,
                    state_names=("theta", "omega"), input_names=("tau",), state_units=("rad", "rad/s"),
                    input_units=("N m",), u_min=-5.0, u_max=5.0, name="pendulum")

# short runs (0.75 s) from near upright: longer ones fall over, and a linear fit across the whole
# circle is no model of the upright pendulum
data = kp.data.random_excitation(pendulum, size(300, 150), 15, x0_low=[-0.6, -1.5], x0_high=[0.6, 1.5],
                                 u_low=-5, u_high=5, hold=3, seed=0)
train, held_out = data.split((0.8, 0.2), seed=0)
noise = 0.01


def angle_only(runs, seed):
    """What a sensor of the angle alone records: the angle with its noise (other seeds than the loop's)."""
    rng = np.random.default_rng(seed)
    return kp.Trajectories([xs[:, :1] + noise * rng.standard_normal((len(xs), 1)) for xs in runs.x_list],
                           runs.u_list, runs.dt, state_names=("theta",), input_names=runs.input_names)


angles = angle_only(train, 100)

lift = kp.dictionaries.Polynomial(1, include_constant=False)
full = kp.EDMD(lift, equilibria=[(np.zeros(2), [0.0])], regularization=1e-9).fit(train)
mpc = kp.KoopmanMPC(full, 20, Q=[10, 0], R=1e-2, plant=pendulum)
kf = kp.KalmanFilter(full, ["theta"], noise_std=noise, data=train, x0=np.zeros(2))

steps = 100
upright = np.zeros((steps + 1, 2))
judged = [0.05, np.inf]                           # |theta| < 0.05 rad
starts = [[0.5, 0.0], [-0.4, 0.0], [0.2, 0.8], [-0.1, -1.0]][:size(4, 2)]
seeds = range(size(3, 1))
rows = []                                          # (controller, start, seed, result)
for i, x0 in enumerate(starts):
    rows.append(("full state", i, "-", kp.simulate(pendulum, mpc, x0, upright)))
    for seed in seeds:
        rows.append(("Kalman filter, angle only", i, seed,
                     kp.simulate(pendulum, mpc, x0, upright, measurement=["theta"], noise_std=noise, seed=seed,
                                 estimator=kf)))
# the data's only state is the angle: the delay lift needs no `observed`
delay_models = [(f"delay coordinates, d={d}", d,
                 kp.EDMD(kp.dictionaries.Delay(d, lift), regularization=1e-9).fit(angles)) for d in (1, 2, 3)]
if "--deep" in sys.argv[1:]:
    delay_models += [(f"Deep Koopman delay, d={d}", d, kp.DeepKoopman(1, 1, num_real=4, num_complex_pairs=4, delays=d)
                      .fit(angles, angle_only(held_out, 101))) for d in (2, 3)]
for label, d, model in delay_models:
    observer = kp.DelayObserver(pendulum, ["theta"], delays=d)
    Q = np.zeros(model.nx)
    Q[0] = 10.0                                    # the current angle, as above; its history informs the plan
    # input bounds given, not plant=: the plant's state names are not the delay vector's
    delay_mpc = kp.KoopmanMPC(model, 20, Q=Q, R=1e-2, u_min=pendulum.u_min, u_max=pendulum.u_max)
    for i, x0 in enumerate(starts):
        for seed in seeds:
            rows.append((label, i, seed,
                         kp.simulate(pendulum, delay_mpc, x0, upright, measurement=["theta"], noise_std=noise,
                                     seed=seed, estimator=observer)))

print(f"pendulum upright, {steps * pendulum.dt:.0f} s from {len(starts)} starts, angle noise std {noise} rad; "
      f"judged over the last second (|theta| < 0.05 rad)")
print(f"  {'controller':27s} start seed  holds  settled  MAE theta  step p50")
for name, i, seed, res in rows:
    print(f"  {name:27s} {i:5d} {seed!s:>4s}  {res.holds_over_last(judged, 1.0)!s:5s}  "
          f"{res.settling_time(judged):5.2f} s  {res.metrics['mae_per_state']['theta']:.4f}     "
          f"{res.metrics['solve_ms_p50']:.2f} ms")
for name in dict.fromkeys(r[0] for r in rows):
    held = [r[3].holds_over_last(judged, 1.0) for r in rows if r[0] == name]
    settled = [r[3].settling_time(judged) for r in rows if r[0] == name and r[3].holds_over_last(judged, 1.0)]
    when = f", settled {min(settled):.2f}-{max(settled):.2f} s" if settled else ""
    print(f"{name}: {sum(held)} of {len(held)} held{when}")
