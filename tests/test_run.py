"""The main job on a tiny problem: data cache, EDMD baseline, NMPC, report; problem loading."""
import pytest

import koopoc as kp
from koopoc.problem import load_problem
from koopoc.run import cached_data, run


def tiny(tmp_path, **task):
    return kp.Problem(
        name="tiny", plant=kp.plants.DubinsCar, dt=0.01,
        data=kp.DataSpec(kp.data.dubins_bezier, params={"n_traj": 10, "n_points": 121}, seed=1, points_param="n_points"),
        model=kp.ModelSpec(baselines=(("DMDc", kp.dictionaries.Identity),)),
        mpc=kp.MPCSpec(horizon=10, Q=(100.0, 100.0, 10.0, 10.0), R=(1e-2, 1e-2), use_input_reference=True),
        task=kp.TrackingTask(n_references=1, intervals=(1, 2), mae_max=1e-3, **task))


def test_run_writes_a_report_with_every_controller(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path, rows = run(tiny(tmp_path), out=tmp_path / "runs", progress=False)
    assert {r.controller for r in rows} == {"KoopmanMPC (DMDc)", "NMPC (true model)"}
    assert {r.case for r in rows} == {"dt=0.01, ref 0", "dt=0.02, ref 0"}
    nmpc = [r for r in rows if r.controller.startswith("NMPC")]
    assert all(r.passed for r in nmpc)       # the true model tracks its own flat trajectories
    text = path.read_text()
    assert "## Summary" in text and "KoopmanMPC (DMDc)" in text
    assert "- dt=0.01: NMPC (true model) passes 1 of 1 cases" in text
    assert (path.parent / "figures").is_dir()


def test_data_is_cached_and_the_interval_keeps_the_duration(tmp_path):
    problem = tiny(tmp_path)
    first = cached_data(problem, 2, cache=tmp_path)
    assert first.dt == pytest.approx(0.02) and first.x.shape[1] == 61
    assert len(list(tmp_path.glob("*.json"))) == 1
    again = cached_data(problem, 2, cache=tmp_path)
    assert (again.x == first.x).all()


def test_shipped_problems_load_and_bad_names_fail():
    assert load_problem("dubins").name == "dubins"
    assert load_problem("cartpole").task.duration == 8.0
    with pytest.raises(kp.KoopocError, match="problem"):
        load_problem("no_such_problem")


def test_fit_models_adds_the_bilinear_refit_and_passes_edmd_options(tmp_path, monkeypatch):
    from dataclasses import replace

    from koopoc.run import fit_models

    monkeypatch.chdir(tmp_path)
    problem = tiny(tmp_path)
    problem = replace(problem, model=kp.ModelSpec(
        deep={"num_real": 2, "num_complex_pairs": 1, "widths": (8,)}, training={"epochs": 1}, bilinear_refit=True,
        baselines=(("DMDc", kp.dictionaries.Identity), ("bilinear DMDc", kp.dictionaries.Identity, {"input_form": "bilinear"}))))
    train, val, _ = cached_data(problem, 1, cache=tmp_path).split(problem.data.split, seed=1)
    models = fit_models(problem, 1, train, val, tmp_path, retrain=False, progress=False)
    assert list(models) == ["Deep Koopman", "Deep Koopman, bilinear refit", "DMDc", "bilinear DMDc"]
    assert not models["Deep Koopman"].bilinear and models["Deep Koopman, bilinear refit"].bilinear
    assert models["bilinear DMDc"].N.shape == (2, 4, 4) and models["DMDc"].N is None
    # the refit keeps the trained lift: same features for the same state
    x = train.x[0, 0]
    assert (models["Deep Koopman"].lift(x) == models["Deep Koopman, bilinear refit"].lift(x)).all()


def test_the_problems_bilinear_controller_is_relifted_with_its_terminal_lqr_weight(tmp_path):
    from dataclasses import replace

    import casadi as ca
    import numpy as np

    from koopoc.mpc.lqr import relifted_cost_to_go
    from koopoc.run import koopman_mpc

    problem = tiny(tmp_path)
    rest = ([0.0, 0.0, 0.0, 1.0], [0.0, 0.0])
    problem = replace(problem, mpc=replace(problem.mpc, sqp_iterations=2, bilinear_prediction="relifted",
                                           terminal_lqr_at=rest))
    x = ca.SX.sym("x", 4)
    identity = ca.Function("lift", [x], [x])
    rng = np.random.default_rng(0)
    A, B = np.eye(4) + 0.05 * rng.normal(size=(4, 4)), 0.1 * rng.normal(size=(4, 2))
    linear = kp.LiftedModel(identity, identity, A, B, np.eye(4), dt=0.01)
    bilinear = kp.LiftedModel(identity, identity, A, B, np.eye(4), dt=0.01, N=0.05 * rng.normal(size=(2, 4, 4)))
    plant = problem.plant_at(1)
    mpc = koopman_mpc(problem, plant, bilinear)
    assert mpc.prediction == "relifted" and mpc.sqp_iterations == 2
    np.testing.assert_allclose(mpc.Q_terminal, relifted_cost_to_go(bilinear, *rest, np.diag(problem.mpc.Q),
                                                                   np.diag(problem.mpc.R)))
    plain = koopman_mpc(problem, plant, linear)        # a linear model keeps the one QP and its Q
    assert plain.prediction == "lifted" and np.array_equal(plain.Q_terminal, np.diag(problem.mpc.Q))


def test_koopman_mpc_keeps_the_problems_margin_inside_the_state_bounds(tmp_path):
    from dataclasses import replace

    import casadi as ca
    import numpy as np

    from koopoc.run import koopman_mpc

    problem = tiny(tmp_path)
    problem = replace(problem, mpc=replace(problem.mpc, x_min=(-1.0, -2.0, -np.inf, -np.inf),
                                           x_max=(1.0, 2.0, np.inf, np.inf), koopman_state_margin=(0.02, 0.1, 0, 0)))
    x = ca.SX.sym("x", 4)
    identity = ca.Function("lift", [x], [x])
    model = kp.LiftedModel(identity, identity, np.eye(4), np.zeros((4, 2)), np.eye(4), dt=0.01)
    mpc = koopman_mpc(problem, problem.plant_at(1), model)
    np.testing.assert_array_equal(mpc.x_min, [-0.98, -1.9, -np.inf, -np.inf])
    np.testing.assert_array_equal(mpc.x_max, [0.98, 1.9, np.inf, np.inf])
    with pytest.raises(kp.KoopocError, match="koopman_state_margin"):
        koopman_mpc(replace(problem, mpc=replace(problem.mpc, koopman_state_margin=(-0.1, 0, 0, 0))),
                    problem.plant_at(1), model)


def test_bad_bilinear_settings_name_the_field():
    with pytest.raises(kp.KoopocError, match="bilinear_prediction"):
        kp.MPCSpec(horizon=5, Q=(1.0,), R=(1.0,), bilinear_prediction="re-lifted")
    with pytest.raises(kp.KoopocError, match="terminal_lqr_at"):
        kp.MPCSpec(horizon=5, Q=(1.0,), R=(1.0,), terminal_lqr_at=([0.0],))
    with pytest.raises(kp.KoopocError, match="Q_terminal, terminal_lqr_at"):
        kp.MPCSpec(horizon=5, Q=(1.0,), R=(1.0,), Q_terminal=(2.0,), terminal_lqr_at=([0.0], [0.0]))
    with pytest.raises(kp.KoopocError, match="bilinear_refit=True"):
        kp.ModelSpec(ensemble_seeds=(1,))
    with pytest.raises(kp.KoopocError, match="distinct"):
        kp.ModelSpec(bilinear_refit=True, ensemble_seeds=(0, 1))


def test_a_symmetry_adds_the_reflected_data_for_the_lifts():
    import numpy as np

    data = kp.Trajectories(np.arange(6.0).reshape(1, 3, 2), np.ones((1, 2, 1)), dt=0.1)
    spec = kp.ModelSpec(symmetry=((-1, 1), (-1,)))
    both = spec.augmented(data)
    assert len(both) == 2 and np.array_equal(both.x_list[1], data.x_list[0] * [-1, 1])
    assert kp.ModelSpec().augmented(data) is data
    with pytest.raises(kp.KoopocError, match="symmetry"):
        kp.ModelSpec(symmetry=((-1, 1),))
