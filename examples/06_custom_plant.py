"""Your own plant in a few lines: a damped pendulum driven by a torque, stabilised upright by NMPC.

    .venv/bin/python examples/06_custom_plant.py
"""
import casadi as ca
import numpy as np

import koopoc as kp

x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)           # (angle, rate), torque
g, l, b = 9.81, 0.5, 0.1
pendulum = kp.Plant(ca.vertcat(x[1], -g / l * ca.sin(x[0]) - b * x[1] + u[0]), dt=0.05, x=x, u=u,
                    state_names=("phi", "omega"), input_names=("tau",), state_units=("rad", "rad/s"),
                    input_units=("N m",), u_min=-3.0, u_max=3.0, angles=("phi",), name="pendulum")

nmpc = kp.NMPC(pendulum, horizon=40, Q=[10.0, 0.1], R=0.01, initial_guess=np.full((40, 1), 1.0))
upright = np.tile([np.pi, 0.0], (201, 1))   # 10 s
result = kp.simulate(pendulum, nmpc, x0=[0.0, 0.0], reference=upright)

print(f"final angle error {result.error[-1, 0]:+.2e} rad, "
      f"settled after {result.settling_time([0.05, np.inf]):.2f} s, "
      f"solve time p50 {result.metrics['solve_ms_p50']:.1f} ms, failed solves {result.metrics['failed_solves']}")
