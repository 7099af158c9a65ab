"""The koopoc command: help, data generation, one NMPC run, and one-line errors with exit code 2."""
import subprocess
import sys

import pytest

import koopoc as kp
from koopoc.cli import main


def run(*args):
    return subprocess.run([sys.executable, "-m", "koopoc.cli", *args], capture_output=True, text=True)


def test_help_lists_the_subcommands():
    out = run("--help")
    assert out.returncode == 0
    assert "nmpc" in out.stdout and "data" in out.stdout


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
    assert run("nmpc", "nosuchproblem").returncode == 2


def test_nmpc_dubins_writes_a_report(tmp_path, capsys):
    assert main(["nmpc", "dubins", "--n-references", "1", "--out", str(tmp_path), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "1 of 1 runs pass" in out
    report = next(tmp_path.glob("dubins-nmpc-*/report.md"))
    assert "NMPC (true model)" in report.read_text()


def test_options_that_do_not_apply_are_refused(tmp_path):
    out = run("nmpc", "cartpole", "--seed", "3")
    assert out.returncode == 2 and "--seed" in out.stderr
    out = run("data", "dubins-bezier", "--u-low", "-1", "--out", str(tmp_path / "d"))
    assert out.returncode == 2 and "--u-low" in out.stderr


def test_schedule_names_a_pipeline_schedule():
    out = run("run", "pipeline", "--schedule", "no such schedule")
    assert out.returncode == 2 and "--schedule: pipeline has no schedule 'no such schedule'; it has [" in out.stderr
    assert "'low and high'" in out.stderr
    out = run("run", "dubins", "--schedule", "low and high")
    assert out.returncode == 2 and "--schedule: only the pipeline problems take it" in out.stderr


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
    (["nmpc", "dubins", "--out", "FILE/sub"], "not writable"),
    (["sweep", "dubins", "--study", "../escape"], "without path separators"),
    (["nmpc", "dubins", "--n-references", "0"], "--n-references"),
    (["nmpc", "cartpole", "--horizon", "-5"], "--horizon"),
    (["nmpc", "cartpole", "--horizon", "100000"], "in [1, 1000]"),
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
    import koopoc.cli as cli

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
