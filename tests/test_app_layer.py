"""The application layer (koopoc.app: problems, the command line, the jobs) sits above the library:
no module outside it imports it, at the top of a file or inside a function."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "koopoc"
APP = "koopoc.app"


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path, root: Path = ROOT) -> list[tuple[int, str]]:
    """Every module an import anywhere in ``path`` names (inside functions too), relative imports
    resolved, with its line: ``import X`` gives X; ``from X import a`` gives X and X.a (``from
    koopoc import app`` imports a module); ``importlib.import_module("X")`` gives X."""
    name = module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            out += [(node.lineno, target)] + [(node.lineno, f"{target}.{alias.name}") for alias in node.names]
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module" \
                and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
            target = node.args[0].value
            if target.startswith("."):
                anchor = node.args[1].value if len(node.args) > 1 and isinstance(node.args[1], ast.Constant) else package
                target = anchor + target
            out.append((node.lineno, target))
    return out


def in_app(module: str) -> bool:
    return module == APP or module.startswith(APP + ".")


def offenders(root: Path = ROOT) -> list[str]:
    return [f"{p.relative_to(root)}:{line}: {target}"
            for p in sorted((root / "koopoc").rglob("*.py")) if "__pycache__" not in p.parts
            and not in_app(module_name(p, root)) for line, target in imports_of(p, root) if in_app(target)]


def test_the_app_layer_holds_the_jobs_and_the_command_line():
    app = {module_name(p) for p in (PACKAGE / "app").glob("*.py")}
    assert {"koopoc.app.cli", "koopoc.app.run", "koopoc.app.training", "koopoc.app.sweep", "koopoc.app.sweep_results",
            "koopoc.app.shipping", "koopoc.app.pipeline_job", "koopoc.app.problems"} <= app
    for gone in ("cli", "run", "shipping", "sweep", "sweep_results", "demo", "report"):
        assert not (PACKAGE / f"{gone}.py").exists(), gone
    assert not (PACKAGE / "pipeline" / "job.py").exists()


def test_no_library_module_imports_the_app_layer():
    found = offenders()
    assert found == [], "the library imports koopoc.app:\n" + "\n".join(found)


def test_the_scan_finds_every_kind_of_import_of_the_app(tmp_path):
    core = tmp_path / "koopoc" / "mpc"
    core.mkdir(parents=True)
    (tmp_path / "koopoc" / "app").mkdir()
    (tmp_path / "koopoc" / "app" / "run.py").write_text("from ..mpc import thing\n")      # the app may import the library
    (core / "__init__.py").write_text("from .. import app\n")
    (core / "late.py").write_text("def f():\n    from ..app.run import run\n    import koopoc.app.cli\n"
                                  "    importlib.import_module('koopoc.app.sweep')\n")
    (core / "fine.py").write_text("from ..koopman import load\nimport koopoc.application_notes\n")
    assert offenders(tmp_path) == ["koopoc/mpc/__init__.py:1: koopoc.app", "koopoc/mpc/late.py:2: koopoc.app.run",
                                   "koopoc/mpc/late.py:2: koopoc.app.run.run", "koopoc/mpc/late.py:3: koopoc.app.cli",
                                   "koopoc/mpc/late.py:4: koopoc.app.sweep"]
