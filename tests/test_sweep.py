"""koopoc sweep: parameter draws, results (Pareto set, rank correlation), shared storage with two
workers, kill and resume, and a real PostgreSQL server when CI provides one."""
import contextlib
import datetime
import logging
import math
import os
import signal
import subprocess
import sys
import time
import uuid

import optuna
import pytest

from koopoc.app.cli import main
from koopoc.app.problems import load_problem
from koopoc.app.sweep import SweepConfig, fail_stale_trials, open_study, suggest, sweep, trial_settings
from koopoc.app.sweep_results import best_trial, pareto_set, rank_correlation
from koopoc.errors import KoopocError

pytestmark = pytest.mark.slow     # end-to-end: trains, generates data or runs whole jobs

# one pass over the windows an epoch (min_epoch_batches=0) unless a test needs a long trial: what
# these tests check is the study's bookkeeping, not the fit, and the default 100 batches an epoch
# was most of each trial's time
TINY = '''
import koopoc as kp
problem = kp.Problem(
    name="tiny", plant=kp.plants.DubinsCar, dt=0.01,
    data=kp.DataSpec(kp.data.dubins_bezier, params={{"n_traj": 10, "n_points": 60}}, seed=0),
    model=kp.ModelSpec(deep={{"num_real": 2, "num_complex_pairs": 1, "widths": (8,)}},
                       training={{"epochs": {epochs}, "batch_size": 64, "patience": 100, "min_epoch_batches": {batches}}},
                       refit=True),
    mpc=kp.MPCSpec(horizon=5, Q=(100.0, 100.0, 10.0, 10.0), R=(1e-2, 1e-2), use_input_reference=True),
    task=kp.TrackingTask(n_references=1, mae_max=0.05),
    search_space={{"num_shifts": (1, 4), "num_shifts_middle": (1, 4), "num_real": (1, 3),
                   "widths": [(4,), (8,)], "lr": (1e-3, 1e-2)}},
)
'''


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    """A tiny problem file in a fresh working folder (its data cache and runs/ land there)."""
    monkeypatch.chdir(tmp_path)

    def write(epochs=2, batches=0):
        path = tmp_path / f"tiny{epochs}.py"
        path.write_text(TINY.format(epochs=epochs, batches=batches))
        return str(path)
    return write


def _states(config):
    study = open_study(config, load_problem(config.problem))
    return study, [t.state.name for t in study.get_trials(deepcopy=False)]


def test_suggest_draws_each_kind_and_restores_choices():
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    space = {"n": (1, 4), "lr": (1e-4, 1e-2), "a": (0.0, 1.0), "widths": [(4,), (8, 8)]}
    for _ in range(10):
        trial = study.ask()
        p = suggest(trial, space)
        assert isinstance(p["n"], int) and 1 <= p["n"] <= 4
        assert 1e-4 <= p["lr"] <= 1e-2 and 0.0 <= p["a"] <= 1.0
        assert p["widths"] in [(4,), (8, 8)]
        study.tell(trial, 0.0)
    lr_dist = study.trials[0].distributions["lr"]
    assert lr_dist.log and not study.trials[0].distributions["a"].log
    with pytest.raises(KoopocError, match=r"search_space\['bad'\]"):
        suggest(study.ask(), {"bad": (3, 1)})


def test_trial_settings_sends_each_name_to_model_or_fit(tiny):
    problem = load_problem(tiny())
    deep, training = trial_settings(problem, {"num_real": 3, "widths": (4,), "lr": 5e-3, "num_shifts": 2})
    assert deep["num_real"] == 3 and deep["widths"] == (4,) and deep["num_complex_pairs"] == 1
    assert training == {"epochs": 2, "batch_size": 64, "patience": 100, "min_epoch_batches": 0, "lr": 5e-3,
                        "num_shifts": 2}
    with pytest.raises(KoopocError, match="'colour' is neither"):
        trial_settings(problem, {"colour": 1})


def test_pareto_set_correlation_and_best_on_known_rows():
    def row(n, c, t, passed=True):
        return {"number": n, "state": "COMPLETE", "control_error": c, "training_error": t, "passed": passed}
    rows = [row(0, 1.0, 4.0), row(1, 2.0, 3.0), row(2, 3.0, 5.0), row(3, 0.5, 6.0, passed=False),
            {**row(4, math.nan, math.nan), "state": "FAIL"}]
    assert [r["number"] for r in pareto_set(rows)] == [3, 0, 1]      # trial 2 is beaten by 0 on both
    rho, _, n = rank_correlation(rows)
    assert n == 4 and rho == pytest.approx(-0.4)                    # ranks (2,3,4,1) vs (2,1,3,4)
    assert best_trial(rows)["number"] == 0                          # 3 is lower but fails the task
    monotone = [row(i, float(i), float(i) ** 2) for i in range(5)]
    assert rank_correlation(monotone)[0] == pytest.approx(1.0)


def test_the_training_curve_reaches_the_pruner(tiny, tmp_path):
    from koopoc.app.sweep import TrialObjective

    objective = TrialObjective(load_problem(tiny(epochs=5)), tmp_path / "sweep", ("control",))
    study = optuna.create_study(pruner=optuna.pruners.ThresholdPruner(upper=1e-12))   # prunes any loss
    study.optimize(objective, n_trials=1)
    trial = study.trials[0]
    assert trial.state == optuna.trial.TrialState.PRUNED and trial.last_step == 1
    assert trial.intermediate_values[1] > 0 and not (tmp_path / "sweep" / "trials").exists()


def test_two_workers_share_one_study_and_a_rerun_resumes(tiny):
    config = SweepConfig(problem=tiny(), trials=4, workers=2, export="best", progress=False)
    path, results = sweep(config)
    study, states = _states(config)
    assert states == ["COMPLETE"] * 4                                 # none lost, none left running
    assert sorted(t.number for t in study.trials) == [0, 1, 2, 3]      # none duplicated
    assert all((path.parent / "trials" / f"{n:04d}" / "model.json").exists() for n in range(4))
    assert results["spearman"]["n"] == 4 and "Spearman" in path.read_text()
    assert (path.parent / "control_error_3d.png").stat().st_size > 0
    card = results["card"]
    assert card["sweep"]["trial"] == results["best"]["number"] and os.path.exists("best/CARD.md")
    # the card's settings are the drawn ones of that trial
    assert card["settings"]["training"]["lr"] == study.trials[card["sweep"]["trial"]].params["lr"]
    sweep(config)                                                      # same command: nothing more to do
    assert _states(config)[1] == ["COMPLETE"] * 4
    sweep(SweepConfig(problem=config.problem, trials=5, export="best", progress=False))
    assert _states(config)[1] == ["COMPLETE"] * 5


def test_a_killed_worker_leaves_a_failed_trial_and_the_rerun_completes(tiny):
    problem_file = tiny(epochs=400, batches=100)      # trials that run until they are killed
    config = SweepConfig(problem=problem_file, trials=2, heartbeat=1, export="best", progress=False)
    cmd = [sys.executable, "-m", "koopoc.app.cli", "sweep", problem_file, "--trials", "2", "--heartbeat", "1", "--quiet"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while time.time() < deadline:
            time.sleep(0.5)
            if os.path.exists("runs/sweep-tiny-sweep/study.db") and "RUNNING" in _states(config)[1]:
                break
        else:
            pytest.fail("the worker never started a trial")
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    time.sleep(2.5)                                     # past the grace period (2 heartbeats)
    fast = tiny(epochs=2)
    # the same study, now with a short training so the test stays quick
    sweep(SweepConfig(problem=fast, trials=2, study="tiny-sweep", heartbeat=1, export="best", progress=False))
    _, states = _states(config)
    assert states.count("FAIL") == 1 and states.count("COMPLETE") == 2 and "RUNNING" not in states
    assert states[0] == "FAIL"                          # the killed one, kept in the study


def _running_trial(study, age_s):
    """Add a RUNNING trial that started ``age_s`` seconds ago, with no heartbeat; return it."""
    trial = optuna.trial.create_trial(state=optuna.trial.TrialState.RUNNING)
    trial.datetime_start = datetime.datetime.now() - datetime.timedelta(seconds=age_s)
    study.add_trial(trial)
    return study.get_trials(deepcopy=False)[-1]


def _stale_study(path, **storage_kwargs):
    """A study on a SQLite RDB storage with a 60 s heartbeat (grace 120 s) and four RUNNING trials:
    0 dead before its first heartbeat, 1 long-running with a recent heartbeat, 2 just asked (no
    heartbeat yet), 3 with a heartbeat an hour old."""
    import sqlalchemy

    storage = optuna.storages.RDBStorage(f"sqlite:///{path}", heartbeat_interval=60, **storage_kwargs)
    study = optuna.create_study(storage=storage, study_name="stale", load_if_exists=True)
    _running_trial(study, age_s=600)
    storage.record_heartbeat(_running_trial(study, age_s=600)._trial_id)
    _running_trial(study, age_s=5)
    silent = _running_trial(study, age_s=600)
    storage.record_heartbeat(silent._trial_id)
    with storage.engine.begin() as connection:
        connection.execute(sqlalchemy.text("UPDATE trial_heartbeats SET heartbeat = datetime('now', '-1 hour') "
                                           "WHERE trial_id = :id"), {"id": silent._trial_id})
    return study


def _stored_states(path):
    study = optuna.load_study(study_name="stale", storage=optuna.storages.RDBStorage(f"sqlite:///{path}"))
    return [t.state.name for t in study.get_trials(deepcopy=False)]


@pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")
def test_fail_stale_trials_fails_a_trial_that_never_sent_a_heartbeat_and_spares_live_ones(tmp_path):
    path = tmp_path / "study.db"
    # a longer grace period set on the storage is the one used: 600 s is within 1000 s
    lenient = _stale_study(path, grace_period=1000)
    assert fail_stale_trials(lenient) == []
    assert _stored_states(path) == ["RUNNING", "RUNNING", "RUNNING", "FAIL"]       # Optuna's rule: 1 h > 1000 s
    study = optuna.load_study(study_name="stale",
                              storage=optuna.storages.RDBStorage(f"sqlite:///{path}", heartbeat_interval=60))
    assert fail_stale_trials(study) == [0]                # 600 s old, no heartbeat, grace 2 x 60 s
    assert _stored_states(path) == ["FAIL", "RUNNING", "RUNNING", "FAIL"]
    assert fail_stale_trials(study) == []                 # once is enough; the live ones stay running
    assert _stored_states(path) == ["FAIL", "RUNNING", "RUNNING", "FAIL"]


@pytest.mark.filterwarnings("ignore::optuna.exceptions.ExperimentalWarning")
def test_fail_stale_trials_leaves_heartbeatless_trials_where_optunas_internals_differ(tmp_path, monkeypatch,
                                                                                    caplog):
    from optuna.storages._rdb import models

    path = tmp_path / "study.db"
    study = _stale_study(path)
    monkeypatch.delattr(models, "TrialHeartbeatModel")
    with caplog.at_level(logging.WARNING, logger="koopoc.app.sweep"):
        assert fail_stale_trials(study) == []
    assert "cannot read the trials' heartbeats" in caplog.text
    assert _stored_states(path) == ["RUNNING", "RUNNING", "RUNNING", "FAIL"]       # Optuna's own rule still ran


def test_sweep_refuses_bad_objectives_and_empty_space(tiny, capsys):
    assert main(["sweep", tiny(), "--objectives", "training"]) == 2
    assert "objectives" in capsys.readouterr().err
    path = tiny().replace("tiny2", "nospace")
    open(path, "w").write(TINY.format(epochs=2, batches=0).split("    search_space")[0] + ")\n")
    assert main(["sweep", path, "--trials", "1"]) == 2
    assert "no search_space" in capsys.readouterr().err


POSTGRES = os.environ.get("KOOPOC_TEST_POSTGRES_URL")


@pytest.mark.skipif(not POSTGRES and not os.environ.get("KOOPOC_REQUIRE_POSTGRES"),
                    reason="no PostgreSQL server (.ci/run starts one and sets KOOPOC_TEST_POSTGRES_URL)")
def test_two_workers_on_a_real_postgresql_server(tiny):
    assert POSTGRES, "KOOPOC_REQUIRE_POSTGRES is set but KOOPOC_TEST_POSTGRES_URL is not"
    config = SweepConfig(problem=tiny(), trials=4, workers=2, storage=POSTGRES, study=f"ci-{uuid.uuid4().hex[:8]}",
                         export="best", progress=False, objectives=("control", "training"))
    _, results = sweep(config)
    study, states = _states(config)
    assert states == ["COMPLETE"] * 4 and sorted(t.number for t in study.trials) == [0, 1, 2, 3]
    assert all(len(t.values) == 2 for t in study.trials)
    assert results["spearman"]["n"] == 4 and len(results["pareto"]) >= 1


def _workers_of(pid: int) -> list[int]:
    """The pids of the live multiprocessing workers whose parent is ``pid``."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()
            cmdline = open(f"/proc/{entry}/cmdline").read()
        except OSError:
            continue
        if int(stat[1]) == pid and stat[0] != "Z" and "spawn_main" in cmdline:
            found.append(int(entry))
    return found


def _alive(pid: int) -> bool:
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_die_with_a_killed_parent_and_the_rerun_reports_no_running_trial(tiny):
    problem_file = tiny(epochs=400, batches=100)      # trials that run until they are killed
    config = SweepConfig(problem=problem_file, trials=4, workers=2, heartbeat=1, export="best", progress=False)
    cmd = [sys.executable, "-m", "koopoc.app.cli", "sweep", problem_file, "--trials", "4", "--workers", "2",
           "--heartbeat", "1", "--quiet"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 180
        while time.time() < deadline:
            time.sleep(0.5)
            workers = _workers_of(proc.pid)
            if len(workers) == 2 and os.path.exists("runs/sweep-tiny-sweep/study.db") \
                    and "RUNNING" in _states(config)[1]:
                break
        else:
            pytest.fail("the workers never started a trial")
        os.kill(proc.pid, signal.SIGKILL)            # the parent alone
        proc.wait()
        deadline = time.time() + 15
        while time.time() < deadline and any(_alive(w) for w in workers):
            time.sleep(0.2)
        survivors = [w for w in workers if _alive(w)]
        assert not survivors, f"workers {survivors} outlived their parent"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    time.sleep(2.5)                                   # past the grace period (2 heartbeats)
    path, results = sweep(SweepConfig(problem=tiny(epochs=2), trials=4, workers=1, study="tiny-sweep", heartbeat=1,
                                      export="best", progress=False))
    states = [r["state"] for r in results["trials"]]
    assert "RUNNING" not in states and "FAIL" in states and states.count("COMPLETE") >= 2
    assert "RUNNING" not in path.read_text().split("| trial |")[0]   # the headline counts none running


def test_a_damaged_study_beside_its_trials_is_refused(tiny):
    folder = "runs/sweep-tiny-sweep"
    os.makedirs(f"{folder}/trials/0000")
    open(f"{folder}/study.db", "wb").close()          # zero bytes
    with pytest.raises(KoopocError, match="study.db: damaged or missing"):
        sweep(SweepConfig(problem=tiny(), trials=1, progress=False))


def test_export_moves_an_old_model_aside_and_refuses_other_folders(tiny, tmp_path):
    from koopoc.app.sweep_results import export_best

    config = SweepConfig(problem=tiny(), trials=1, export="best", progress=False)
    path, results = sweep(config)
    first = sorted(os.listdir("best"))
    path, results = sweep(SweepConfig(problem=config.problem, trials=2, export="best", progress=False))
    aside = [p for p in os.listdir(".") if p.startswith("best.old-")]
    assert len(aside) == 1 and sorted(os.listdir(aside[0])) == first       # the earlier model, whole
    problem = load_problem(config.problem)
    study = open_study(config, problem)
    row = results["best"]
    os.makedirs("mine")
    open("mine/thesis.tex", "w").write("precious")
    for target, words in (("mine", "not a koopoc model folder"), (str(path.parent / "x"), "inside the sweep")):
        bad = SweepConfig(problem=config.problem, trials=2, export=target, progress=False)
        with pytest.raises(KoopocError, match=words):
            export_best(bad, problem, study, row, path.parent)
    assert open("mine/thesis.tex").read() == "precious"
