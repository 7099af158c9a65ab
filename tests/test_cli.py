"""The koopoc command: help, data generation, a run of a problem's NMPC alone, and one-line errors
with exit code 2."""
import subprocess
import sys

import pytest

import koopoc as kp
from koopoc.app.cli import main


def run(*args):
    return subprocess.run([sys.executable, "-m", "koopoc.app.cli", *args], capture_output=True, text=True)


def test_help_lists_the_subcommands():
    out = run("--help")
    assert out.returncode == 0
    assert all(name in out.stdout for name in ("run", "train", "sweep", "data"))
    assert "{run," in out.stdout and ",nmpc," not in out.stdout     # NMPC alone: koopoc run --controllers nmpc


def test_data_generation_writes_a_loadable_set(tmp_path, capsys):
    assert main(["data", "dubins-bezier", "--n-traj", "3", "--n-points", "60", "--seed", "4",
                 "--out", str(tmp_path / "bez"), "--quiet"]) == 0
    data = kp.Trajectories.load(tmp_path / "bez")
    assert len(data) == 3 and data.x.shape == (3, 60, 4)
    assert "saved" in capsys.readouterr().out


def test_excitation_needs_its_box(tmp_path):
    out = run("data", "excitation", "--plant", "vanderpol", "--out", str(tmp_path / "e"))
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("koopoc: error:") and "x0" in lines[0]


def test_bad_value_is_one_line_and_exit_2(tmp_path):
    out = run("data", "dubins-bezier", "--n-traj", "0", "--out", str(tmp_path / "x"))
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "n-traj" in out.stderr
    assert run("run", "nosuchproblem").returncode == 2


# a problem with a Deep Koopman model and an EDMD baseline, whose data are quick to make
TINY = """
import koopoc as kp
problem = kp.Problem(
    name="tiny", plant=kp.plants.DubinsCar, dt=0.01,
    data=kp.DataSpec(kp.data.dubins_bezier, params={"n_traj": 10, "n_points": 121}, seed=1),
    model=kp.ModelSpec(deep={"num_real": 2, "num_complex_pairs": 1, "widths": (8,)}, training={"epochs": 1},
                       baselines=(("DMDc", kp.dictionaries.Identity),)),
    mpc=kp.MPCSpec(horizon=10, Q=(100.0, 100.0, 10.0, 10.0), R=(1e-2, 1e-2), use_input_reference=True),
    task=kp.TrackingTask(n_references=1, mae_max=1e-3),
)
"""


@pytest.mark.slow
def test_run_with_the_nmpc_alone_trains_nothing_and_uses_the_problems_settings(tmp_path, capsys, monkeypatch):
    import koopoc.app.training as training

    monkeypatch.setattr(training, "learner_class", lambda: pytest.fail("a model was trained"))
    problem = tmp_path / "tiny.py"
    problem.write_text(TINY)
    assert main(["run", str(problem), "--controllers", "nmpc", "--out", str(tmp_path / "runs"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "1 of 1 runs pass" in out and "KoopmanMPC" not in out
    report = next((tmp_path / "runs").glob("tiny-*/report.md")).read_text()
    assert "NMPC (true model)" in report and "KoopmanMPC" not in report
    assert '"controllers": [\n    "NMPC (true model)"\n  ]' in report and '"horizon": 10' in report
    # a model label and a short name select the same controller; the Deep Koopman model stays untrained
    assert main(["run", str(problem), "--controllers", "DMDc", "--controllers", "edmd", "--out", str(tmp_path / "e"),
                 "--quiet"]) == 0
    report = next((tmp_path / "e").glob("tiny-*/report.md")).read_text()
    assert "KoopmanMPC (DMDc)" in report and "NMPC (true model)" not in report and "Deep Koopman" not in report


def test_a_controller_the_problem_has_not_is_refused_in_one_line(tmp_path, capsys):
    problem = tmp_path / "tiny.py"
    problem.write_text(TINY)
    code, err = one_line(capsys, "run", str(problem), "--controllers", "lqr", "--out", str(tmp_path))
    assert code == 2 and "--controllers: expected one of nmpc, koopman, deep, edmd, model-free" in err
    assert "'KoopmanMPC (Deep Koopman)', 'KoopmanMPC (DMDc)', 'NMPC (true model)'" in err and "'lqr'" in err
    code, err = one_line(capsys, "run", str(problem), "--controllers", "model-free", "--out", str(tmp_path))
    assert code == 2 and "tiny has no model-free controller" in err
    assert not list(tmp_path.glob("tiny-*"))        # refused before a run folder is made


def test_options_that_do_not_apply_are_refused(tmp_path):
    out = run("run", "dubins", "--nmpc")
    assert out.returncode == 2 and "--nmpc: only the pipeline problems take it" in out.stderr
    out = run("data", "dubins-bezier", "--u-low", "-1", "--out", str(tmp_path / "d"))
    assert out.returncode == 2 and "--u-low" in out.stderr


@pytest.mark.slow
def test_schedule_names_a_pipeline_schedule():
    out = run("run", "pipeline", "--schedule", "no such schedule")
    assert out.returncode == 2 and "--schedule: pipeline has no schedule 'no such schedule'; it has [" in out.stderr
    assert "'low and high'" in out.stderr
    out = run("run", "dubins", "--schedule", "low and high")
    assert out.returncode == 2 and "--schedule: only the pipeline problems take it" in out.stderr
    out = run("run", "pipeline", "--controllers", "lqr")
    assert out.returncode == 2 and "--controllers: expected one of rule, koopman, nmpc or a controller of pipeline" \
        in out.stderr


def test_a_pipeline_run_selects_its_controllers_by_short_name_or_label():
    from koopoc.app.pipeline_job import KOOPMAN, NMPC_LABEL, RULE, select_controllers
    from koopoc.app.problems import load_problem

    problem = load_problem("pipeline")
    assert select_controllers(problem) is None and select_controllers(problem, nmpc=True) is None
    assert select_controllers(problem, ["nmpc"]) == [NMPC_LABEL]
    assert select_controllers(problem, ["koopman"], nmpc=True) == [KOOPMAN, NMPC_LABEL]
    assert select_controllers(problem, [RULE, "KOOPMAN"]) == [RULE, KOOPMAN]


def one_line(capsys, *argv):
    """(exit code, stderr) of the command run in this process; stderr must be one koopoc line."""
    try:
        code = main(list(argv))
    except SystemExit as exc:       # argparse's error path
        code = exc.code
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("koopoc: "), err
    return code, err


@pytest.mark.parametrize("argv, words", [
    (["run", "dubins", "--out", "FILE"], "expected a folder, got the file"),
    (["run", "dubins", "--out", "FILE/sub"], "not writable"),
    (["sweep", "dubins", "--study", "../escape"], "without path separators"),
    (["run", "dubins", "--controllers", "nosuch"], "--controllers"),
    (["nmpc", "cartpole"], "invalid choice"),
    (["advise", "--model", "m", "--historian", "h", "--schedule", "s", "--horizon", "-5"], "--horizon"),
    (["advise", "--model", "m", "--historian", "h", "--schedule", "s", "--horizon", "100000"], "in [1, 1000]"),
    (["advise", "--model", "m", "--historian", "h", "--schedule", "s", "--now", "garbage"], "ISO 8601"),
    (["advise", "--model", "m", "--historian", "h", "--schedule", "s", "--pressure-margin", "inf"], "finite"),
    (["data", "dubins-bezier", "--out", "x", "--x0-low", "nan"], "finite"),
    (["train", "dubins", "--interval", "zero"], "expected an integer"),
    (["nosuchcommand"], "invalid choice"),
])
def test_bad_options_end_in_one_line_with_exit_2(tmp_path, monkeypatch, capsys, argv, words):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "FILE").write_text("")
    code, err = one_line(capsys, *argv)
    assert code == 2 and words in err


def test_a_broken_problem_file_is_named_with_its_line(tmp_path, capsys):
    bad = tmp_path / "bad.py"
    bad.write_text("import koopoc as kp\nproblem = kp.Problem(\n")
    code, err = one_line(capsys, "run", str(bad), "--out", str(tmp_path))
    assert code == 2 and f"{bad}:2" in err and "syntax error" in err
    bad.write_text("x = 1\nraise RuntimeError('no licence server')\n")
    code, err = one_line(capsys, "run", str(bad), "--out", str(tmp_path))
    assert code == 2 and f"{bad}:2" in err and "RuntimeError: no licence server" in err


def test_interrupt_and_unexpected_errors_are_one_line(monkeypatch, capsys, tmp_path):
    import koopoc.app.cli as cli

    def interrupted(args):
        raise KeyboardInterrupt

    def buggy(args):
        raise TypeError("a bug")

    for func, code, words in ((interrupted, 130, "interrupted"), (buggy, 1, "unexpected TypeError: a bug")):
        monkeypatch.setattr(cli, "_cmd_convert_model", func)
        got, err = one_line(capsys, "convert-model", str(tmp_path))
        assert got == code and words in err
    with pytest.raises(TypeError):
        main(["--debug", "convert-model", str(tmp_path)])


def test_a_missing_file_is_one_line(capsys, tmp_path):
    code, err = one_line(capsys, "convert-model", str(tmp_path / "nothing"))
    assert code == 2 and "nothing" in err
