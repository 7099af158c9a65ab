"""The package's layout rules: no module imports another module's private name, and no import
circle among koopoc's modules, counting every import: at the top, inside functions (which run
late but still make the two modules depend on each other) and under ``if TYPE_CHECKING``."""
import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "koopoc"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _resolve(module: str, node: ast.ImportFrom, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[:len(base) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def _imports():
    """(importing module, imported module, names, top level?) for every import in koopoc."""
    for path in sorted(PACKAGE.rglob("*.py")):
        module, tree = _module_name(path), ast.parse(path.read_text())
        top = {id(n) for n in tree.body}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                yield module, _resolve(module, node, path.name == "__init__.py"), [a.name for a in node.names], \
                    id(node) in top
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    yield module, alias.name, [], id(node) in top


def test_no_module_imports_another_modules_private_name():
    offenders = [f"{importer} imports {name} from {source}" for importer, source, names, _ in _imports()
                 for name in names if name.startswith("_") and not name.startswith("__") and source != importer]
    assert not offenders, offenders


def _graph() -> dict:
    """{module: the koopoc modules it imports}, every import counted (a package's own
    submodules left out)."""
    modules = {_module_name(p) for p in PACKAGE.rglob("*.py")}
    graph: dict = {m: set() for m in modules}
    for importer, source, names, _ in _imports():
        if not source.startswith("koopoc"):
            continue
        targets = [f"{source}.{n}" for n in names if f"{source}.{n}" in modules] or [source]
        graph[importer].update(t for t in targets if t in modules and t != importer)
    # a package's __init__ importing its own submodules is how packages work: only module <-> module counts
    for m in modules:
        graph[m] = {t for t in graph[m] if not (m.startswith(t + ".") or t.startswith(m + "."))}
    return graph


def test_the_graph_counts_imports_inside_functions():
    graph = _graph()
    # rollout_refit imports DeepKoopman (and so torch) only when it checks its members
    assert "koopoc.koopman.deep" in graph["koopoc.koopman.rollout_refit"]
    assert "koopoc.koopman.train" in graph["koopoc.koopman.deep"]


def test_no_import_circle_among_the_modules():
    graph = _graph()
    modules = set(graph)
    state, cycles = {}, []

    def visit(m, stack):
        state[m] = "open"
        for t in sorted(graph[m]):
            if state.get(t) == "open":
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t, stack + [t])
        state[m] = "done"

    for m in sorted(modules):
        if m not in state:
            visit(m, [m])
    assert not cycles, cycles


def test_the_trainer_refits_and_export_use_the_models_public_surface():
    # what trains, refits or exports a DeepKoopman reads and sets no private attribute of another
    # object (the model's, its network's): the model's public methods are the contract
    offenders = []
    for name in ("train", "refit", "rollout_refit", "export"):
        path = PACKAGE / "koopman" / f"{name}.py"
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__") \
                    and not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
                offenders.append(f"{name}.py:{node.lineno}: .{node.attr}")
    assert not offenders, offenders
