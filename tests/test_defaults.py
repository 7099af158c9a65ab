"""koopoc/defaults.py names each default that more than one module uses, and the modules use it."""
import ast
import inspect
from pathlib import Path

import pytest

import koopoc as kp
from koopoc import defaults
from koopoc.resources import cache_dir

PACKAGE = Path(kp.__file__).resolve().parent


def test_the_defaults_keep_their_values():
    # behaviour unchanged: the literals these replace
    assert (defaults.NUM_SHIFTS, defaults.NUM_SHIFTS_MIDDLE) == (7, 7)
    assert (defaults.CACHE_ENV, defaults.CACHE_FOLDER, defaults.DATA_CACHE) == ("KOOPOC_CACHE", "koopoc", "data")
    assert defaults.QP_SOLVER == "daqp" and defaults.PRESSURE_MARGIN == 150.0
    assert dict(defaults.IPOPT_QUIET) == {"print_level": 0, "sb": "yes"}


def test_the_losses_default_to_the_loss_windows():
    pytest.importorskip("torch")
    from koopoc.koopman.losses import evaluate_losses, koopman_losses

    for fn in (koopman_losses, evaluate_losses):
        params = inspect.signature(fn).parameters
        assert params["num_shifts"].default == defaults.NUM_SHIFTS
        assert params["num_shifts_middle"].default == defaults.NUM_SHIFTS_MIDDLE


def test_the_modules_default_to_them(monkeypatch, tmp_path):
    from koopoc.app.problems import load_problem
    from koopoc.pipeline.advisor import advise

    assert inspect.signature(advise).parameters["pressure_margin"].default == defaults.PRESSURE_MARGIN
    assert kp.MPCSpec(horizon=5, Q=(1.0,), R=(1.0,)).solver == defaults.QP_SOLVER
    assert inspect.signature(kp.pipeline.ScheduleMPC).parameters["solver"].default == defaults.QP_SOLVER
    assert load_problem("pipeline").mpc["pressure_margin"] == defaults.PRESSURE_MARGIN      # the shipped problem's
    monkeypatch.setenv(defaults.CACHE_ENV, str(tmp_path))
    assert cache_dir() == tmp_path
    monkeypatch.delenv(defaults.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache_dir() == tmp_path / defaults.CACHE_FOLDER


def _literal_defaults(tree):
    """(line, name) of every num_shifts / num_shifts_middle default written as a number: a keyword
    default in a signature, or the fallback of ``.get("num_shifts", 7)``."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            args = node.args
            pairs = list(zip(args.args[len(args.args) - len(args.defaults):], args.defaults))
            pairs += [(a, d) for a, d in zip(args.kwonlyargs, args.kw_defaults) if d is not None]
            found += [(d.lineno, a.arg) for a, d in pairs
                      if a.arg in ("num_shifts", "num_shifts_middle") and isinstance(d, ast.Constant)]
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get" \
                and len(node.args) == 2 and isinstance(node.args[0], ast.Constant) \
                and node.args[0].value in ("num_shifts", "num_shifts_middle") and isinstance(node.args[1], ast.Constant):
            found.append((node.lineno, node.args[0].value))
    return found


def test_no_module_writes_the_loss_windows_default_as_a_number():
    offenders = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for line, name in _literal_defaults(ast.parse(path.read_text(), str(path))):
            offenders.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {name}")
    assert not offenders, "use koopoc.defaults.NUM_SHIFTS / NUM_SHIFTS_MIDDLE:\n" + "\n".join(offenders)
