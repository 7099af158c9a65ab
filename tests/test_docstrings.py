"""Every public function and class of koopoc documents each of its parameters (numpydoc).

In the style of python-control's ``docstrings_test.py``: walk what the package and each of its
subpackages export, and for every function, class and public method compare the signature with the
docstring's ``Parameters`` section. A parameter is documented by an entry ``name : type`` (or a
bare ``name``) at the section's own indentation; ``*args`` and ``**kwargs`` by such an entry too.
Unlike python-control's, a missing entry fails the test: the list it prints is the work to do.
"""
from __future__ import annotations

import importlib
import inspect
import pkgutil
import re
import types

import pytest

import koopoc

# Parameters that need no entry, each with its reason. Keep it short.
SKIP_PARAMETERS = {"self", "cls"}

SECTION_RULE = re.compile(r"^-{3,}\s*$")


def _namespaces():
    """koopoc, each of its subpackages, and every module a namespace exports (kp.analysis, ...)."""
    found = {"koopoc": koopoc}
    for info in pkgutil.walk_packages(koopoc.__path__, "koopoc."):
        if info.ispkg:
            found[info.name] = importlib.import_module(info.name)
    queue = list(found.values())
    while queue:
        module = queue.pop()
        for name in _exported_names(module):
            obj = getattr(module, name, None)
            if isinstance(obj, types.ModuleType) and obj.__name__.startswith("koopoc.") \
                    and obj.__name__ not in found:
                found[obj.__name__] = obj
                queue.append(obj)
    return found


def _exported_names(module):
    """The module's ``__all__``; without one, a package's public koopoc attributes (what its
    ``__init__`` imports) or a plain module's public names defined in it."""
    if hasattr(module, "__all__"):
        return list(module.__all__)
    is_package = hasattr(module, "__path__")
    names = []
    for name, obj in vars(module).items():
        if name.startswith("_"):
            continue
        home = obj.__name__ if isinstance(obj, types.ModuleType) else getattr(obj, "__module__", None)
        if not isinstance(home, str):
            continue
        if isinstance(obj, types.ModuleType):
            continue        # a submodule is an attribute of its package once imported, not an export
        if home == module.__name__ or (is_package and home.startswith("koopoc")):
            names.append(name)
    return names


def _documented(obj):
    """The public callables to check: (qualified name, object, signature owner), deduplicated."""
    seen, out = set(), []
    for mod_name, module in sorted(_namespaces().items()):
        for name in _exported_names(module):
            try:
                obj = getattr(module, name)
            except AttributeError as exc:       # an __all__ entry that does not resolve is a bug too
                out.append((f"{mod_name}.{name}", exc, None))
                continue
            if not (inspect.isclass(obj) or inspect.isfunction(obj)):
                continue
            if not getattr(obj, "__module__", "").startswith("koopoc") or id(obj) in seen:
                continue
            seen.add(id(obj))
            where = f"{obj.__module__}.{obj.__qualname__}"
            out.append((where, obj, None))
            if inspect.isclass(obj):
                for attr, member in _public_methods(obj):
                    if id(member) in seen:
                        continue
                    seen.add(id(member))
                    out.append((f"{member.__module__}.{member.__qualname__}", member, obj))
    return out


def _public_methods(cls):
    """Public methods (and ``__call__``) that koopoc itself defines on ``cls`` or its bases."""
    for name in sorted(dir(cls)):
        if name.startswith("_") and name != "__call__":
            continue
        for base in cls.__mro__:
            if name in vars(base):
                raw = vars(base)[name]
                break
        else:
            continue
        func = raw.__func__ if isinstance(raw, (staticmethod, classmethod)) else raw
        if inspect.isfunction(func) and func.__module__.startswith("koopoc"):
            yield name, func


def parameters_section(doc: str) -> list[str] | None:
    """The names a numpydoc ``Parameters`` section lists, or None when there is no such section."""
    lines = doc.expandtabs().splitlines()
    for i in range(len(lines) - 1):
        if lines[i].strip() in ("Parameters", "Other Parameters") and SECTION_RULE.match(lines[i + 1].strip()):
            break
    else:
        return None
    names = []
    for k in range(len(lines) - 1):
        if lines[k].strip() not in ("Parameters", "Other Parameters") \
                or not SECTION_RULE.match(lines[k + 1].strip()):
            continue
        indent = len(lines[k]) - len(lines[k].lstrip())
        j = k + 2
        while j < len(lines):
            line = lines[j]
            if j + 1 < len(lines) and line.strip() and SECTION_RULE.match(lines[j + 1].strip()) \
                    and len(line) - len(line.lstrip()) == indent:
                break                                   # the next section
            if line.strip() and len(line) - len(line.lstrip()) == indent:
                head = line.strip().split(" : ")[0]
                names.extend(n.strip().replace("\\", "") for n in head.split(","))
            j += 1
    return names


def _signature(obj, owner):
    if inspect.isclass(obj):
        # a class's own constructor, not object's or Exception's
        if not any("__init__" in vars(b) or "__new__" in vars(b) or "__dataclass_fields__" in vars(b)
                   for b in obj.__mro__ if b.__module__.startswith("koopoc")):
            return None
    try:
        return inspect.signature(obj)
    except (TypeError, ValueError):
        return None


def _docstring(obj):
    doc = inspect.getdoc(obj) or ""
    if inspect.isclass(obj) and "__init__" in vars(obj) and vars(obj)["__init__"].__doc__:
        doc += "\n\n" + inspect.getdoc(vars(obj)["__init__"])
    return doc


def missing_parameters():
    """(name, problem) for every public callable whose docstring lacks a parameter's entry."""
    problems = []
    for where, obj, owner in _documented(koopoc):
        if isinstance(obj, Exception):
            problems.append((where, f"does not resolve: {obj}"))
            continue
        doc = _docstring(obj)
        if not doc.strip():
            problems.append((where, "has no docstring"))
            continue
        sig = _signature(obj, owner)
        if sig is None:
            continue
        wanted = []
        for name, par in sig.parameters.items():
            if name in SKIP_PARAMETERS or name.startswith("_"):
                continue
            if par.kind is inspect.Parameter.VAR_POSITIONAL:
                name = "*" + name
            elif par.kind is inspect.Parameter.VAR_KEYWORD:
                name = "**" + name
            wanted.append(name)
        if not wanted:
            continue
        listed = parameters_section(doc)
        if listed is None:
            problems.append((where, f"has no Parameters section for {', '.join(wanted)}"))
            continue
        for name in wanted:
            if name not in listed:
                loose = re.search(rf"^\s*{re.escape(name)}:", doc, re.M)
                hint = " (written 'name:'; numpydoc wants 'name : type')" if loose else ""
                problems.append((where, f"does not document parameter {name!r}{hint}"))
    return problems


def test_the_section_parser_reads_numpydoc_entries():
    doc = inspect.cleandoc("""Summary.

        Parameters
        ----------
        x, y : float
            The point; a line of text : with a colon is not an entry.
        flag
            A bare name is an entry.
        *args : float
        \\*\\*kwargs
            Passed on.

        Returns
        -------
        z : float
        """)
    assert parameters_section(doc) == ["x", "y", "flag", "*args", "**kwargs"]
    assert parameters_section("Summary.\n\nx : float\n    Not in a section.") is None


def test_the_walk_reaches_the_public_api():
    names = {where for where, _, _ in _documented(koopoc)}
    for expected in ("koopoc.plant.Plant", "koopoc.simulate.simulate", "koopoc.mpc.nmpc.NMPC.__call__",
                     "koopoc.data.trajectories.Trajectories.split", "koopoc.analysis.eigenvalues",
                     "koopoc.koopman.dictionaries.Polynomial"):
        assert expected in names, expected


def test_every_public_callable_documents_each_parameter():
    problems = missing_parameters()
    report = "\n".join(f"{where}: {problem}" for where, problem in problems)
    assert not problems, f"{len(problems)} undocumented parameters:\n{report}"


API_PAGES = __import__("pathlib").Path(__file__).resolve().parent.parent / "docs" / "api"
AUTO_DIRECTIVE = re.compile(r"^\.\. auto(?:class|function|exception|data)::\s*(\S+)", re.M)
AUTO_MODULE_MEMBERS = re.compile(r"^\.\. automodule::\s*(\S+)\n(?:[ ]+:[\w-]+:.*\n)*?[ ]+:members:", re.M)


def _resolve(dotted):
    module, _, attr = dotted.rpartition(".")
    return getattr(importlib.import_module(module), attr)


def test_every_public_name_has_an_entry_in_the_api_reference():
    documented = set()
    for page in sorted(API_PAGES.glob("*.rst")):
        text = page.read_text()
        for dotted in AUTO_DIRECTIVE.findall(text):
            documented.add(id(_resolve(dotted)))
        # ``.. automodule:: X`` with ``:members:`` documents what X exports (its __all__)
        for dotted in AUTO_MODULE_MEMBERS.findall(text):
            module = importlib.import_module(dotted)
            documented.update(id(getattr(module, name)) for name in _exported_names(module))
    missing = [where for where, obj, owner in _documented(koopoc)
               if owner is None and not isinstance(obj, Exception) and id(obj) not in documented]
    assert not missing, ("public names without an autodoc entry in docs/api/*.rst (add an "
                         ".. autoclass:: or .. autofunction:: line where the name belongs):\n"
                         + "\n".join(missing))
