"""Averaging lifted models (koopoc.koopman.ensemble): the average's step is the members' mean, in
the lifted and the re-lifted prediction, on the numpy and the CasADi path, and it is a model
like any other (files, Koopman MPC)."""
import casadi as ca
import numpy as np
import pytest

import koopoc as kp
from koopoc.koopman.ensemble import average
from koopoc.mpc.prediction import NetworkReliftedPrediction, ReliftedPrediction, relifted_prediction


@pytest.fixture(scope="module")
def members():
    """Three bilinear refits of briefly trained cart-pole lifts: two seeds on one data set (same
    scaling) and one on other data (another scaling)."""
    plant = kp.plants.CartPole(dt=0.05)
    box = dict(x0_low=[-0.8, -1, -np.pi, -5], x0_high=[0.8, 1, np.pi, 5])
    data = kp.data.random_excitation(plant, 12, 15, seed=3, **box)
    other = kp.data.random_excitation(plant, 12, 15, seed=4, **box)
    out = []
    for seed, d in ((0, data), (1, data), (2, other)):
        deep = kp.DeepKoopman(4, 1, num_real=2, num_complex_pairs=2, widths=(12, 12), activation="elu", seed=seed,
                              ignorable=("x",), periodic_angles=True).fit(d, epochs=2)
        out.append(deep.refit(d, keep_eigen_form=False, input_form="bilinear").to_lifted())
    return out


def _mean_rollout(models, x0, U):
    steps = [relifted_prediction(m, len(U)).step for m in models]
    X = [x0]
    for u in U:
        X.append(np.mean([step(X[-1], u) for step in steps], axis=0))
    return np.array(X)


def test_the_average_steps_as_the_mean_of_its_members(members):
    x0, U = np.array([0.2, -0.3, 2.5, 1.0]), np.random.default_rng(2).uniform(-2, 2, (12, 1))
    same_scaling = average(members[:2])
    assert isinstance(relifted_prediction(same_scaling, 12), NetworkReliftedPrediction)
    np.testing.assert_allclose(relifted_prediction(same_scaling, 12).rollout(x0, U), _mean_rollout(members[:2], x0, U),
                               rtol=0, atol=1e-10)
    mixed = average(members)                  # another scaling: no common network, the compiled path
    assert mixed.lift_network is None and mixed.k == 4 + 3 * 6
    np.testing.assert_allclose(ReliftedPrediction(mixed, 12).rollout(x0, U), _mean_rollout(members, x0, U),
                               rtol=0, atol=1e-10)
    # one lifted step from lift(x): the state rows are the members' mean
    y = mixed.lift(x0)
    one = np.mean([m.decode(m.advance(m.lift(x0)[None], U[:1]))[0] for m in members], axis=0)
    np.testing.assert_allclose(mixed.decode(mixed.advance(y[None], U[:1]))[0], one, rtol=0, atol=1e-12)


def test_the_stacked_network_and_its_jacobians_match_the_compiled_average(members):
    model = average(members[:2])
    fast, reference = relifted_prediction(model, 10), ReliftedPrediction(model, 10)
    x0, U = np.array([-0.4, 0.5, -1.0, 2.0]), np.random.default_rng(5).uniform(-2, 2, (10, 1))
    X = reference.rollout(x0, U)
    np.testing.assert_allclose(fast.rollout(x0, U), X, rtol=0, atol=1e-10)
    for (A_f, B_f), (A_r, B_r) in zip(fast.jacobians_along(X, U), reference.jacobians_along(X, U)):
        np.testing.assert_allclose(A_f, A_r, rtol=0, atol=1e-10)
        np.testing.assert_allclose(B_f, B_r, rtol=0, atol=1e-10)


def test_the_average_is_saved_loaded_and_controlled_like_any_model(members, tmp_path):
    model = average(members[:2])
    back = kp.load(model.save(tmp_path / "avg"))
    assert back.kind == "ensemble" and back.lift_network is not None
    x0, U = np.array([0.1, 0.0, 3.0, 0.0]), np.zeros((5, 1))
    np.testing.assert_array_equal(back.predict(x0, U), model.predict(x0, U))
    mpc = kp.KoopmanMPC(back, 10, Q=[10.0, 1.0, 10.0, 1.0], R=0.01, u_min=-2, u_max=2, prediction="relifted")
    u = mpc(x0, np.tile([0.0, 0.0, np.pi, 0.0], (11, 1)))
    assert mpc.stats.success and np.all(np.abs(u) <= 2 + 1e-9)


def test_average_refuses_what_it_cannot_average(members):
    with pytest.raises(kp.KoopocError, match="at least two"):
        average(members[:1])
    x = ca.SX.sym("x", 2)
    identity = ca.Function("lift", [x], [x])
    small = kp.LiftedModel(identity, identity, np.eye(2), np.ones((2, 1)), np.eye(2), dt=0.05)
    with pytest.raises(kp.KoopocError, match=r"models\[1\]: expected nx=4"):
        average([members[0], small])
    phi = ca.Function("lift", [x], [ca.vertcat(x[0] ** 2, x[1])])
    no_state = kp.LiftedModel(phi, identity, np.eye(2), np.ones((2, 1)), None, dt=0.05)
    with pytest.raises(kp.KoopocError, match="state-inclusive"):
        average([small, no_state])
