"""Run by .ci/run in a virtual environment made with `pip install .` (no extras), from a folder
outside the checkout: koopoc serves its shipped models without torch, and says what to install
for learning."""
import importlib.util
import os
import sys

import numpy as np

assert importlib.util.find_spec("torch") is None, "this check needs an environment without torch"
import koopoc as kp  # noqa: E402
from koopoc.app.problems import load_problem  # noqa: E402
from koopoc.app.run import koopman_mpc  # noqa: E402

assert not os.path.exists("problems"), "run me outside the checkout"
problem = load_problem("dubins")                  # found in <prefix>/share/koopoc, not the working folder
model = kp.load(problem.model.shipped[1])
plant = problem.plant_at(1)
mpc = koopman_mpc(problem, plant, model)
t = np.arange(60) * plant.dt
reference = np.column_stack([t, 0.1 * t, np.full_like(t, np.arctan(0.1)), np.full_like(t, 1.0)])
result = kp.simulate(plant, mpc, reference[0], reference, steps=30)
assert result.metrics["failed_solves"] == 0 and np.isfinite(result.x).all()
kp.analysis.to_statespace(model)
# the shipped cart-pole controller swings the pole up to a target its problem does not have
from koopoc.resources import root  # noqa: E402
cartpole = kp.load_controller(root() / "models" / "cartpole-controller")
swing = kp.simulate(kp.plants.CartPole(dt=0.05), cartpole, np.zeros(4), np.tile([0.5, 0, np.pi, 0], (161, 1)), steps=160)
last = swing.x[-21:]
assert swing.metrics["failed_solves"] == 0 and np.all(np.abs(last[:, 0] - 0.5) <= 0.05), last[:, 0]
assert np.all(np.abs(np.angle(np.exp(1j * (last[:, 2] - np.pi)))) <= 0.05), last[:, 2]
try:
    kp.DeepKoopman
except kp.KoopocError as exc:
    assert "koopoc[learn]" in str(exc) and "\n" not in str(exc), exc
else:
    raise AssertionError("kp.DeepKoopman without torch should say what to install")
assert "torch" not in sys.modules
print("no-torch check: koopoc serves the shipped Dubins model and its Koopman MPC, and swings the cart-pole up "
      "with its shipped controller, without torch")
