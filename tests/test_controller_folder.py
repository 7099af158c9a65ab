"""A Koopman controller saved as one folder and loaded in one call gives the same inputs."""
import json

import casadi as ca
import numpy as np
import pytest

import koopoc as kp


def bilinear_model():
    """y = [x, x^2] with a bilinear input term: a small model the re-lifted SQP runs on."""
    x, y = ca.SX.sym("x", 1), ca.SX.sym("y", 2)
    return kp.LiftedModel(ca.Function("lift", [x], [ca.vertcat(x, x ** 2)]), ca.Function("decode", [y], [y[0]]),
                          A=[[0.95, 0.05], [0.0, 0.9]], B=[[0.1], [0.0]], C=[[1.0, 0.0]], dt=0.1,
                          N=[[[0.0, 0.0], [0.02, 0.0]]], state_names=["p"], input_names=["f"])


SETTINGS = dict(horizon=8, Q=[[10.0]], R=0.1, Q_terminal=np.array([[25.0]]), u_min=-1.0, u_max=1.0,
                x_min=-np.inf, x_max=2.0, prediction="relifted", sqp_iterations=2)


def closed_loop(mpc, steps=12):
    mpc.reset()
    x, ref, us = np.array([0.2]), np.full((9, 1), 0.8), []
    for _ in range(steps):
        u = mpc(x, ref)
        us.append(u)
        x = mpc.model.advance(mpc.model.lift(x)[None], u[None])[0][:1]
    return np.array(us)


def test_a_saved_controller_loads_and_acts_alike(tmp_path):
    model = bilinear_model()
    folder = kp.save_controller(tmp_path / "c", model, description="test", **SETTINGS)
    loaded = kp.load_controller(folder)
    built = kp.KoopmanMPC(model, **SETTINGS)
    assert loaded.prediction == "relifted" and loaded.sqp_iterations == 2
    np.testing.assert_array_equal(loaded.x_max, [2.0])
    assert np.isneginf(loaded.x_min[0])
    np.testing.assert_allclose(closed_loop(loaded), closed_loop(built), rtol=0, atol=1e-12)
    header = json.loads((folder / "controller.json").read_text())
    assert header["description"] == "test" and sorted(p.name for p in folder.iterdir()) == ["controller.json", "model"]


def test_a_changed_or_bad_controller_folder_is_refused(tmp_path):
    model = bilinear_model()
    folder = kp.save_controller(tmp_path / "c", model, horizon=5, Q=1.0, R=1.0)
    header = json.loads((folder / "model" / "model.json").read_text())
    header["dt"] = 0.2
    (folder / "model" / "model.json").write_text(json.dumps(header))
    with pytest.raises(kp.KoopocError, match="changed since the controller was saved"):
        kp.load_controller(folder)
    with pytest.raises(kp.KoopocError, match="horizon"):
        kp.save_controller(tmp_path / "d", model, horizon=0, Q=1.0, R=1.0)
    assert not (tmp_path / "d").exists()
    folder = kp.save_controller(tmp_path / "e", model, horizon=5, Q=1.0, R=1.0)
    header = json.loads((folder / "controller.json").read_text())
    header["settings"]["colour"] = "red"
    (folder / "controller.json").write_text(json.dumps(header))
    with pytest.raises(kp.KoopocError, match="settings this koopoc cannot build"):
        kp.load_controller(folder)
    with pytest.raises(kp.KoopocError, match="no controller here"):
        kp.load_controller(tmp_path)


@pytest.mark.slow
def test_the_shipped_dubins_controllers_load_and_koopoc_run_uses_them(tmp_path, monkeypatch):
    from koopoc.app.problems import load_problem
    from koopoc.app.run import shipped_controllers

    monkeypatch.chdir(tmp_path)                 # found from any working directory
    problem = load_problem("dubins")
    for multiple, (label, folder) in problem.model.controllers.items():
        loaded = shipped_controllers(problem, multiple)
        mpc = loaded[label]
        assert mpc.model.dt == problem.dt * multiple and mpc.prediction == "relifted"
        assert mpc.gauss_newton == "riccati" and mpc.horizon == problem.mpc.horizon
        assert shipped_controllers(problem, multiple, retrain=True) == {}


SWING_UP = """
import sys; sys.modules["torch"] = None                  # as where torch is not installed
import numpy as np, koopoc as kp
from koopoc.resources import root
mpc = kp.load_controller(root() / "models" / "cartpole-controller")
res = kp.simulate(kp.plants.CartPole(dt=0.05), mpc, np.zeros(4), np.tile([{target}, 0, np.pi, 0], (161, 1)), steps=160)
np.save(sys.argv[1], res.x); print(res.metrics["failed_solves"])
"""


@pytest.mark.parametrize("target", [0.5, -0.5])    # targets the cart-pole problem does not have
@pytest.mark.slow
def test_the_shipped_cartpole_controller_swings_up_from_another_folder_without_torch(tmp_path, target):
    import subprocess
    import sys

    script = SWING_UP.format(target=target)
    assert len(script.strip().splitlines()) == 6       # the guard line and the five that do it
    out = subprocess.run([sys.executable, "-c", script, str(tmp_path / "x.npy")], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] == "0"                 # no failed solve
    x = np.load(tmp_path / "x.npy")
    last = x[-21:]                                       # the task's criterion: the final second within 5 cm / 0.05 rad
    assert np.all(np.abs(last[:, 0] - target) <= 0.05)
    assert np.all(np.abs(np.angle(np.exp(1j * (last[:, 2] - np.pi)))) <= 0.05)
    assert "cache" not in " ".join(p.name for p in tmp_path.iterdir())   # nothing generated here
