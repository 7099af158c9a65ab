"""The main job on a tiny problem: data cache, EDMD baseline, NMPC, report; problem loading."""
import pytest

import koopoc as kp
from koopoc.app.cache import cached_data
from koopoc.app.problems import load_problem
from koopoc.app.run import run


def tiny(tmp_path, **task):
    return kp.Problem(
        name="tiny", plant=kp.plants.DubinsCar, dt=0.01,
        data=kp.DataSpec(kp.data.dubins_bezier, params={"n_traj": 10, "n_points": 121}, seed=1, points_param="n_points"),
        model=kp.ModelSpec(baselines=(("DMDc", kp.dictionaries.Identity),)),
        mpc=kp.MPCSpec(horizon=10, Q=(100.0, 100.0, 10.0, 10.0), R=(1e-2, 1e-2), use_input_reference=True),
        task=kp.TrackingTask(n_references=1, intervals=(1, 2), mae_max=1e-3, **task))


@pytest.mark.slow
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

    from koopoc.app.run import fit_models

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

    from koopoc.app.run import koopman_mpc
    from koopoc.mpc.lqr import relifted_cost_to_go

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

    from koopoc.app.run import koopman_mpc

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


# -- the accuracy-against-speed figure (issue 17 item 5) --------------------------------------
@pytest.mark.slow
def test_the_tradeoff_figure_has_one_point_per_controller_and_interval(tmp_path, monkeypatch):
    import numpy as np

    from koopoc.app.run import tradeoff_points
    from koopoc.plotting import plot_tradeoff

    monkeypatch.chdir(tmp_path)
    problem = tiny(tmp_path)
    path, rows = run(problem, out=tmp_path / "runs", progress=False)
    points = tradeoff_points(rows)
    assert sorted((p.controller, p.interval) for p in points) == sorted(
        (c, i) for c in ("KoopmanMPC (DMDc)", "NMPC (true model)") for i in ("dt=0.01", "dt=0.02"))
    fig = plot_tradeoff(points, problem.task.mae_max)
    ax = fig.axes[0]
    drawn = {ln.get_gid(): (ln.get_xdata()[0], ln.get_ydata()[0]) for ln in ax.get_lines() if ln.get_gid()}
    assert len(drawn) == 4 and ax.get_xscale() == "log" and ax.get_yscale() == "log"
    for p in points:
        mine = [r for r in rows if r.controller == p.controller and r.case.startswith(p.interval + ",")]
        times = [s.time for r in mine for s in r.result.stats]
        assert drawn[f"{p.controller} | {p.interval}"] == pytest.approx(
            (np.median(times) * 1e3, np.mean([r.result.metrics["mae"] for r in mine])))
    assert any(np.all(np.asarray(ln.get_ydata()) == problem.task.mae_max) for ln in ax.get_lines() if not ln.get_gid())
    # the report shows and links the figure that run() wrote
    text = path.read_text()
    assert "![accuracy against speed](figures/tradeoff.png)" in text and "(figures/tradeoff.png)" in text
    assert (path.parent / "figures" / "tradeoff.png").stat().st_size > 1000


def test_the_tradeoff_figure_marks_diverged_and_failed_controllers():
    import numpy as np

    from koopoc.plotting import TradeoffPoint, plot_tradeoff

    points = [TradeoffPoint("fast and good", "dt=0.01", 1e-4, 0.1, cases=2, passed=2, diverged=0),
              TradeoffPoint("diverging", "dt=0.01", 3.0, 0.2, cases=2, passed=0, diverged=1),
              TradeoffPoint("slow", "dt=0.05", 5e-4, 10.0, cases=2, passed=1, diverged=0)]
    ax = plot_tradeoff(points, 1e-3).axes[0]
    by_gid = {ln.get_gid(): ln for ln in ax.get_lines() if ln.get_gid()}
    assert by_gid["fast and good | dt=0.01"].get_markerfacecolor() != "none"      # passed every case: filled
    assert by_gid["slow | dt=0.05"].get_markerfacecolor() == "none"              # failed one: open
    crosses = [ln for ln in ax.get_lines() if ln.get_marker() == "x"]
    assert len(crosses) == 1 and (crosses[0].get_xdata()[0], crosses[0].get_ydata()[0]) == (0.2, 3.0)
    assert "diverged in a case (MAE over its steps)" in [t.get_text() for t in ax.get_legend().get_texts()]
    # a value no log axis can show is named in the title, not dropped unseen
    ax = plot_tradeoff([TradeoffPoint("exact", "dt=0.01", 0.0, 0.1, 1, 1, 0)], None).axes[0]
    assert "exact at dt=0.01 (MAE 0" in ax.get_title() and not [ln for ln in ax.get_lines() if ln.get_gid()]
    assert np.isfinite(ax.get_xlim()).all()


def test_a_diverged_run_fails_the_task(tmp_path):
    import numpy as np

    from koopoc.app.run import task_passed

    class Nudge:
        """A small constant acceleration: the car creeps off a reference at rest."""

        horizon, stats = 0, None

        def __call__(self, x, reference, u_reference=None):
            return np.array([0.0, 1e-3])

    problem = tiny(tmp_path)
    car, ref = problem.plant_at(1), np.zeros((6, 4))
    creeping = kp.simulate(car, Nudge(), np.zeros(4), ref)
    assert not creeping.diverged and creeping.metrics["mae"] < problem.task.mae_max
    assert task_passed(problem, creeping)
    # the same run against an envelope that holds v <= 0: v = 1e-5 after one step leaves it, and
    # the run fails though its MAE is far inside the task's bound
    held = kp.simulate(car, Nudge(), np.zeros(4), ref, envelope=(-1.0, [1.0, 1.0, 1.0, 0.0]))
    assert held.diverged_step == 1 and held.left_envelope == ("v",)
    assert held.metrics["mae"] < problem.task.mae_max and held.metrics["failed_solves"] == 0
    assert not task_passed(problem, held)
