"""Outputs written whole and never over another's: run folders, replaced folders, moved-aside
models; and shipped problems' model folders found from any working directory."""
import os
from pathlib import Path

import pytest

from koopoc.app.folders import run_folder
from koopoc.app.problems import load_problem
from koopoc.errors import KoopocError
from koopoc.files import moved_aside, replaced_folder, save_figure, write_text


def test_two_runs_in_the_same_second_get_their_own_folders(tmp_path, monkeypatch):
    monkeypatch.setattr("time.strftime", lambda fmt: "20261218-010203")     # one second for all three
    folders = [run_folder(tmp_path / "runs", "dubins") for _ in range(3)]
    assert [f.name for f in folders] == ["dubins-20261218-010203", "dubins-20261218-010203-2",
                                         "dubins-20261218-010203-3"]
    assert all(f.is_dir() and not any(f.iterdir()) for f in folders)
    with_figures = run_folder(tmp_path / "runs", "dubins", figures=True)
    assert with_figures.name == "dubins-20261218-010203-4" and os.listdir(with_figures) == ["figures"]


def test_a_run_folder_under_a_file_is_a_koopoc_error(tmp_path):
    (tmp_path / "f").write_text("")
    with pytest.raises(KoopocError, match="cannot make a run folder"):
        run_folder(tmp_path / "f", "x")


def test_replaced_folder_swaps_whole_or_not_at_all(tmp_path):
    target = tmp_path / "out"
    with replaced_folder(target) as tmp:
        (tmp / "a").write_text("1")
    assert (target / "a").read_text() == "1"
    with pytest.raises(RuntimeError):
        with replaced_folder(target, replaceable=lambda f: True) as tmp:
            (tmp / "a").write_text("2")
            raise RuntimeError("interrupted")
    assert (target / "a").read_text() == "1" and sorted(os.listdir(tmp_path)) == ["out"]
    with pytest.raises(KoopocError, match="holding other files"):
        with replaced_folder(target):
            pass


def test_moved_aside_keeps_the_folder(tmp_path):
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "x").write_text("kept")
    aside = moved_aside(tmp_path / "m")
    assert not (tmp_path / "m").exists() and (aside / "x").read_text() == "kept"
    (tmp_path / "m").mkdir()
    assert moved_aside(tmp_path / "m") != aside


def test_write_text_replaces_atomically(tmp_path):
    write_text(tmp_path / "t", "one")
    write_text(tmp_path / "t", "two")
    assert (tmp_path / "t").read_text() == "two" and os.listdir(tmp_path) == ["t"]


def test_a_figure_that_fails_to_render_leaves_the_old_image_and_no_partial_file(tmp_path):
    from matplotlib.figure import Figure

    fig = Figure()
    fig.add_subplot().plot([0, 1], [1, 0])
    path = save_figure(fig, tmp_path / "f.png")
    old = path.read_bytes()
    assert old.startswith(b"\x89PNG") and os.listdir(tmp_path) == ["f.png"]

    class Broken(Exception):
        pass

    def fail(*args, **kwargs):
        raise Broken
    fig.axes[0].plot([0, 1], [0, 1])
    fig.savefig = fail          # an interrupted render (a full disk, Ctrl-C)
    with pytest.raises(Broken):
        save_figure(fig, path)
    assert path.read_bytes() == old and os.listdir(tmp_path) == ["f.png"]


def test_a_report_names_only_what_was_written_before_it(tmp_path, monkeypatch):
    import numpy as np

    import koopoc.app.report as report
    from koopoc.simulate import ClosedLoopResult

    res = ClosedLoopResult(x=np.zeros((3, 1)), u=np.zeros((2, 1)), reference=np.zeros((3, 1)), dt=0.1, stats=(),
                           state_names=("x",), input_names=("u",))
    rows = [report.Row("case", "ctrl", res, True)]
    written = []
    real = report.write_text
    monkeypatch.setattr(report, "write_text", lambda path, text: written.append(path.name) or real(path, text))
    path = report.write_report(tmp_path, "t", rows, settings={}, figures=[])
    assert written == ["metrics.json", "report.md"] and path == tmp_path / "report.md"
    assert sorted(os.listdir(tmp_path)) == ["metrics.json", "report.md"]


def test_shipped_model_folders_do_not_depend_on_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    problem = load_problem("dubins")
    folder = Path(problem.model.shipped[1])
    assert folder.is_absolute() and (folder / "model.json").is_file()
    pipeline = load_problem("pipeline")
    assert all(Path(f).is_absolute() and (Path(f) / "model.json").is_file() for _, f in pipeline.models())


def test_a_problem_files_relative_models_start_from_its_folder(tmp_path):
    (tmp_path / "problems").mkdir()
    text = (Path(__file__).parent.parent / "problems" / "dubins.py").read_text()
    for path, root in ((tmp_path / "problems" / "mine.py", tmp_path), (tmp_path / "mine.py", tmp_path)):
        path.write_text(text)
        assert Path(load_problem(str(path)).model.shipped[1]) == root / "models" / "dubins"
