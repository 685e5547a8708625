"""The layers of DESIGN.md, enforced: imports point downwards only, and no module imports
another module's private names.

cam -> robotprog / metrology -> compensation -> web: cam imports none of the others;
robotprog and metrology import only cam (not each other); compensation imports cam,
robotprog and metrology (not web); web may import all. Every import counts: at the top,
inside functions, and ``importlib.import_module("...")`` / ``__import__("...")`` with a
constant name. A private name (``_x``, not a dunder) of another project module is neither
imported (``from compensation.diagnose import _text``) nor reached as an attribute of an
imported module (``import compensation.loop as lp; lp._moran``); aliasing a public name to
a private local one (``from robotprog.dynamics import tcp_frame as _tcp_frame``) is fine.
The checker itself is tested on small sources first, so that the tree tests can fail.
"""

from __future__ import annotations

import ast
import functools
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.conftest import ROOT

PACKAGES = ("cam", "robotprog", "metrology", "compensation", "web")
ALLOWED = {
    "cam": {"cam"},
    "robotprog": {"cam", "robotprog"},
    "metrology": {"cam", "metrology"},
    "compensation": {"cam", "robotprog", "metrology", "compensation"},
    "web": set(PACKAGES),
}


@dataclass(frozen=True)
class Import:
    """One import in a module: the module imported (absolute, dotted), the names taken from
    it (empty for ``import x``) and the line."""

    module: str
    names: tuple[str, ...]
    line: int


def is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def module_name(path: Path, root: Path = ROOT) -> str:
    """Dotted name of the module in ``path`` (a package's ``__init__.py`` is the package)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_modules(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the project's packages: dotted name -> file."""
    return {
        module_name(p, root): p
        for pkg in PACKAGES
        for p in sorted((root / pkg).rglob("*.py"))
        if ".venv" not in p.parts
    }


def _absolute(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join([*base, *([node.module] if node.module else [])])


def _constant_import(node: ast.Call) -> str | None:
    """The module of ``importlib.import_module("m")``, ``import_module("m")`` or
    ``__import__("m")`` with a constant string, else None."""
    f = node.func
    name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None
    if name not in ("import_module", "__import__") or not node.args:
        return None
    arg = node.args[0]
    return arg.value if isinstance(arg, ast.Constant) and isinstance(arg.value, str) else None


def imports_of(source: str, module: str, is_package: bool = False) -> list[Import]:
    """All imports of a module's source, wherever they stand (functions, branches)."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [Import(a.name, (), node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = tuple(a.name for a in node.names)
            found.append(Import(_absolute(node, module, is_package), names, node.lineno))
        elif isinstance(node, ast.Call) and (target := _constant_import(node)):
            found.append(Import(target, (), node.lineno))
    return found


def _dotted(node: ast.AST) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute) and (base := _dotted(node.value)):
        return f"{base}.{node.attr}"
    return None


def private_attributes(source: str, module: str, modules, is_package: bool = False):
    """(line, "m._x") for every private attribute ``_x`` read from a project module ``m``
    other than ``module`` through a name the imports bound to it."""
    tree = ast.parse(source)
    bound: dict[str, str] = {}  # local name -> project module
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                top = a.name.split(".")[0]
                bound[a.asname or top] = a.name if a.asname else top
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(node, module, is_package)
            for a in node.names:
                if f"{base}.{a.name}" in modules:
                    bound[a.asname or a.name] = f"{base}.{a.name}"
    found = []
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Attribute) and is_private(node.attr)):
            continue
        owner = _dotted(node.value)
        if owner is None or owner.split(".")[0] not in bound:
            continue
        head, _, rest = owner.partition(".")
        target = ".".join(filter(None, [bound[head], rest]))
        if target in modules and target != module:
            found.append((node.lineno, f"{target}.{node.attr}"))
    return found


def violations(source: str, module: str, modules, is_package: bool = False) -> list[str]:
    """What ``module``'s source does against the layers and the privacy rule, one line per
    offence (empty: none). ``modules``: the project's module names."""
    layer = module.split(".")[0]
    out = []
    for imp in imports_of(source, module, is_package):
        top = imp.module.split(".")[0]
        if top in PACKAGES and top not in ALLOWED[layer]:
            out.append((imp.line, f"{layer} imports {imp.module} (layer {top})"))
        if top in PACKAGES and imp.module != module:
            for name in filter(is_private, imp.names):
                out.append((imp.line, f"private {imp.module}.{name} imported"))
    for line, name in private_attributes(source, module, modules, is_package):
        out.append((line, f"private {name} used"))
    return [f"{module}:{line}: {what}" for line, what in sorted(out)]


@functools.cache
def tree_violations(root: Path = ROOT) -> dict[str, list[str]]:
    """The offences of every module of the tree, by package."""
    modules = project_modules(root)
    out: dict[str, list[str]] = {pkg: [] for pkg in PACKAGES}
    for name, path in modules.items():
        found = violations(path.read_text(), name, modules, path.name == "__init__.py")
        out[name.split(".")[0]] += found
    return out


# --- the checker on small sources -----------------------------------------------------

MODULES = {
    "compensation",
    "compensation.cli",
    "compensation.diagnose",
    "compensation.loop",
    "metrology",
    "metrology.tracker",
    "robotprog",
    "robotprog.dynamics",
    "robotprog.tracking",
    "web",
    "web.cli",
}


def test_checker_flags_the_cli_importing_web_cli():
    """The issue's first offender: compensation/cli.py importing the UI command."""
    src = "import click\n\nfrom web.cli import ui\n"
    assert violations(src, "compensation.cli", MODULES) == [
        "compensation.cli:3: compensation imports web.cli (layer web)"
    ]


def test_checker_flags_tracking_importing_metrology():
    """The issue's second offender: robotprog/tracking.py taking CHI3_95 from metrology."""
    src = "from cam import se3\nfrom metrology.tracker import CHI3_95\n"
    assert violations(src, "robotprog.tracking", MODULES) == [
        "robotprog.tracking:2: robotprog imports metrology.tracker (layer metrology)"
    ]


def test_checker_sees_imports_inside_functions_and_by_name():
    src = (
        "import importlib\n"
        "def ui():\n"
        "    from web.cli import ui\n"
        "    return importlib.import_module('web.app')\n"
        "def peer():\n"
        "    import metrology.tracker\n"
    )
    assert violations(src, "compensation.cli", MODULES) == [
        "compensation.cli:3: compensation imports web.cli (layer web)",
        "compensation.cli:4: compensation imports web.app (layer web)",
    ]
    assert len(violations(src, "robotprog.tracking", MODULES)) == 3
    assert violations("from .. import tracker\n", "metrology.align.fine", MODULES) == []
    assert violations("from ..metrology import tracker\n", "robotprog.x", MODULES) == [
        "robotprog.x:1: robotprog imports metrology (layer metrology)"
    ]


def test_checker_flags_private_names_of_other_modules():
    src = (
        "from compensation.diagnose import _text, diagnosis_text\n"
        "import compensation.loop as lp\n"
        "from compensation import loop\n"
        "import compensation.diagnose\n"
        "z = lp._moran(1) + loop._noise() + compensation.diagnose._text\n"
    )
    assert violations(src, "compensation.cli", MODULES) == [
        "compensation.cli:1: private compensation.diagnose._text imported",
        "compensation.cli:5: private compensation.diagnose._text used",
        "compensation.cli:5: private compensation.loop._moran used",
        "compensation.cli:5: private compensation.loop._noise used",
    ]


def test_checker_allows_public_names_dunders_and_own_privates():
    src = (
        "from robotprog.dynamics import tcp_frame as _tcp_frame\n"
        "import robotprog.dynamics as _dyn\n"
        "from compensation.loop import __doc__\n"
        "import numpy as np\n"
        "x = np._NoValue, _dyn.simulate, _dyn.__name__\n"
    )
    assert violations(src, "compensation.cli", MODULES) == []
    # a module's own private names, and those of objects that are not modules
    own = "import compensation.cli as me\nfrom compensation.cli import _helper\nme._x\n"
    assert violations(own, "compensation.cli", MODULES) == []
    obj = "from compensation.diagnose import Diagnosis\nDiagnosis._fields\n"
    assert violations(obj, "compensation.cli", MODULES) == []


def test_checker_reads_the_real_tree():
    modules = project_modules()
    assert {"cam.se3", "metrology", "robotprog.tracking", "web.state"} <= set(modules)
    found = imports_of((ROOT / "robotprog" / "tracking.py").read_text(), "robotprog.tracking")
    assert any(imp.module == "robotprog.ik" for imp in found)


# --- the tree -------------------------------------------------------------------------


@pytest.mark.parametrize("package", PACKAGES)
def test_imports_point_downwards(package):
    bad = [v for v in tree_violations()[package] if " imports " in v]
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


@pytest.mark.parametrize("package", PACKAGES)
def test_no_private_name_crosses_modules(package):
    bad = [v for v in tree_violations()[package] if ": private " in v]
    assert not bad, "private names used across modules:\n" + "\n".join(bad)
