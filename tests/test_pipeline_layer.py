"""The pipeline package sits above the core: no core module imports koopoc.pipeline, and no module
but koopoc/pipeline/names.py builds or takes apart a station's signal names by their prefixes."""
import ast
from pathlib import Path

import pytest
from test_app_layer import imports_of, module_name     # one import resolver for both layer tests

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "koopoc"

# Above the core, and so free to import the pipeline: the package itself, the top-level facade
# (kp.pipeline, loaded on first use), the problem specs (a PipelineProblem names its stations) and
# the application layer (koopoc.app: problems, command line, jobs). Every other module, present or
# future, is core.
ABOVE_CORE = {"koopoc", "koopoc.problem"}
APP = "koopoc.app"
PIPELINE = "koopoc.pipeline"
# the prefixes of koopoc.pipeline.names: set point, drive speed, suction, discharge, power, segment flow
PREFIXES = ("f_", "n_", "Ps_", "Pd_", "power_", "Q_")


def sources(folder: Path):
    return sorted(p for p in folder.rglob("*.py") if "__pycache__" not in p.parts)


def core_modules():
    return [p for p in sources(PACKAGE) if module_name(p) not in ABOVE_CORE
            and not any(module_name(p) == top or module_name(p).startswith(top + ".") for top in (APP, PIPELINE))]


def test_the_scan_sees_the_core_and_the_pipeline():
    core = {module_name(p) for p in core_modules()}
    assert {"koopoc.plant", "koopoc.simulate", "koopoc.analysis", "koopoc.mpc.nmpc", "koopoc.data.historian.reading",
            "koopoc.koopman.edmd", "koopoc.plants.dubins"} <= core
    assert not any(m.startswith(PIPELINE) or m.startswith(APP) for m in core)
    # the resolver itself: the pipeline's own relative imports are seen as koopoc.pipeline.*
    names = {target for _, target in imports_of(PACKAGE / "pipeline" / "control" / "lineups.py")}
    assert {"koopoc.pipeline.names", "koopoc.pipeline.control.schedule_mpc", "koopoc.errors"} <= names


def test_no_core_module_imports_the_pipeline():
    offenders = [f"{p.relative_to(ROOT)}:{line}: {target}" for p in core_modules() for line, target in imports_of(p)
                 if target == PIPELINE or target.startswith(PIPELINE + ".")]
    assert offenders == [], "the core imports koopoc.pipeline:\n" + "\n".join(offenders)


def prefix_uses(path: Path, root: Path = ROOT) -> list[str]:
    """Where ``path`` holds a string constant that is a name prefix on its own: "Pd_" in
    ``n.startswith("Pd_")`` or ``"Pd_" + s``, and the text before the field in ``f"Pd_{s}"``
    (an f-string's literal parts are constants of their own)."""
    return [f"{path.relative_to(root)}:{node.lineno}: {node.value!r}"
            for node in ast.walk(ast.parse(path.read_text(), str(path)))
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in PREFIXES]


@pytest.mark.parametrize("folder", ["koopoc", "problems", "examples", "benchmarks"])
def test_only_the_names_module_knows_the_prefixes(folder):
    names_module = PACKAGE / "pipeline" / "names.py"
    offenders = [use for p in sources(ROOT / folder) if p != names_module for use in prefix_uses(p)]
    assert offenders == [], "station names built by prefix outside koopoc/pipeline/names.py:\n" + "\n".join(offenders)


def test_the_prefix_scan_finds_what_it_looks_for(tmp_path):
    sample = tmp_path / "sample.py"
    sample.write_text('a = f"Pd_{s}"\nb = n.startswith("f_")\nc = f"f_min {x}"\nd = "power_" + s\ne = "Q_delivery"\n')
    assert sorted(prefix_uses(sample, tmp_path)) == ["sample.py:1: 'Pd_'", "sample.py:2: 'f_'", "sample.py:4: 'power_'"]
