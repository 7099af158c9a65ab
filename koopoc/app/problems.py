"""Problem files: a shipped problem by name (``dubins``) or a file by path, loaded with its
relative model folders made absolute. The specs a problem file fills in (:class:`koopoc.Problem`,
:class:`koopoc.ModelSpec`, ...) are the library's, in :mod:`koopoc.problem`."""
from __future__ import annotations

import importlib.util
import traceback
from dataclasses import replace
from pathlib import Path

from ..errors import ArgumentError, FileError
from ..problem import PipelineProblem, Problem
from ..resources import problems_dir


def load_problem(name_or_path) -> "Problem | PipelineProblem":
    """A shipped problem by name (``dubins``) or a problem file by path; its ``problem`` variable.

    Parameters
    ----------
    name_or_path : str or path-like
        A shipped problem's name, or the path of a ``.py`` file that defines ``problem``.

    Returns
    -------
    Problem or PipelineProblem

    Examples
    --------
    >>> from koopoc.app.problems import load_problem
    >>> load_problem("dubins").mpc.horizon
    20
    """
    if not isinstance(name_or_path, (str, Path)):
        raise ArgumentError(f"problem: expected a shipped name or a path to a .py file, got {type(name_or_path).__name__}")
    path = Path(name_or_path)
    if path.suffix != ".py":
        path = problems_dir() / f"{name_or_path}.py"
    if not path.is_file():
        shipped = sorted(p.stem for p in problems_dir().glob("*.py"))
        raise ArgumentError(f"problem: expected a shipped name {shipped} or a path to a .py file, got {str(name_or_path)!r}")
    spec = importlib.util.spec_from_file_location(f"koopoc_problem_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except SyntaxError as exc:
        raise FileError(f"{path}:{exc.lineno}: syntax error: {exc.msg}") from None
    except Exception as exc:    # the problem file's own error: where in it, and what
        frames = [f for f in traceback.extract_tb(exc.__traceback__) if Path(f.filename).resolve() == path.resolve()]
        line = f":{frames[-1].lineno}" if frames else ""
        raise FileError(f"{path}{line}: the problem file failed ({type(exc).__name__}: {exc})") from None
    problem = getattr(module, "problem", None)
    if not isinstance(problem, (Problem, PipelineProblem)):
        raise FileError(f"{path}: expected a variable `problem = kp.Problem(...)`, got {type(problem).__name__}")
    return with_model_root(problem, problem_root(path))


def problem_root(path) -> Path:
    """The folder a problem file's relative model paths start from: the one holding its
    ``problems/`` folder (so ``models/dubins`` of the shipped problems is the installation's), or
    the file's own folder when it is not in a folder named ``problems``.

    Parameters
    ----------
    path : path-like
        The problem file.

    Returns
    -------
    Path
    """
    folder = Path(path).resolve().parent
    return folder.parent if folder.name == "problems" else folder


def with_model_root(problem, root: Path):
    """``problem`` with its relative shipped model folders made absolute under ``root``, so no
    command looks for them in the working directory.

    Parameters
    ----------
    problem : Problem or PipelineProblem
    root : Path
        The folder relative model paths start from (:func:`problem_root`).

    Returns
    -------
    Problem or PipelineProblem
    """
    def absolute(folder):
        return None if folder is None else str(Path(root, folder))    # an absolute folder stays as it is

    model = replace(problem.model, shipped={k: absolute(v) for k, v in problem.model.shipped.items()},
                    controllers={k: (label, absolute(f)) for k, (label, f) in problem.model.controllers.items()})
    if isinstance(problem, PipelineProblem):
        return replace(problem, model=model, lineups=tuple((r, absolute(f)) for r, f in problem.lineups))
    return replace(problem, model=model)
