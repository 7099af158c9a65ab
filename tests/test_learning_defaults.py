"""The Deep Koopman defaults of issue 21: bounded eigenvalues ("auto", with the switch for
unstable plants and the integrators kept), the best epoch by the validation rollout error, the
time budget, the refit kept only when it does not worsen that error, and the comparison with
DMDc and RBF EDMD, each against an independent computation."""
import copy

import casadi as ca
import numpy as np
import pytest
import torch

import koopoc as kp
import koopoc.koopman.train  # noqa: F401 (kp.koopman.train below)
from koopoc.koopman import evaluate
from koopoc.koopman.losses import rollout_mse, rollout_windows


def scalar_plant(a, dt=0.1):
    """x' = a x + u: the discrete eigenvalue is exp(a dt)."""
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    return kp.Plant(a * x + u, dt, x=x, u=u)


@pytest.fixture(scope="module")
def vdp():
    plant = kp.plants.VanDerPol()
    data = kp.data.random_excitation(plant, 40, 60, x0_low=-1, x0_high=1, u_low=-1, u_high=1, hold=1, seed=0)
    return data.split((0.75, 0.25), seed=0)


def tiny(nx=2, **kw):
    return kp.DeepKoopman(nx, 1, **{"num_real": 2, "num_complex_pairs": 1, "widths": (16,), **kw})


def test_the_default_lifted_size_is_four_real_eigenvalues_and_four_pairs():
    plant = kp.plants.VanDerPol()
    data = kp.data.random_excitation(plant, 4, 20, x0_low=-1, x0_high=1, u_low=-1, u_high=1, seed=0)
    model = kp.DeepKoopman(2, 1, widths=(8,)).fit(data, epochs=1, min_epoch_batches=0)
    assert (model.config["num_real"], model.config["num_complex_pairs"]) == (4, 4)
    assert model.A.shape == (2 + 4 + 2 * 4,) * 2      # the state beside the 12 learned features


# -- 1. bounded long predictions by default ----------------------------------------------------
def test_the_default_bounds_every_eigenvalue_by_rho_max(vdp):
    train, val = vdp
    model = tiny()
    assert model.config["stable"] == "auto" and model.config["rho_max"] == 1.0
    model.fit(train, val, epochs=1, lr=1e-2, batch_size=64)     # with fit's own refit, if it is kept
    assert np.abs(model.eigenvalues()).max() <= 1 + 1e-9
    assert model.config["stable"] == "auto" and "spectral_radius" in model.fit_info["refit"]
    # an explicit refit is plain least squares, unbounded, and says so
    dense = model.refit(train, keep_eigen_form=False, ridge=0.0)
    assert dense.config["stable"] is False and dense.net.stable is False
    # fit's refit past the bound is refused: a plant whose least-squares A has a mode above 1
    grow = kp.data.random_excitation(scalar_plant(0.5), 30, 20, x0_low=-1, x0_high=1, u_low=-0.5, u_high=0.5,
                                     hold=1, seed=0)
    bounded = kp.DeepKoopman(1, 1, num_real=1, num_complex_pairs=0, widths=(4,)).fit(grow, epochs=3, refit="auto",
                                                                                    min_epoch_batches=0)
    info = bounded.fit_info["refit"]
    assert info["spectral_radius"] > 1.03 and info["kept"] is False
    assert np.abs(bounded.eigenvalues()).max() <= 1 + 1e-9
    # by construction, whatever the parameters: A_xx's free block is scaled to the bound
    bounded = tiny(rho_max=0.9, angles=())
    with torch.no_grad():
        bounded.net.state_param.copy_(torch.tensor([[3.0, 2.0], [-1.0, 4.0]]))
        bounded.net.real_param.fill_(50.0)
        bounded.net.radius_param.fill_(50.0)
    eig = np.abs(bounded.eigenvalues())
    assert eig.max() <= 0.9 + 1e-6
    # the scaling keeps A_xx's direction: its eigenvalues are those of the parameter times a factor
    raw = np.linalg.eigvals(np.array([[3.0, 2.0], [-1.0, 4.0]]))
    np.testing.assert_allclose(np.sort(np.abs(np.linalg.eigvals(bounded.A[:2, :2]))),
                               np.sort(np.abs(raw)) * 0.9 / np.abs(raw).max(), rtol=1e-6)


def test_the_switch_lets_an_unstable_plant_be_learned():
    plant = scalar_plant(0.5)                 # exp(0.05) = 1.0513 a step
    data = kp.data.random_excitation(plant, 30, 20, x0_low=-1, x0_high=1, u_low=-0.5, u_high=0.5, hold=1, seed=0)
    options = dict(epochs=40, lr=1e-2, batch_size=64, select="loss", min_epoch_batches=0)
    free = kp.DeepKoopman(1, 1, num_real=1, num_complex_pairs=0, widths=(4,), stable=False).fit(data, **options)
    auto = kp.DeepKoopman(1, 1, num_real=1, num_complex_pairs=0, widths=(4,)).fit(data, **options)
    assert np.abs(free.eigenvalues()).max() > 1.03
    assert np.abs(auto.eigenvalues()).max() <= 1 + 1e-9
    # the least-squares refit on the free model finds the plant's own eigenvalue in the state row
    refit = free.refit(data, ridge=0.0)
    assert refit.A[0, 0] == pytest.approx(np.exp(0.05), abs=2e-3)


@pytest.mark.parametrize("input_form", ["linear", "bilinear"])
def test_auto_keeps_the_integrators_of_ignorable_states_and_periodic_angles(input_form):
    plant = kp.plants.CartPole(dt=0.05)
    data = kp.data.random_excitation(plant, 12, 15, x0_low=[-0.8, -1, -np.pi, -5], x0_high=[0.8, 1, np.pi, 5], seed=3)
    model = kp.DeepKoopman(4, 1, num_real=2, num_complex_pairs=2, widths=(12,), ignorable=("x",),
                           periodic_angles=True, input_form=input_form).fit(data, epochs=2, min_epoch_batches=0)
    eig = np.abs(model.eigenvalues())
    assert np.sum(np.isclose(eig, 1.0, atol=1e-9)) >= 2 and eig.max() <= 1 + 1e-9
    for m in (model, model.refit(data), model.refit(data, keep_eigen_form=False)):
        np.testing.assert_array_equal(m.A[:, [0, 2]], np.eye(m.k)[:, [0, 2]])   # x and theta: x+ = x + ...
    with pytest.raises(kp.KoopocError, match="stable='auto'"):
        kp.DeepKoopman(4, 1, num_real=2, num_complex_pairs=0, ignorable=(0,), stable=True)
    with pytest.raises(kp.KoopocError, match="stable: expected 'auto', True or False, got 'yes'"):
        kp.DeepKoopman(4, 1, num_real=2, num_complex_pairs=0, stable="yes")


# -- 2. the best epoch by the rollout error ---------------------------------------------------------
def test_the_best_epoch_is_the_smallest_recomputed_rollout_error(vdp):
    train, val = vdp
    states = {}

    def keep(record):
        states[record["epoch"]] = copy.deepcopy(model.net.state_dict())

    model = tiny(seed=1)
    # eq. 3.26 over one shift alone (a4=0): the case where it and the 60-step rollout disagree
    model.fit(train, val, epochs=8, lr=1e-2, batch_size=64, num_shifts=1, num_shifts_middle=1, a4=0, callback=keep,
              min_epoch_batches=0)
    info = model.fit_info
    assert info["select"] == "rollout" and info["rollout_horizon"] == 60
    recomputed = {}
    for epoch, state in states.items():          # an independent, numpy rollout of each epoch's model
        probe = copy.copy(model)
        probe.net = copy.deepcopy(model.net)
        probe.net.load_state_dict(state)
        recomputed[epoch] = evaluate.rollout_error(probe.to_lifted(), val)["mse"]
    for record in model.history:
        assert record["val_rollout"] == pytest.approx(recomputed[record["epoch"]], rel=1e-4)
    assert info["best_epoch"] == min(recomputed, key=recomputed.get) == info["best_epoch_by_rollout"]
    assert info["best_val_rollout"] == pytest.approx(min(recomputed.values()), rel=1e-4)
    assert evaluate.rollout_error(model.to_lifted(), val)["mse"] == pytest.approx(min(recomputed.values()), rel=1e-4)
    # one-step training improves eq. 3.26 for longer than it improves the 60-step rollout: the two
    # criteria pick different epochs here (seeded, measured), and fit_info reports both
    losses = {r["epoch"]: r["val"]["unregularised"] for r in model.history}
    assert info["best_epoch_by_loss"] == min(losses, key=losses.get) != info["best_epoch"]
    assert info["best_val"] == pytest.approx(losses[info["best_epoch"]])


def test_select_loss_keeps_the_thesis_criterion(vdp):
    train, val = vdp
    model = tiny(seed=1).fit(train, val, epochs=8, lr=1e-2, batch_size=64, num_shifts=1, num_shifts_middle=1,
                             a4=0, select="loss", min_epoch_batches=0)
    losses = {r["epoch"]: r["val"]["unregularised"] for r in model.history}
    assert model.fit_info["best_epoch"] == min(losses, key=losses.get)
    assert model.fit_info["best_val"] == min(losses.values())


def test_the_torch_rollout_error_equals_the_numpy_one_on_uneven_trajectories(vdp):
    train, _ = vdp
    model = tiny().fit(train, epochs=1, min_epoch_batches=0)
    short = kp.Trajectories(train.x[1:2, :26], train.u[1:2, :25], dt=train.dt, state_names=train.state_names,
                            input_names=train.input_names)
    data = kp.Trajectories.concatenate([train[[0]], short])     # 60 and 25 steps
    for horizon in (None, 7, 25):
        windows = rollout_windows(data, evaluate.rollout_horizon(data, horizon))
        got = rollout_mse(model.torch_module(torch.float64), *(torch.tensor(a) for a in windows))
        want = evaluate.rollout_error(model.to_lifted(), data, horizon)
        assert got == pytest.approx(want["mse"], rel=1e-10)
    assert evaluate.rollout_error(model.to_lifted(), data, 25)["n_windows"] == 3 + 1   # 60 = 25 + 25 + 10, and 25


# -- 3. the time budget ---------------------------------------------------------------------
def test_the_time_budget_stops_training_with_the_best_state(vdp):
    train, val = vdp
    # only the budget can stop it: no epoch cap, no early stopping, no refit after
    model = tiny().fit(train, val, epochs=100_000, patience=100_000, time_limit=2.0, batch_size=16, refit=False)
    info = model.fit_info
    assert info["stopped"] == "time_limit" and info["epochs_run"] < 100_000 and info["time_limit"] == 2.0
    assert info["expected_time"] is not None
    best = min(r["val_rollout"] for r in model.history)
    assert evaluate.rollout_error(model.to_lifted(), val)["mse"] == pytest.approx(best, rel=1e-4)
    assert kp.koopman.train.DEFAULT_TIME_LIMIT == 480.0     # documented in fit's docstring and the README


# -- 2b. the refit kept only when it does not worsen the rollout error ------------------------------
def test_refit_with_val_is_kept_only_when_the_rollout_error_does_not_grow(vdp):
    train, val = vdp
    model = tiny().fit(train, val, epochs=2, refit=False, min_epoch_batches=0)
    before = evaluate.rollout_error(model.to_lifted(), val)["mse"]
    candidate = model.refit(train, keep_eigen_form=False)
    after = evaluate.rollout_error(candidate.to_lifted(), val)["mse"]
    chosen = model.refit(train, keep_eigen_form=False, val=val)
    assert chosen.fit_info["refit"]["kept"] == (after <= before)
    np.testing.assert_allclose(chosen.A, candidate.A if after <= before else model.A, atol=1e-6)
    # a refit on another plant's data can only be worse on this one's: refused, the model kept
    other = kp.plants.VanDerPol(dt=0.01)
    wrong = kp.data.random_excitation(other, 10, 60, x0_low=-1, x0_high=1, u_low=-1, u_high=1, hold=1, seed=4)
    wrong = kp.Trajectories(wrong.x * [1.0, -1.0], wrong.u, dt=wrong.dt, state_names=train.state_names,
                            input_names=train.input_names)
    refused = model.refit(wrong, keep_eigen_form=False, val=val)
    info = refused.fit_info["refit"]
    assert info["kept"] is False and info["val_rollout_after"] > info["val_rollout_before"]
    assert info["val_rollout_before"] == pytest.approx(before, rel=1e-6)
    np.testing.assert_allclose(refused.A, model.A, atol=1e-7)
    assert "refit" not in model.fit_info


# -- 4. always beside a baseline ------------------------------------------------------------------
def _relative(X_hat, X, h):
    return np.linalg.norm(X_hat[:, h] - X[:, h]) / np.linalg.norm(X[:, h])


def test_the_baseline_comparison_equals_an_independent_computation(vdp):
    train, _ = vdp
    plant = kp.plants.VanDerPol()
    test = kp.data.random_excitation(plant, 6, 40, x0_low=-1, x0_high=1, u_low=-1, u_high=1, hold=1, seed=9)
    model = tiny().fit(train, epochs=2, min_epoch_batches=0)
    horizons = (1, 5, 40, 300)
    result = evaluate.baseline_comparison(model, train, test, horizons=horizons, rbf_centers=20, seed=3)
    assert result["horizons"] == [1, 5, 40] and result["dropped_horizons"] == [300]
    X, U = test.windows(40)
    # DMDc by hand: [x+] = [A B] [x; u] by least squares over every training transition
    Z = np.vstack([np.hstack([x[:-1], u]) for x, u in train])
    Xn = np.vstack([x[1:] for x, _ in train])
    W = np.linalg.lstsq(Z, Xn, rcond=None)[0]
    A, B = W[:2].T, W[2:].T
    X_hat = [X[:, 0]]
    for t in range(40):
        X_hat.append(X_hat[-1] @ A.T + U[:, t] @ B.T)
    X_hat = np.stack(X_hat, 1)
    want = {"DMDc": [_relative(X_hat, X, h) for h in (1, 5, 40)]}
    # RBF EDMD and the model through their own predict
    rbf = kp.EDMD(kp.dictionaries.ThinPlateRBF(20, seed=3)).fit(train)
    for name, m in (("RBF EDMD", rbf), ("Deep Koopman", model.to_lifted())):
        want[name] = [_relative(m.predict(X[:, 0], U), X, h) for h in (1, 5, 40)]
    for name, values in want.items():
        np.testing.assert_allclose(result["errors"][name]["relative"], values, rtol=1e-7, err_msg=name)
    mine = want["Deep Koopman"][-1]
    losers = [n for n in ("DMDc", "RBF EDMD") if want[n][-1] < mine]
    assert result["loses_to"] == losers
    assert ("loses at" in result["verdict"]) == bool(losers)
    rows = [line.split(" | ")[0] for line in result["table"].splitlines()
            if line.startswith("| ") and "---" not in line]
    assert rows == ["| model", "| Deep Koopman", "| DMDc", "| RBF EDMD"]


def test_the_baseline_comparison_reports_a_diverged_model_instead_of_raising(vdp):
    train, _ = vdp
    test = kp.data.random_excitation(kp.plants.VanDerPol(), 3, 40, x0_low=-1, x0_high=1, u_low=-1, u_high=1, seed=9)
    good = kp.EDMD(kp.dictionaries.Identity()).fit(train)
    bad = kp.LiftedModel(good.lift_function, good.decode_function, good.A * 1e150, good.B, good.C, dt=good.dt,
                         x_mean=good.x_mean, x_std=good.x_std)
    result = evaluate.baseline_comparison(bad, train, test, horizons=(1, 40), label="bad")
    assert result["errors"]["bad"]["relative"][-1] == np.inf and result["errors"]["bad"]["diverged_at"] <= 40
    assert result["verdict"].startswith("bad loses at 40 steps to DMDc and RBF EDMD: relative error diverged against")


# -- bad options ----------------------------------------------------------------------------------
def test_bad_learning_options_name_the_field(vdp):
    train, val = vdp
    for options, field in (({"select": "best"}, "select"), ({"threads": 0}, "threads"),
                           ({"rollout_horizon": 0}, "rollout_horizon"), ({"time_limit": -1}, "time_limit")):
        with pytest.raises(kp.KoopocError, match=field):
            tiny().fit(train, val, epochs=1, **options)
    with pytest.raises(kp.KoopocError, match="horizons"):
        evaluate.baseline_comparison(kp.EDMD(kp.dictionaries.Identity()).fit(train), train, val, horizons=(500,))
