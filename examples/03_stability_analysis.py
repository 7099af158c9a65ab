"""Stability analysis of a trained lifted model with python-control.

    .venv/bin/python examples/03_stability_analysis.py
"""
from pathlib import Path

import numpy as np
from _common import size

import koopoc as kp

if Path("models/dubins/model.json").exists():
    model = kp.load("models/dubins")
else:
    data = kp.data.dubins_bezier(n_traj=size(20, 5), n_points=size(500, 100), seed=0)
    model = kp.DeepKoopman(4, 2, num_real=4, num_complex_pairs=4, stable=True, rho_max=0.9999).fit(
        data, time_limit=size(30, 2)).to_lifted()

lam = kp.analysis.eigenvalues(model)
print(f"lifted dimension {model.k}, spectral radius {kp.analysis.spectral_radius(model):.6f}, "
      f"stable (all |lambda| < 1): {kp.analysis.is_stable(model)}")
print("slowest continuous-time eigenvalues [1/s]:", np.round(np.sort_complex(kp.analysis.continuous_eigenvalues(model))[-4:], 4))
print(f"controllability rank {kp.analysis.controllability_rank(model)} of {model.k}")
sys = kp.analysis.to_statespace(model)                   # python-control StateSpace(A, B, C, 0, dt)
print(f"python-control: {sys.nstates} states, {sys.ninputs} inputs, {sys.noutputs} outputs, dt = {sys.dt}")
Path("runs").mkdir(exist_ok=True)
kp.analysis.plot_eigenvalues(model).savefig("runs/eigenvalues.png", dpi=110)
print("figure: runs/eigenvalues.png")
