"""LiftedModel: prediction against a hand rollout, save/load, and corrupt folders."""
import json

import casadi as ca
import numpy as np
import pytest

import koopoc as kp


def quadratic_lift_model():
    """y = [x, x^2] with y+ = A y + B u: a hand-checkable lifted model with a linear read-out."""
    x = ca.SX.sym("x", 1)
    y = ca.SX.sym("y", 2)
    lift = ca.Function("lift", [x], [ca.vertcat(x, x**2)])
    decode = ca.Function("decode", [y], [y[0]])
    A = np.array([[0.9, 0.1], [0.0, 0.81]])
    B = np.array([[0.5], [0.0]])
    return kp.LiftedModel(lift, decode, A, B, C=[[1.0, 0.0]], dt=0.1, state_names=["p"], x_std=[2.0])


def test_predict_matches_a_hand_rollout_single_and_batched():
    m = quadratic_lift_model()
    U = np.array([[1.0], [-1.0], [0.5]])
    y = np.array([0.3, 0.09])
    expected = [0.3]
    for u in U:
        y = m.A @ y + m.B @ u
        expected.append(y[0])
    np.testing.assert_allclose(m.predict([0.3], U)[:, 0], expected, rtol=1e-14)
    batch = m.predict(np.array([[0.3], [-1.0]]), np.stack([U, U]))
    np.testing.assert_allclose(batch[0, :, 0], expected, rtol=1e-14)
    assert batch.shape == (2, 4, 1) and batch[1, 0, 0] == -1.0
    np.testing.assert_allclose(m.lift(np.array([[2.0]])), [[2.0, 4.0]])


def test_save_load_round_trip(tmp_path):
    m = quadratic_lift_model()
    loaded = kp.load(m.save(tmp_path / "m"))
    np.testing.assert_array_equal(loaded.A, m.A)
    np.testing.assert_array_equal(loaded.x_std, [2.0])
    assert loaded.state_names == ("p",)
    U = np.ones((5, 1))
    np.testing.assert_allclose(loaded.predict([0.2], U), m.predict([0.2], U), rtol=0, atol=0)


@pytest.mark.parametrize("damage, match", [
    (lambda f: (f / "model.json").unlink(), "no model here"),
    (lambda f: (f / "model.json").write_text("{not json"), "corrupt model header"),
    (lambda f: (f / "model.json").write_text(json.dumps({"format": "other"})), "not a koopoc model"),
    (lambda f: (f / "model.json").write_text(
        (f / "model.json").read_text().replace('"format_version": 1', '"format_version": 99')), "format version"),
    (lambda f: (f / "matrices.npz").write_bytes((f / "matrices.npz").read_bytes()[:40]), "matrices.npz"),
    (lambda f: (f / "lift.casadi").write_text("garbage"), "lift.casadi"),
    (lambda f: (f / "model.json").write_text(
        (f / "model.json").read_text().replace('"k": 2', '"k": 3')), "disagree on the sizes"),
])
def test_damaged_folder_raises_a_koopoc_error(tmp_path, damage, match):
    folder = quadratic_lift_model().save(tmp_path / "m")
    damage(folder)
    with pytest.raises(kp.KoopocError, match=match):
        kp.load(folder)


def test_bad_construction():
    x = ca.SX.sym("x", 1)
    f = ca.Function("f", [x], [x])
    with pytest.raises(kp.KoopocError, match="A"):
        kp.LiftedModel(f, f, A=np.eye(2), B=[[1.0]], dt=0.1)
    with pytest.raises(kp.KoopocError, match="x_std"):
        kp.LiftedModel(f, f, A=[[1.0]], B=[[1.0]], dt=0.1, x_std=[0.0])
    with pytest.raises(kp.KoopocError, match="lift, decode"):
        kp.LiftedModel(lambda v: v, f, A=[[1.0]], B=[[1.0]], dt=0.1)
