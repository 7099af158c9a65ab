"""The koopoc command: help, data generation, one NMPC run, and one-line errors with exit code 2."""
import subprocess
import sys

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
    assert out.stderr.strip().count("\n") == 0 and "n_traj" in out.stderr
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
