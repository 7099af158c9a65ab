"""Your own plant end to end: data, a Deep Koopman model, Koopman MPC against NMPC (Van der Pol).

    .venv/bin/python examples/04_vanderpol_end_to_end.py
"""
import numpy as np
from _common import size

import koopoc as kp

plant = kp.plants.VanDerPol(dt=0.02, u_min=-2.0, u_max=2.0)
data = kp.data.random_excitation(plant, size(100, 10), size(200, 50), x0_low=[-1.5, -1.5], x0_high=[1.5, 1.5],
                                 hold=10, seed=0)
train, val, test = data.split((0.8, 0.1, 0.1), seed=0)
deep = kp.DeepKoopman(2, 1, num_real=4, num_complex_pairs=3, widths=(40, 40)).fit(
    train, val, num_shifts=10, num_shifts_middle=10, time_limit=size(60, 3))
print("test loss:", f"{deep.loss_terms(test, num_shifts=10, num_shifts_middle=10)['unregularised']:.2e}")

steps = size(250, 30)
t = np.arange(steps + 1) * plant.dt
reference = np.column_stack([0.5 * np.sin(0.5 * t), 0.125 * np.cos(0.5 * t)])   # a slow orbit
for name, controller in (("Koopman MPC", kp.KoopmanMPC(deep, 25, Q=[10, 1], R=0.1, u_min=-2, u_max=2)),
                         ("NMPC", kp.NMPC(plant, 25, Q=[10, 1], R=0.1))):
    res = kp.simulate(plant, controller, [1.0, 0.0], reference)
    m = res.metrics
    print(f"{name:12s} MAE {m['mae']:.3e}  solve p50 {m['solve_ms_p50']:.3f} ms  failed {m['failed_solves']}")
