"""Rollout refit (koopoc.koopman.rollout_refit): the state rows of re-lifted bilinear members fitted
on their average's multi-step error; what the refit optimised is what the average predicts, the
rests and the unseen columns stay held, and it is kept only when it does not do worse."""
import numpy as np
import pytest

import koopoc as kp
from koopoc.errors import KoopocError
from koopoc.koopman.ensemble import average
from koopoc.koopman.rollout_refit import rollout_refit
from koopoc.mpc.prediction import relifted_prediction

REST = [([0.3, 0.0, np.pi, 0.0], [0.0]), ([-0.5, 0.0, 0.0, 0.0], [0.0])]


@pytest.fixture(scope="module")
def setting():
    """Two bilinear refits of briefly trained cart-pole lifts (blind to the cart's position),
    their data and held-out runs."""
    plant = kp.plants.CartPole(dt=0.05)
    box = dict(x0_low=[-0.8, -1, -np.pi, -5], x0_high=[0.8, 1, np.pi, 5])
    data = kp.data.random_excitation(plant, 16, 15, seed=3, **box)
    val = kp.data.random_excitation(plant, 8, 15, seed=5, **box)
    members = []
    for seed in (0, 1):
        deep = kp.DeepKoopman(4, 1, num_real=2, num_complex_pairs=2, widths=(12, 12), activation="elu", seed=seed,
                              ignorable=("x",), periodic_angles=True).fit(data, epochs=2)
        members.append(deep.refit(data, keep_eigen_form=False, input_form="bilinear", equilibria=REST))
    return members, data, val


def _rollout_error(model, data, horizon):
    """Mean squared state error of the re-lifted prediction over every window (stride 1)."""
    X, U = data.windows(horizon, 1)
    step = relifted_prediction(model, horizon).step
    errs = []
    for x, u in zip(X, U):
        xh = x[0]
        for j in range(horizon):
            xh = step(xh, u[j])
            errs.append((xh - x[j + 1]) ** 2)
    return float(np.mean(errs))


def test_the_average_of_the_refitted_members_predicts_better_and_as_the_refit_measured(setting):
    members, data, val = setting
    refitted = rollout_refit(members, data, horizon=8, stride=1, equilibria=REST, max_iter=15)
    info = refitted[0].fit_info["rollout_refit"]
    assert info["kept"] and info["train_after"] < info["train_before"] and info["windows"] == 16 * 8
    before = average([m.to_lifted() for m in members])
    after = average([m.to_lifted() for m in refitted])
    # the errors the refit reports are the exported average's (standardised by the first member's scaling)
    X, U = data.windows(8, 1)
    s = members[0].net.x_std.numpy()
    for model, key in ((before, "train_before"), (after, "train_after")):
        step = relifted_prediction(model, 8).step
        err = []
        for x, u in zip(X, U):
            xh = x[0]
            for j in range(8):
                xh = step(xh, u[j])
                err.append(((xh - x[j + 1]) / s) ** 2)
        np.testing.assert_allclose(np.mean(err), info[key], rtol=1e-8)
    assert _rollout_error(after, data, 8) < _rollout_error(before, data, 8)
    # the members themselves are untouched
    assert "rollout_refit" not in members[0].fit_info


def test_rests_stay_held_and_the_unseen_position_stays_unseen(setting):
    members, data, _ = setting
    refitted = rollout_refit(members, data, horizon=6, stride=2, equilibria=REST, max_iter=10)
    model = average([m.to_lifted() for m in refitted])
    step = relifted_prediction(model, 3).step
    for x_e, u_e in REST:
        np.testing.assert_allclose(step(np.array(x_e), np.array(u_e)), x_e, rtol=0, atol=1e-9)
    x, u = np.array([0.1, 0.4, 2.0, -1.0]), np.array([0.7])
    moved = x + np.array([0.6, 0, 0, 0])       # the cart elsewhere: the same step, shifted
    np.testing.assert_allclose(step(moved, u) - step(x, u), [0.6, 0, 0, 0], rtol=0, atol=1e-9)
    # the feature rows, which the re-lifted prediction recomputes, are left as they were
    a, b = members[0].to_lifted(), refitted[0].to_lifted()
    np.testing.assert_array_equal(a.A[4:], b.A[4:])
    assert not np.array_equal(a.A[:4], b.A[:4])


def test_a_refit_that_does_worse_on_validation_is_not_kept(setting):
    members, data, val = setting
    # fitted to a single window, it cannot generalise: the validation check must refuse it
    few = data[[0]]
    out = rollout_refit(members, few, horizon=14, stride=20, val=val, max_iter=40)
    info = out[0].fit_info["rollout_refit"]
    assert info["train_after"] < info["train_before"]
    assert info["val_after"] > info["val_before"] and not info["kept"] and info["reason"]
    np.testing.assert_array_equal(out[0].to_lifted().A, members[0].to_lifted().A)


def test_refuses_what_it_cannot_refit(setting):
    members, data, _ = setting
    linear = kp.DeepKoopman(4, 1, num_real=2, num_complex_pairs=1, widths=(8,)).fit(data, epochs=1)
    with pytest.raises(KoopocError, match="dense bilinear refit"):
        rollout_refit([linear], data)
    with pytest.raises(KoopocError, match="include_state"):
        rollout_refit([kp.DeepKoopman(4, 1, num_real=2, num_complex_pairs=1, widths=(8,), include_state=False)
                       .fit(data, epochs=1).refit(data, keep_eigen_form=False, input_form="bilinear")], data)
    with pytest.raises(KoopocError, match="horizon"):
        rollout_refit(members, data, horizon=0)
    with pytest.raises(KoopocError, match="members"):
        rollout_refit(["model"], data)


def test_a_problem_asks_for_it_only_beside_the_bilinear_refit():
    with pytest.raises(KoopocError, match="rollout_refit"):
        kp.ModelSpec(deep={"num_real": 2}, rollout_refit={"horizon": 10})
    assert kp.ModelSpec(deep={"num_real": 2}, bilinear_refit=True, rollout_refit={"horizon": 10}).rollout_refit == \
        {"horizon": 10}
