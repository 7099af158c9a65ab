"""`koopoc run pipeline` and `koopoc advise` end to end at toy sizes: historian, model and card,
schedules, report, advice and its refusals."""
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import koopoc as kp
from koopoc.app import pipeline_job
from koopoc.app.cli import main
from koopoc.data import historian
from koopoc.pipeline import advise

pytestmark = pytest.mark.slow     # end-to-end: trains, generates data or runs whole jobs

STATIONS = ("HS", "WR", "GL", "NB", "SF")


def tiny_problem(folder):
    return kp.PipelineProblem(
        name="pipeline-tiny",
        line=kp.pipeline.Pipeline,
        historian=kp.HistorianSpec(states=("delivery_flow", "Pd_GL", "Ps_NB"), inputs=tuple(f"f_{s}" for s in STATIONS),
                                   dt=60.0, hours=72.0, seed=1, days=(1, 1, 1)),
        model=kp.ModelSpec(deep=dict(num_real=3, num_complex_pairs=1, widths=(8,), seed=0),
                           training=dict(epochs=2, num_shifts=5, num_shifts_middle=5, batch_size=64), refit=True,
                           shipped={1: str(folder / "none")}),
        mpc=dict(horizon=10, move_blocks=5),
        # a pressure restriction below the rule's discharge at 900 m3/h (6849 kPa at GL): the bound binds
        scenarios=(kp.ScheduleScenario("step", times=(0, 1200), flows=(800.0, 900.0), start_flow=800.0, duration=2400,
                                       maop=6700.0),),
    )


def test_lineup_models_learn_from_their_own_historian(tmp_path):
    from dataclasses import replace

    problem = replace(tiny_problem(tmp_path), lineups=((("HS", "WR", "GL", "SF"), None),),
                      lineup_historian={"synthesize": {"lineup_table": True}, "seed": 7})
    (main, _), (lineup, folder) = problem.models()
    assert main.historian == problem.historian and folder is None
    assert lineup.historian.lineup == ("f_HS", "f_WR", "f_GL", "f_SF")
    assert lineup.historian.synthesize == {"lineup_table": True} and lineup.historian.seed == 7
    assert problem.for_lineup(STATIONS).historian == replace(problem.historian, lineup=problem.historian.inputs)
    with pytest.raises(kp.KoopocError, match="running: expected station names"):
        problem.for_lineup(["XX"])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pipeline")
    saved = os.environ.get("KOOPOC_CACHE")
    os.environ["KOOPOC_CACHE"] = str(folder / "cache")      # the data cache's documented override
    try:
        problem = tiny_problem(folder)
        report, results = pipeline_job.run(problem, out=folder / "runs", nmpc=True, progress=False)
    finally:
        if saved is None:
            del os.environ["KOOPOC_CACHE"]
        else:
            os.environ["KOOPOC_CACHE"] = saved
    return folder, problem, report, results


def test_run_trains_from_the_historian_and_reports_both_controllers(tiny_run):
    folder, problem, report, results = tiny_run
    text = report.read_text()
    assert "| step | Koopman MPC |" in text and "| step | operator rule (common-frequency PI) |" in text
    assert "| step | NMPC (the line's equations) |" in text
    assert "above optimum %" in text and (report.parent / "schedule-step.png").exists()
    pack = results["step"]["Koopman MPC"].metrics["line_pack_change_m3"]
    row = next(r for r in text.splitlines() if r.startswith("| step | Koopman MPC |"))
    assert "line pack change m3" in text and f" {round(pack, 1) + 0.0:+.1f} |" in row
    card = json.loads((report.parent / "model" / "card.json").read_text())
    assert set(card["metrics"]) == {"val", "test"} and card["metrics"]["test"]["n_windows"] > 0
    assert card["limits"]["maop"] == kp.pipeline.Pipeline().maop and card["tags"]["DLV_FLOW"] == "delivery_flow"
    for run in results["step"].values():
        assert len(run.t) == 2401 and run.metrics["failed_solves"] == 0
    # NMPC on the line's own equations rides its hard pressure bound where the rule breaks it: on the
    # line it is off by no more than its RK4 discretisation (6 s steps against the line's 1 s): < 0.1 %
    nmpc = results["step"]["NMPC (the line's equations)"].metrics
    rule = results["step"]["operator rule (common-frequency PI)"].metrics
    assert nmpc["maop_worst_kpa"] < 1e-3 * 6700.0 < 0.1 * rule["maop_worst_kpa"]
    assert nmpc["suction_violation_s"] == 0 and nmpc["failed_solves"] == 0
    # the cached historian is reused: the same splits come back
    splits = pipeline_job.historian_splits(problem, cache=folder / "cache" / "data")
    assert [d.n_samples for d in splits] == [card["data"]["samples"][k] for k in ("train", "val", "test")]


@pytest.fixture(scope="module")
def recent(tmp_path_factory):
    folder = tmp_path_factory.mktemp("recent")
    record = kp.pipeline.synthesize(hours=1.0, seed=5, trips_per_day=0.0)
    path = record.write(folder / "recent.csv")
    last = pd.Timestamp(record.clean["time"].iloc[-1])
    schedule = folder / "schedule.csv"
    schedule.write_text(f"time,flow\n{(last - pd.Timedelta('1h')).isoformat()},800\n"
                        f"{(last + pd.Timedelta('20min')).isoformat()},850\n")
    return folder, record, path, schedule, last


def test_advice_plans_within_the_ranges_and_writes_its_files(tiny_run, recent):
    model = tiny_run[2].parent / "model"
    folder, record, path, schedule, last = recent
    advice = advise(model, path, schedule, horizon=10)
    limits = json.loads((model / "card.json").read_text())["limits"]
    assert advice.setpoints.shape == (10, 5)
    assert np.all(advice.setpoints >= np.array(limits["f_min"]) - 1e-6)
    assert np.all(advice.setpoints <= np.array(limits["f_max"]) + 1e-6)
    assert advice.targets.tolist() == [800.0] * 10  # 20 min ahead is the 850 row's time: 10 minutes are planned
    paths = advice.save(folder / "out")
    assert all(p.exists() for p in paths)
    assert json.loads(paths[1].read_text())["advisory_only"] is True
    assert "target" in advice.table().splitlines()[0]
    # the same export with its time column named otherwise (and padded), through the command line
    renamed = folder / "renamed.csv"
    renamed.write_text(path.read_text().replace("time,", " Timestamp ,", 1))
    assert main(["advise", "--model", str(model), "--historian", str(renamed), "--schedule", str(schedule),
                 "--horizon", "10", "--time-column", "Timestamp", "--out", str(folder / "out2")]) == 0
    rows = json.loads((folder / "out2" / "advice.json").read_text())["rows"]
    np.testing.assert_allclose([[r[n] for n in advice.input_names] for r in rows], advice.setpoints, rtol=1e-9)


def test_advice_refuses_what_it_cannot_answer(tiny_run, recent, tmp_path):
    model = tiny_run[2].parent / "model"
    folder, record, path, schedule, last = recent
    with pytest.raises(kp.KoopocError, match="historian: its newest clean sample is from .* the advisor needs one at most 300 s old"):
        advise(model, path, schedule, now=(last + pd.Timedelta("1h")).isoformat(), horizon=10)
    short = record.frame.iloc[-300:]
    with pytest.raises(kp.KoopocError, match="historian: its latest clean stretch has 4 intervals"):
        advise(model, short, schedule, horizon=10)
    high = tmp_path / "high.csv"
    high.write_text(f"time,flow\n{(last - pd.Timedelta('1h')).isoformat()},5000\n")
    with pytest.raises(kp.KoopocError, match=r"schedule: a target of 5000 m3/h is above what the line carries .* at most \d+ m3/h"):
        advise(model, path, high, horizon=10)
    later = tmp_path / "later.csv"      # within the horizon: fine; two hours ahead: above capacity
    later.write_text(f"time,flow\n{(last - pd.Timedelta('1h')).isoformat()},800\n"
                     f"{(last + pd.Timedelta('2h')).isoformat()},5000\n")
    with pytest.warns(UserWarning, match=r"the target of 5000 m3/h from .* at most \d+ m3/h"):
        advice = advise(model, path, later, horizon=10)
    assert [w["target_m3h"] for w in advice.warnings] == [5000.0] and not advice.warnings[0]["in_horizon"]
    assert advice.warnings[0]["achievable_m3h"] == advice.capacity < 5000.0
    assert json.loads(advice.save(tmp_path / "adv")[1].read_text())["warnings"][0]["target_m3h"] == 5000.0
    with pytest.raises(kp.KoopocError, match=r"tag 'GL_PDIS' \(for 'Pd_GL'\) is not in the historian"):
        advise(model, record.frame.drop(columns=["GL_PDIS"]), schedule, horizon=10)
    stopped = record.frame.copy()
    stopped.loc[stopped.index[-1200:], "NB_FREQ_SP"] = 0.0
    with pytest.raises(kp.KoopocError, match=r"lineup: the line runs \[.*\]; the models given were learned for running"):
        advise(model, stopped, schedule, horizon=10)
    late = tmp_path / "late.csv"
    late.write_text(f"time,flow\n{(last + pd.Timedelta('1h')).isoformat()},800\n")
    with pytest.raises(kp.KoopocError, match="it must say what flow holds now"):
        advise(model, path, late, horizon=10)


def test_advice_plans_on_the_model_of_the_lineup_in_force(tmp_path, capsys):
    models = Path(__file__).resolve().parent.parent / "models"
    # operators on the line-up table stop NB at these flows: the line runs without it
    record = kp.pipeline.synthesize(hours=1.5, seed=0, lineup_table=True, flow_range=(720.0, 780.0))
    assert (record.clean["NB_FREQ_SP"] == 0).all() and (record.clean["SF_FREQ_SP"] > 0).all()
    path = record.write(tmp_path / "recent.csv")
    last = pd.Timestamp(record.clean["time"].iloc[-1])
    schedule = tmp_path / "schedule.csv"
    schedule.write_text(f"time,flow\n{(last - pd.Timedelta('1h')).isoformat()},750\n")
    advice = advise([models / "pipeline", models / "pipeline-without-NB"], path, schedule, horizon=10)
    assert advice.model_folder == str(models / "pipeline-without-NB")
    limits = json.loads((models / "pipeline-without-NB" / "card.json").read_text())["limits"]
    # the capacity is within the limits less the margin: a wider margin carries less
    assert advise(models / "pipeline-without-NB", path, schedule, horizon=10, pressure_margin=0.0).capacity > \
        advise(models / "pipeline-without-NB", path, schedule, horizon=10, pressure_margin=400.0).capacity
    with pytest.raises(kp.KoopocError, match=r"model_folder: .*pipeline-without-NB and .*pipeline-without-NB were both "
                                             r"learned for running"):
        advise([models / "pipeline-without-NB"] * 2, path, schedule, horizon=10)
    with pytest.raises(kp.KoopocError, match=r"lineup: the line runs \[.*\]; the models given were learned for running "
                                             r".*pipeline: \['f_GL', 'f_HS', 'f_NB', 'f_SF', 'f_WR'\]"):
        advise(models / "pipeline", path, schedule, horizon=10)
    # the command: both models, a margin inside the limits, the files written
    argv = ["advise", "--model", str(models / "pipeline"), str(models / "pipeline-without-NB"), "--historian", str(path),
            "--schedule", str(schedule), "--horizon", "10", "--out", str(tmp_path / "advice")]
    assert main(argv + ["--pressure-margin", "200"]) == 0
    written = json.loads((tmp_path / "advice" / "advice.json").read_text())
    assert written["model_folder"] == str(models / "pipeline-without-NB")
    assert min(r["predicted_Ps_SF"] for r in written["rows"][1:]) >= limits["min_suction"] + 200 - 1.0
    capsys.readouterr()
    assert main(argv[:3] + argv[4:]) == 2          # the all-five model alone refuses this line-up
    assert capsys.readouterr().err.startswith("koopoc: error: lineup: the line runs")
