"""Dubins car: Koopman MPC on the shipped Deep Koopman model against NMPC on the true model.

    .venv/bin/python examples/01_dubins_koopman_vs_nmpc.py
"""
from pathlib import Path

from _common import size

import koopoc as kp

car = kp.plants.DubinsCar(dt=0.01)
data = kp.data.dubins_bezier(car, n_traj=size(70, 10), n_points=size(1000, 150), seed=0)
train, val, test = data.split((0.8, 0.1, 0.1), seed=0)

if Path("models/dubins/model.json").exists() and len(data) == 70:
    model = kp.load("models/dubins")                     # trained by `koopoc train dubins`
else:
    model = kp.DeepKoopman(4, 2, num_real=10, num_complex_pairs=10).fit(
        train, val, time_limit=size(90, 3)).to_lifted()

N, Q, R = 20, [100, 100, 10, 10], [1e-2, 1e-2]
x_ref, u_ref = test[0]
for name, controller in (("Koopman MPC", kp.KoopmanMPC(model, N, Q, R)), ("NMPC", kp.NMPC(car, N, Q, R))):
    res = kp.simulate(car, controller, x_ref[0], x_ref, steps=len(u_ref) - N, u_reference=u_ref)
    m = res.metrics
    print(f"{name:12s} MAE {m['mae']:.2e}  solve p50 {m['solve_ms_p50']:.3f} ms  failed {m['failed_solves']}")
