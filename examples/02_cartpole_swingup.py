"""Cart-pole: NMPC swings the pole up from rest; Koopman MPC (constant B) tries the same.

    .venv/bin/python examples/02_cartpole_swingup.py
"""
from pathlib import Path

import numpy as np
from _common import size

import koopoc as kp

pole = kp.plants.CartPole(dt=0.05)
steps = size(160, 20)
upright = np.tile([0.0, 0.0, np.pi, 0.0], (steps + 1, 1))
judged = [0.05, np.inf, 0.05, np.inf]                     # |x - x*| and |theta - pi|

if Path("models/cartpole/model.json").exists():
    model = kp.load("models/cartpole")                    # trained by `koopoc train cartpole`
else:                                                     # a plain linear model of swing-up data
    data = kp.data.ocp_sample(pole, size(20, 3), horizon_time=5.0,
                              sample_boundary=kp.data.cartpole_swingup_boundary, seed=0)
    model = kp.EDMD(kp.dictionaries.Identity()).fit(data)

for name, controller in (("NMPC", kp.NMPC(pole, size(60, 20), Q=[10, 1, 10, 1], R=1e-2)),
                         ("Koopman MPC", kp.KoopmanMPC(model, size(60, 20), Q=[10, 1, 10, 1], R=1e-2,
                                                       u_min=-2, u_max=2))):
    res = kp.simulate(pole, controller, np.zeros(4), upright)
    print(f"{name:12s} upright over the last second: {res.holds_over_last(judged, 1.0)}, "
          f"settled at {res.settling_time(judged):.2f} s, solve p50 {res.metrics['solve_ms_p50']:.2f} ms")
