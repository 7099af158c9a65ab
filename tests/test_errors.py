"""koopoc's error classes: one base, and a subclass for what a caller means to catch.

Every error is a KoopocError (the CLI's one-line handling catches that); a bad argument is an
ArgumentError (also a ValueError), a damaged, changed or incompatible file a FileError, a failed
solve or training a SolverError or TrainingError. The messages are the ones the checks always gave.
"""
import json

import casadi as ca
import numpy as np
import pandas as pd
import pytest

import koopoc as kp
from koopoc import errors
from koopoc.data import historian
from koopoc.data import ocp as ocp_module


def linear_model():
    """y = [x, x^2], a small linear lifted model with a read-out C."""
    x, y = ca.SX.sym("x", 1), ca.SX.sym("y", 2)
    return kp.LiftedModel(ca.Function("lift", [x], [ca.vertcat(x, x ** 2)]), ca.Function("decode", [y], [y[0]]),
                          A=[[0.95, 0.05], [0.0, 0.9]], B=[[0.1], [0.0]], C=[[1.0, 0.0]], dt=0.1,
                          state_names=["p"], input_names=["f"])


@pytest.mark.parametrize("cls", [kp.ArgumentError, kp.FileError, kp.SolverError, kp.TrainingError,
                                 kp.MissingExtra])
def test_every_class_is_a_koopoc_error(cls):
    assert issubclass(cls, kp.KoopocError)
    assert cls is getattr(errors, cls.__name__)


def test_an_argument_error_is_a_value_error_and_the_base_stays_one():
    assert issubclass(kp.ArgumentError, ValueError)
    assert issubclass(kp.KoopocError, ValueError)      # code written before the subclasses still catches
    assert issubclass(kp.MissingExtra, ImportError)
    for cls in (kp.FileError, kp.SolverError, kp.TrainingError):
        assert not issubclass(cls, kp.ArgumentError)


def test_the_shared_checks_raise_argument_errors_with_their_messages():
    with pytest.raises(kp.ArgumentError, match=r"^Q: expected shape \(2, 2\), got \(3,\)$"):
        errors.as_array([1.0, 2.0, 3.0], "Q", (2, 2))
    with pytest.raises(kp.ArgumentError, match="expected finite values, got nan at index"):
        errors.as_array([1.0, np.nan], "x")
    with pytest.raises(kp.ArgumentError, match=r"u bounds: expected lower <= upper"):
        errors.as_bounds(1.0, 0.0, 1, "u")
    with pytest.raises(kp.ArgumentError, match=r"^solver: expected one of \['daqp', 'osqp'\], got 'x'$"):
        errors.check_choice("x", "solver", {"osqp", "daqp"})
    with pytest.raises(kp.ArgumentError, match="^horizon: expected a positive integer, got 0$"):
        errors.check_positive(0, "horizon", integer=True)
    with pytest.raises(kp.ArgumentError, match="expected distinct names"):
        errors.as_names(["a", "a"], 2, "x", "state_names")
    with pytest.raises(kp.ArgumentError, match="angles: expected state indices"):
        errors.as_angle_indices([5], ("a", "b"))


def test_a_bad_shape_or_option_to_koopman_mpc_is_an_argument_error():
    model = linear_model()
    with pytest.raises(kp.ArgumentError, match=r"^Q: expected a 1x1 matrix, got shape \(3, 3\)$"):
        kp.KoopmanMPC(model, horizon=5, Q=np.eye(3), R=1.0)
    with pytest.raises(kp.ArgumentError, match="horizon"):
        kp.KoopmanMPC(model, horizon=0, Q=1.0, R=1.0)
    mpc = kp.KoopmanMPC(model, horizon=5, Q=1.0, R=1.0)
    with pytest.raises(ValueError, match="x: expected"):             # an ArgumentError is a ValueError
        mpc(np.array([np.nan]), np.zeros((6, 1)))


def test_a_bad_trajectories_argument_and_index_are_argument_errors():
    with pytest.raises(kp.ArgumentError, match="u: expected 1 trajectories"):
        kp.Trajectories(x=np.zeros((1, 3, 1)), u=np.zeros((2, 2, 1)), dt=0.1)
    data = kp.Trajectories(x=np.zeros((2, 3, 1)), u=np.zeros((2, 2, 1)), dt=0.1)
    with pytest.raises(IndexError):                        # still an IndexError for iteration
        data[5]
    with pytest.raises(kp.ArgumentError):
        data[5]


def test_a_tampered_or_foreign_model_folder_is_a_file_error(tmp_path):
    folder = linear_model().save(tmp_path / "m")
    np.savez(folder / "matrices.npz", **{**dict(np.load(folder / "matrices.npz")), "A": np.eye(2)})
    with pytest.raises(kp.FileError, match="changed since the model was saved"):
        kp.load(folder)
    with pytest.raises(kp.FileError, match="no model here"):
        kp.load(tmp_path)
    folder = linear_model().save(tmp_path / "n")
    header = json.loads((folder / "model.json").read_text())
    (folder / "model.json").write_text(json.dumps({**header, "format_version": 99}))
    with pytest.raises(kp.FileError, match="format version 99"):
        kp.load(folder)
    with pytest.raises(kp.ArgumentError, match="folder: expected a model folder's path"):
        kp.load(3)


def test_a_model_folder_whose_arrays_do_not_make_a_model_is_a_file_error(tmp_path):
    # the hashes are rewritten, so only the content checks can find the wrong shape of A
    from koopoc.files import sha256

    folder = linear_model().save(tmp_path / "m")
    arrays = dict(np.load(folder / "matrices.npz"))
    np.savez(folder / "matrices.npz", **{**arrays, "A": np.eye(3)})
    header = json.loads((folder / "model.json").read_text())
    header["files"]["matrices.npz"] = sha256(folder / "matrices.npz")
    (folder / "model.json").write_text(json.dumps(header))
    with pytest.raises(kp.FileError, match=str(folder)):
        kp.load(folder)


def test_a_changed_controller_folder_is_a_file_error(tmp_path):
    model = linear_model()
    folder = kp.save_controller(tmp_path / "c", model, horizon=5, Q=1.0, R=1.0)
    header = json.loads((folder / "model" / "model.json").read_text())
    (folder / "model" / "model.json").write_text(json.dumps({**header, "dt": 0.2}))
    with pytest.raises(kp.FileError, match="changed since the controller was saved"):
        kp.load_controller(folder)

    folder = kp.save_controller(tmp_path / "d", model, horizon=5, Q=1.0, R=1.0)
    header = json.loads((folder / "controller.json").read_text())
    header["settings"]["horizon"] = -1           # passed the checks when saved; edited since
    (folder / "controller.json").write_text(json.dumps(header))
    with pytest.raises(kp.FileError, match="^horizon: expected a positive integer, got -1$"):
        kp.load_controller(folder)
    header["settings"] = {"colour": "red"}
    (folder / "controller.json").write_text(json.dumps(header))
    with pytest.raises(kp.FileError, match="settings this koopoc cannot build"):
        kp.load_controller(folder)
    with pytest.raises(kp.ArgumentError, match="horizon"):           # refused before anything is written
        kp.save_controller(tmp_path / "e", model, horizon=0, Q=1.0, R=1.0)
    (tmp_path / "f").write_text("not a folder")
    with pytest.raises(kp.FileError, match="expected a folder to write into, got a file"):
        kp.save_controller(tmp_path / "f", model, horizon=5, Q=1.0, R=1.0)


def test_damaged_data_files_are_file_errors_and_a_bad_frame_an_argument_error(tmp_path):
    data = kp.Trajectories(x=np.zeros((2, 3, 1)), u=np.zeros((2, 2, 1)), dt=0.1)
    npz, js = data.save(tmp_path / "d")
    js.write_text("{not json")
    with pytest.raises(kp.FileError, match="could not read the trajectory header"):
        kp.Trajectories.load(tmp_path / "d")
    (tmp_path / "t.csv").write_text("trajectory,t,x\n0,0.0,1.0\n")
    with pytest.raises(kp.FileError, match="expected column 'u'"):
        kp.Trajectories.from_csv(tmp_path / "t.csv", states=["x"], inputs=["u"])

    frame = pd.DataFrame({"time": ["2026-01-01T00:00:00Z", "2026-01-01T00:00:01Z"], "Q": [1.0, 2.0]})
    frame.to_csv(tmp_path / "h.csv", index=False)
    with pytest.raises(kp.FileError, match=r"h\.csv: input 'F': expected a column 'F'"):
        historian.read(tmp_path / "h.csv", states=["Q"], inputs=["F"])
    with pytest.raises(kp.ArgumentError, match="^frame: input 'F': expected a column 'F'"):
        historian.read(frame, states=["Q"], inputs=["F"])
    with pytest.raises(kp.FileError, match="no historian file"):
        historian.read(tmp_path / "absent.csv", states=["Q"], inputs=["F"])


def test_no_solved_ocp_is_a_solver_error(monkeypatch):
    # every IPOPT solve reported failed: there is no trajectory to return and no fallback
    monkeypatch.setattr(ocp_module._Solver, "solve", lambda self, index, x0, xT, rng: {
        "ok": False, "index": index, "status": "Infeasible_Problem_Detected", "attempts": 4})
    plant = kp.plants.CartPole()
    with pytest.raises(kp.SolverError, match="expected at least one solved OCP, got 0 of 2"):
        kp.data.ocp_sample(plant, 2, horizon_time=1.0, n_intervals=10,
                           sample_boundary=lambda rng: (np.zeros(4), np.zeros(4)))


def test_the_command_line_still_prints_every_subclass_in_one_line(tmp_path, capsys):
    from koopoc.app.cli import main

    (tmp_path / "model.json").write_text("{broken")           # a FileError from convert-model
    assert main(["convert-model", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"koopoc: error: {tmp_path / 'model.json'}: expected a model header")
    assert len(err.strip().splitlines()) == 1
