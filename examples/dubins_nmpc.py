"""NMPC tracking of one Bezier trajectory of the Dubins car, with the flat inputs as input reference.

    .venv/bin/python examples/dubins_nmpc.py
"""
import koopoc as kp
from koopoc.plotting import save_figures

car = kp.plants.DubinsCar(dt=0.01)
data = kp.data.dubins_bezier(car, n_traj=3, n_points=1000, seed=42)
x_ref, u_ref = data[0]

nmpc = kp.NMPC(car, horizon=20, Q=[100, 100, 10, 10], R=[1e-2, 1e-2])
result = kp.simulate(car, nmpc, x_ref[0], x_ref, u_reference=u_ref)

m = result.metrics
print(f"MAE {m['mae']:.2e}, RMSE {m['rmse']:.2e}, solve p50 {m['solve_ms_p50']:.2f} ms, "
      f"p95 {m['solve_ms_p95']:.2f} ms, failed {m['failed_solves']}")
print("figures:", *save_figures({"NMPC": result}, "runs/example-dubins", xy=(0, 1)))
