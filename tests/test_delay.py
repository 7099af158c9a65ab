"""Time-delay coordinates (koopoc.data.delay) and the Delay dictionary, against hand-built stacks."""
import numpy as np
import pytest

import koopoc as kp
from koopoc.errors import KoopocError


def small_data(seed=0):
    rng = np.random.default_rng(seed)
    xs = [rng.normal(size=(T + 1, 3)) for T in (6, 9)]
    us = [rng.normal(size=(T, 2)) for T in (6, 9)]
    return kp.Trajectories(xs, us, dt=0.1, state_names=("p", "v", "a"), input_names=("F", "G"),
                           state_units=("m", "m/s", "rad"), input_units=("N", "N"), angles=("a",))


def test_delay_embed_matches_hand_built_stacks():
    data = small_data()
    z = kp.data.delay_embed(data, 3, observed=["a", "p"])
    assert z.state_names == ("a", "p", "a[k-1]", "p[k-1]", "a[k-2]", "p[k-2]", "F[k-1]", "G[k-1]", "F[k-2]", "G[k-2]")
    assert z.angles == (0, 2, 4)
    assert z.state_units == ("rad", "m") * 3 + ("N", "N") * 2
    assert z.nx == kp.data.delay_size(2, 2, 3) == 10
    assert z.meta["delay"] == {"delays": 3, "observed": ["a", "p"], "source_states": ["p", "v", "a"]}
    for (x, u), (zx, zu) in zip(data, z):
        o = x[:, [2, 0]]
        T = len(u)
        assert zx.shape == (T - 1, 10) and zu.shape == (T - 2, 2)
        for row, k in enumerate(range(2, T + 1)):      # z_k for k = d - 1 ... T
            hand = np.concatenate([o[k], o[k - 1], o[k - 2], u[k - 1], u[k - 2]])
            np.testing.assert_array_equal(zx[row], hand)
            np.testing.assert_array_equal(kp.data.delay_vector(o[k - 2:k + 1], u[k - 2:k]), hand)
        np.testing.assert_array_equal(zu, u[2:])


def test_one_delay_is_the_observation_itself():
    data = small_data()
    z = kp.data.delay_embed(data, 1, observed=[1])
    for (x, u), (zx, zu) in zip(data, z):
        np.testing.assert_array_equal(zx, x[:, [1]])
        np.testing.assert_array_equal(zu, u)


def test_delay_embed_refusals():
    data = small_data()
    with pytest.raises(KoopocError, match="at least delays=8 samples.*got 7 in trajectory 0"):
        kp.data.delay_embed(data, 8)
    with pytest.raises(KoopocError, match="observed: expected state indices"):
        kp.data.delay_embed(data, 2, observed=["theta"])
    with pytest.raises(KoopocError, match="observed: expected each state at most once"):
        kp.data.delay_embed(data, 2, observed=["p", 0])
    with pytest.raises(KoopocError, match="delays: expected a positive integer"):
        kp.data.delay_embed(data, 0)


def test_delay_edmd_fits_on_the_delay_vector_and_recovers_a_second_order_plant_from_its_position():
    # p_{k+1} = 1.8 p_k - 0.9 p_{k-1} + 0.1 u_k: exactly linear in z_k = (p_k, p_{k-1}, u_{k-1})
    rng = np.random.default_rng(1)
    U = rng.normal(size=(5, 40, 1))
    P = np.zeros((5, 41, 1))
    P[:, 1] = rng.normal(size=(5, 1))
    for k in range(1, 40):
        P[:, k + 1] = 1.8 * P[:, k] - 0.9 * P[:, k - 1] + 0.1 * U[:, k]
    data = kp.Trajectories(P, U, dt=0.1, state_names=("p",), input_names=("u",))
    lift = kp.dictionaries.Delay(2)
    model = kp.EDMD(lift).fit(data)
    assert model.nx == 3 and model.state_names == ("p", "p[k-1]", "u[k-1]")
    np.testing.assert_allclose(model.A, [[1.8, -0.9, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], atol=1e-9)
    np.testing.assert_allclose(model.B, [[0.1], [0.0], [1.0]], atol=1e-9)
    assert model.info["dictionary"] == {"type": "delay", "delays": 2, "observed": None,
                                        "base": {"type": "identity"}}
    z = lift.embed(data)
    np.testing.assert_allclose(model.predict(z.x_list[0][0], z.u_list[0]), z.x_list[0], atol=1e-8)


def test_delay_dictionary_composes_with_a_base_and_round_trips_through_its_config(tmp_path):
    data = small_data()
    lift = kp.dictionaries.Delay(2, kp.dictionaries.Polynomial(2), observed=["p", "a"])
    nz = kp.data.delay_size(2, 2, 2)
    assert lift.includes_state and lift.n_features(nz) == kp.dictionaries.Polynomial(2).n_features(nz)
    Z = np.concatenate(lift.embed(data).x_list)
    np.testing.assert_array_equal(lift.evaluate(Z), kp.dictionaries.Polynomial(2).evaluate(Z))
    again = kp.dictionaries.from_config(lift.config())
    assert isinstance(again, kp.dictionaries.Delay) and again.config() == lift.config()
    model = kp.EDMD(lift, regularization=1e-6).fit(data)
    model.save(tmp_path / "m")
    loaded = kp.load(tmp_path / "m")
    assert loaded.state_names == model.state_names and loaded.info["dictionary"]["type"] == "delay"
    np.testing.assert_allclose(loaded.lift(Z[:3]), model.lift(Z[:3]), rtol=1e-12)
    with pytest.raises(KoopocError, match="base: expected a koopoc dictionary other than Delay"):
        kp.dictionaries.Delay(2, lift)


def test_deep_koopman_delay_encoder_trains_on_the_delay_vector_and_saves_as_data(tmp_path):
    torch = pytest.importorskip("torch")
    data = small_data()
    model = kp.DeepKoopman(2, 2, num_real=2, num_complex_pairs=1, widths=(8,), delays=3, observed=["a", "p"])
    assert model.nx == kp.data.delay_size(2, 2, 3) == 10
    model.fit(data, epochs=2, batch_size=8, min_epoch_batches=0, num_shifts=2, num_shifts_middle=2)
    z = kp.data.delay_embed(data, 3, observed=["a", "p"])
    assert model.state_names == z.state_names and model.data_angles == z.angles == (0, 2, 4)
    Z = np.concatenate(z.x_list)
    with torch.no_grad():      # the network's lift of the hand-built delay vectors
        Y = model.torch_module().encode(torch.tensor(Z)).numpy()
    np.testing.assert_allclose(model.lift(Z), Y, rtol=1e-12)
    lifted = model.to_lifted()
    assert lifted.nx == 10 and lifted.state_names == z.state_names
    np.testing.assert_allclose(lifted.lift(Z[:4]), Y[:4], rtol=1e-9, atol=1e-12)
    assert np.isfinite(model.loss_terms(data, num_shifts=2, num_shifts_middle=2)["total"])
    model.save(tmp_path / "deep")
    for again in (kp.DeepKoopman.load(tmp_path / "deep"), kp.load(tmp_path / "deep")):
        assert again.nx == 10 and again.state_names == z.state_names
        np.testing.assert_allclose(again.predict(Z[0], z.u_list[0][:3]), model.predict(Z[0], z.u_list[0][:3]),
                                   rtol=1e-9, atol=1e-12)
    with pytest.raises(kp.KoopocError, match="observed: expected nx=2 measured states, got 1"):
        kp.DeepKoopman(2, 2, num_real=1, num_complex_pairs=0, delays=2, observed=["a"])
