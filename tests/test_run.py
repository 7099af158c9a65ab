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
