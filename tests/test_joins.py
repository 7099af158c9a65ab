"""Runs extended by joins (koopoc.data.joins) and the training that uses them (extend_runs)."""
import numpy as np
import pytest

import koopoc as kp
import koopoc.koopman.train  # noqa: F401 (kp.koopman.train below)
from koopoc.app.cards import training_record


def cut(x, u, length, every, dt=0.1):
    """Runs of ``length`` steps starting every ``every`` steps of one long run."""
    starts = range(0, len(u) - length + 1, every)
    return kp.Trajectories([x[s:s + length + 1] for s in starts], [u[s:s + length] for s in starts], dt=dt)


def long_run(steps=400, seed=0):
    """A damped, forced oscillator (x+ = A x + b u, |eig| < 1): no state repeats."""
    rng = np.random.default_rng(seed)
    A = 0.995 * np.array([[np.cos(0.1), -np.sin(0.1)], [np.sin(0.1), np.cos(0.1)]])
    u = rng.uniform(-1, 1, (steps, 1))
    x = np.zeros((steps + 1, 2))
    x[0] = (1.0, 0.0)
    for k in range(steps):
        x[k + 1] = A @ x[k] + np.array([0.0, 0.05]) * u[k, 0]
    return x, u


def test_runs_cut_from_one_run_join_back_into_it():
    x, u = long_run()
    parts = cut(x, u, 100, 25)                       # starts 0, 25, ..., 300
    joined = kp.data.extend_runs(parts, 250, tolerance=0.0)     # exact joins only: the bound is inclusive
    starts = np.arange(0, 301, 25)
    assert joined.largest_join == 0.0 and joined.runs == len(starts)
    # of the equally near states the one with the most steps ahead: the fewest joins
    assert joined.joins == 18
    # a run reaches 250 steps where the long run has them: the starts up to 150
    assert joined.reached == int(np.sum(starts + 250 <= 400))
    for s, xi, ui in zip(starts, joined.data.x_list, joined.data.u_list):
        n = len(ui)      # the others end where no state with half a run ahead is left to join
        assert n == 250 if s <= 150 else 100 <= n < 250 and s + n <= 400
        np.testing.assert_array_equal(xi, x[s:s + n + 1])
        np.testing.assert_array_equal(ui, u[s:s + n])
    assert joined.full().n_traj == joined.reached
    again = kp.data.extend_runs(parts, 250, tolerance=0.0)           # deterministic
    for a, b in zip(again.data.x_list, joined.data.x_list):
        np.testing.assert_array_equal(a, b)


def test_joined_runs_are_runs_of_the_plant_up_to_the_join_distance():
    plant = kp.plants.VanDerPol()
    data = kp.data.random_excitation(plant, 300, 40, x0_low=-1, x0_high=1, u_low=-1, u_high=1, seed=0)
    joined = kp.data.extend_runs(data, 120)
    assert joined.tolerance == pytest.approx(kp.data.median_step(data))
    assert 0 < joined.largest_join <= joined.tolerance and joined.reached >= 10
    full = joined.full()
    X = np.stack(full.x_list)
    simulated = plant.simulate(X[:, 0], np.stack(full.u_list))
    # the plant from each joined run's start under its inputs stays within a few join distances
    # (standardised states) of the joined run over all 120 steps
    gap = np.abs(simulated - X) / data.scaling().x_std
    assert gap.max() < 5 * joined.tolerance
    steps = np.linalg.norm(np.diff(X, axis=1) / data.scaling().x_std, axis=2)
    assert steps.max() < 10 * kp.data.median_step(data)       # no jump: continuous runs


def test_a_run_is_never_joined_to_itself_or_to_a_run_already_in_its_chain():
    x, u = long_run(60)
    # three identical runs: every state meets its own run and the two copies
    data = kp.Trajectories([x[:21]] * 3, [u[:20]] * 3, dt=0.1)
    joined = kp.data.extend_runs(data, 100, tolerance=1e6)
    # the run, then each copy joined once from the nearest state with half a run ahead (step 10)
    assert joined.reached == 0 and joined.joins == 6
    assert joined.data.lengths.tolist() == [40, 40, 40]
    np.testing.assert_array_equal(joined.data.x_list[0][21:], np.concatenate([x[11:21], x[11:21]]))


def test_a_run_is_made_of_at_most_max_joins_joins():
    x, u = long_run(300)
    parts = cut(x, u, 2, 1)              # runs of 2 steps from every step: each join adds 2 steps
    joined = kp.data.extend_runs(parts, 200, tolerance=0.0)
    assert joined.reached == 0 and joined.data.lengths.max() == 2 + 2 * kp.data.joins.MAX_JOINS
    np.testing.assert_array_equal(joined.data.x_list[0], x[:2 + 2 * kp.data.joins.MAX_JOINS + 1])


def test_bad_join_arguments_name_the_field():
    x, u = long_run(40)
    data = cut(x, u, 10, 10)
    for kwargs, message in (({"steps": 0}, "steps"), ({"steps": 20, "tolerance": -1.0}, "tolerance"),
                            ({"steps": 20, "tolerance": float("nan")}, "tolerance"),
                            ({"steps": 20, "tolerance": True}, "tolerance")):
        with pytest.raises(kp.KoopocError, match=message):
            kp.data.extend_runs(data, **kwargs)
    with pytest.raises(kp.KoopocError, match="scale: expected 2 finite positive numbers"):
        kp.data.extend_runs(data, 20, scale=[1.0, 0.0])
    with pytest.raises(kp.KoopocError, match="data: expected koopoc Trajectories, got ndarray"):
        kp.data.extend_runs(x, 20)
    for options, message in (({"extend_runs": 0.5}, "extend_runs: expected None or a finite factor >= 1, got 0.5"),
                             ({"extend_runs": True}, "extend_runs"), ({"join_tolerance": -0.1}, "join_tolerance")):
        with pytest.raises(kp.KoopocError, match=message):
            kp.koopman.train.TrainOptions(**options)


def tiny():
    return kp.DeepKoopman(2, 1, num_real=2, num_complex_pairs=1, widths=(8,))


def test_training_on_extended_runs_trains_and_selects_past_the_recorded_length():
    x, u = long_run(800)
    train, val = cut(x[:601], u[:600], 100, 10), cut(x[600:], u[600:], 100, 10)
    model = tiny().fit(train, val, epochs=1, min_epoch_batches=0, refit=False)
    info = model.fit_info
    assert info["extended"]["used"] and info["extended"]["steps"] == 200
    # at least the 41 runs of the 51 whose exact continuation the long run has
    assert info["extended"]["train"]["reached"] >= 41 and info["extended"]["val"]["reached"] >= 1
    assert info["rollout_horizon"] == 200 and info["rollout_shifts"] == 200
    # the scaling is the recorded data's, not the extended runs' (which repeat states)
    np.testing.assert_allclose(model.scaling.x_std, train.scaling().x_std)
    # the rollout error that selected the model is the one over the extended validation runs
    # joined in the training data's units, with its tolerance
    extended_val = kp.data.extend_runs(val, 200, tolerance=kp.data.median_step(train),
                                       scale=train.scaling().x_std).data
    error = kp.koopman.evaluate.rollout_error(model.to_lifted(), extended_val, 200)["mse"]
    assert info["best_val_rollout"] == pytest.approx(error, rel=1e-4)
    # a model card says how its training runs were extended
    assert training_record(1.0, info)["extended"] == info["extended"]
    # the refit's least squares is on the recorded runs
    refitted = tiny().fit(train, val, epochs=1, min_epoch_batches=0, refit=True)
    np.testing.assert_allclose(refitted.A, model.refit(train, keep_eigen_form=False).A, rtol=1e-9, atol=1e-12)


def test_validation_runs_longer_than_the_extended_length_are_judged_whole():
    x, u = long_run(900)
    train, val = cut(x[:601], u[:600], 100, 10), cut(x[600:], u[600:], 290, 10)
    model = tiny().fit(train, val, epochs=1, min_epoch_batches=0, refit=False)
    assert model.fit_info["extended"]["used"] and model.fit_info["rollout_horizon"] == 290


def test_extension_needs_half_the_training_runs_and_is_off_where_nothing_runs_past_the_runs():
    x, u = long_run(800)
    y, v = long_run(1200, seed=1)
    # 51 runs, 41 of which continue exactly, beside 60 pieces with gaps between them (no exact join)
    pieces = kp.Trajectories([y[s:s + 11] for s in range(0, 1200 - 10, 20)], [v[s:s + 10] for s in range(0, 1190, 20)],
                             dt=0.1)
    train = kp.Trajectories.concatenate([cut(x[:601], u[:600], 10, 10), pieces])
    val = cut(x[600:], u[600:], 10, 10)
    fit = {"epochs": 1, "min_epoch_batches": 0, "refit": False, "join_tolerance": 0.0}
    info = tiny().fit(train, val, **fit).fit_info["extended"]
    assert not info["used"] and info["train"]["reached"] * 2 < info["train"]["runs"]
    assert "train runs reach 20 steps" in info["why"]
    assert tiny().fit(cut(x[:601], u[:600], 10, 10), val, **fit).fit_info["extended"]["used"]
    for options in ({"a4": 0}, {"rollout_shifts": 10}, {"rollout_horizon": 5}):
        info = tiny().fit(train, val, **fit, **options).fit_info["extended"]
        assert not info["used"] and "nothing is trained or judged past the recorded 10 steps" in info["why"]
    model = tiny().fit(train, val, **fit, extend_runs=1)
    assert model.fit_info["extended"] is None and "extended" not in training_record(1.0, model.fit_info)


def test_runs_that_cannot_be_joined_train_as_recorded_and_say_why():
    plant = kp.plants.VanDerPol()
    data = kp.data.random_excitation(plant, 24, 30, x0_low=-1, x0_high=1, u_low=-1, u_high=1, seed=0)
    train, val = data.split((0.75, 0.25), seed=0)
    fit = {"epochs": 2, "min_epoch_batches": 0, "refit": False}
    recorded = tiny().fit(train, val, extend_runs=None, **fit)
    unjoined = tiny().fit(train, val, join_tolerance=0.0, **fit)
    assert recorded.fit_info["extended"] is None
    assert unjoined.fit_info["extended"]["used"] is False
    assert "0 of 18 train runs" in unjoined.fit_info["extended"]["why"]
    assert unjoined.fit_info["rollout_horizon"] == 30
    for a, b in zip(recorded.net.state_dict().values(), unjoined.net.state_dict().values()):
        assert bool((a == b).all())
    # runs already as long as the longest rollout are not extended
    x, u = long_run(1000)
    long = kp.Trajectories([x, x[::-1].copy()], [u, u[::-1].copy()], dt=0.1)
    model = tiny().fit(long, epochs=1, min_epoch_batches=0, a4=0, select="loss", refit=False)
    assert model.fit_info["extended"] == {"used": False, "steps": 1000, "why": "the training runs are already "
                                          "1000 steps long, at least the longest rollout (1000 steps)"}
