"""The architecture, checked over every module under ``src/``, with no skip lists.

- The layering contract, pyproject.toml's ``[tool.importlinter]``, passes ``lint-imports``:
  the estimators' sub-packages import only the layers below theirs, and the simulator never
  imports the estimators.
- The same layers hold when the modules are imported (which also sees imports made by name,
  ``importlib.import_module``, that no static check can).
- From the source (:mod:`ast`), every import statement counted, a function's too: no import
  cycle among the modules; no module imports 4 or more private names of another; no class
  is defined inside a function; no simulator module imports the estimators.

Each check is a function of a source tree, and each is shown to fail on a small bad tree
built in ``tmp_path``: a check that cannot fail proves nothing.
"""

from __future__ import annotations

import ast
import functools
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser, as the project's dependency tomli
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
SIMULATOR, ESTIMATORS = "blur_env", "estimators"
MAX_PRIVATE_NAMES = 3  # a module may take at most this many private names from another


# --- the source tree, read with ast -----------------------------------------------------------


@dataclass(frozen=True)
class Import:
    """One imported module, as an import statement (or ``import_module("...")``) names it.

    ``target`` is the absolute module name; ``names`` the names taken from it (``from target
    import a, b``), empty where the statement imports the module itself.
    """

    importer: str
    target: str
    names: tuple[str, ...]
    line: int


def modules(root: Path) -> dict[str, Path]:
    """Every module under ``root`` (a ``src`` folder) by its dotted name (a package by its
    ``__init__.py``'s)."""
    found = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        found[".".join(parts)] = path
    return found


@functools.cache
def _parse(text: str, filename: str) -> ast.Module:
    """A module's syntax tree, parsed once per text (the checks all walk the same tree)."""
    return ast.parse(text, filename=filename)


def _tree_of(path: Path) -> ast.Module:
    return _parse(path.read_text(encoding="utf-8"), str(path))


def _base(importer: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute module a ``from ... import`` reads from (relative ones resolved)."""
    if not node.level:
        return node.module or ""
    package = importer.split(".") if is_package else importer.split(".")[:-1]
    if node.level - 1 > len(package) - 1:
        raise ValueError(f"{importer}: line {node.lineno}: a relative import beyond the top-level package")
    base = package[:len(package) - (node.level - 1)]
    return ".".join([*base, node.module] if node.module else base)


def _imports_of(node: ast.AST, importer: str, is_package: bool, known: dict) -> Iterator[Import]:
    if isinstance(node, ast.Import):
        for alias in node.names:
            yield Import(importer, alias.name, (), node.lineno)
    elif isinstance(node, ast.ImportFrom):
        base = _base(importer, is_package, node)
        for alias in node.names:
            if f"{base}.{alias.name}" in known:  # from a package import one of its modules
                yield Import(importer, f"{base}.{alias.name}", (), node.lineno)
            else:
                yield Import(importer, base, (alias.name,), node.lineno)
    elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
          and isinstance(node.args[0].value, str) and not node.args[0].value.startswith(".")
          and getattr(node.func, "attr", getattr(node.func, "id", None)) == "import_module"):
        yield Import(importer, node.args[0].value, (), node.lineno)  # importlib.import_module("a.b")


def imports(root: Path) -> list[Import]:
    """Every import of every module under ``root``: at the top, in functions, in classes."""
    known = modules(root)
    found = []
    for name, path in known.items():
        tree = _tree_of(path)
        for node in ast.walk(tree):
            found.extend(_imports_of(node, name, path.name == "__init__.py", known))
    return found


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the modules under ``root`` it imports."""
    known = modules(root)
    graph: dict[str, set[str]] = {name: set() for name in known}
    for imp in imports(root):
        if imp.target in known:
            graph[imp.importer].add(imp.target)
    return graph


def import_cycles(root: Path) -> list[str]:
    """Each import cycle among the modules under ``root``, as ``a -> b -> a``: one per group
    of modules that reach each other (Tarjan's strongly connected components)."""
    graph = import_graph(root)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    groups: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while not group or group[-1] != v:
                group.append(stack.pop())
            if len(group) > 1 or v in graph[v]:
                groups.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [" -> ".join(_cycle_through(graph, group)) for group in groups]


def _cycle_through(graph: dict[str, set[str]], group: list[str]) -> list[str]:
    """One cycle from ``group[0]`` back to itself inside the group (breadth first: a shortest)."""
    start, inside = group[0], set(group)
    paths = {start: [start]}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w in sorted(graph[v] & inside):
            if w == start:
                return [*paths[v], start]
            if w not in paths:
                paths[w] = [*paths[v], w]
                queue.append(w)
    raise AssertionError(f"no cycle through {start}")  # a group found by Tarjan always has one


def private_name_imports(root: Path, limit: int = MAX_PRIVATE_NAMES) -> list[str]:
    """Each module that imports more than ``limit`` private names (``_name``, not dunders) of
    another module under ``root``, with the names."""
    known = modules(root)
    taken: dict[tuple[str, str], set[str]] = {}
    for imp in imports(root):
        private = {n for n in imp.names if n.startswith("_") and not n.startswith("__")}
        if private and imp.target in known:
            taken.setdefault((imp.importer, imp.target), set()).update(private)
    return [f"{importer} imports {len(names)} private names of {target}: {', '.join(sorted(names))}"
            for (importer, target), names in sorted(taken.items()) if len(names) > limit]


def classes_in_functions(root: Path) -> list[str]:
    """Each class defined inside a function (at any depth) of a module under ``root``, with
    the innermost function it is built in."""
    found = []
    for name, path in modules(root).items():
        tree = _tree_of(path)
        found.extend(f"{name}:{node.lineno}: class {node.name} inside {function}()"
                     for node, function in _classes_in(tree, None))
    return found


def _classes_in(node: ast.AST, function: str | None) -> Iterator[tuple[ast.ClassDef, str]]:
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.ClassDef) and function is not None:
            yield child, function
        inner = child.name if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) else function
        yield from _classes_in(child, inner)


def simulator_imports_of_estimators(root: Path) -> list[str]:
    """Each import, anywhere in a simulator module under ``root``, of the estimators."""
    return [f"{imp.importer}:{imp.line}: imports {imp.target}" for imp in imports(root)
            if _within(imp.importer, SIMULATOR) and _within(imp.target, ESTIMATORS)]


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


# --- the same, when imported ------------------------------------------------------------------

IMPORT_LAYERS = """
import importlib, json, pkgutil, sys

def fail(name):  # walk_packages skips a package it cannot import unless told otherwise
    raise ImportError(f"cannot import {name}")

def load(name):
    module = importlib.import_module(name)
    for info in pkgutil.walk_packages(getattr(module, "__path__", []), name + ".", onerror=fail):
        importlib.import_module(info.name)

layers = json.loads(sys.argv[1])  # bottom to top, each a list of packages or modules
problems = []
for i, layer in enumerate(layers[:-1]):  # nothing is above the top layer
    for name in layer:
        load(name)
    above = [name for higher in layers[i + 1:] for name in higher]
    problems += [f"importing {'|'.join(layer)} (and the layers below) loads {m}" for m in sorted(sys.modules)
                 if any(m == a or m.startswith(a + ".") for a in above)]
print(json.dumps(problems))
"""


def loaded_above(layers: list[list[str]], path: Path | None = None) -> list[str]:
    """In a fresh interpreter, import every module of each layer but the top one, bottom to
    top (``layers``: lists of packages or modules, top first, as in the contract); each module
    of a higher layer already loaded then was loaded by a lower one. ``path``: where the
    packages are (None: as installed)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(path or ""),
                                                                     os.environ.get("PYTHONPATH", "")]))}
    proc = subprocess.run([sys.executable, "-c", IMPORT_LAYERS, json.dumps(layers[::-1])], capture_output=True,
                          text=True, timeout=300, env=env, cwd=path or ROOT)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def contract_layers(pyproject: Path = ROOT / "pyproject.toml") -> list[list[str]]:
    """The layers contract's layers, top first, as full module names."""
    with open(pyproject, "rb") as f:
        config = tomllib.load(f)["tool"]["importlinter"]
    (contract,) = [c for c in config["contracts"] if c["type"] == "layers"]
    containers = contract.get("containers", [""])
    return [[f"{c}.{tail.strip()}".lstrip(".") for c in containers for tail in layer.split("|")]
            for layer in contract["layers"]]


def lint_imports(cwd: Path = ROOT, path: Path | None = None) -> subprocess.CompletedProcess:
    """``lint-imports`` on the contracts in ``cwd``'s pyproject.toml (no cache written)."""
    script = Path(sys.executable).with_name("lint-imports")
    command = ([str(script)] if script.is_file()
               else [sys.executable, "-c", "from importlinter.cli import lint_imports_command as c; c()"])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(path or ""),
                                                                     os.environ.get("PYTHONPATH", "")]))}
    return subprocess.run([*command, "--no-cache"], capture_output=True, text=True, timeout=300, cwd=cwd, env=env)


# --- the checks on the real tree --------------------------------------------------------------


def test_the_layering_contract_passes():
    proc = lint_imports()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Contracts: 2 kept, 0 broken." in proc.stdout


def test_the_contract_covers_every_sub_package_of_the_estimators():
    """The contract is exhaustive (a new sub-package must be placed in it) and its layers are
    the estimators' sub-packages, so the runtime check below walks them all."""
    layered = {name for layer in contract_layers() for name in layer}
    children = {name for name in modules(SRC) if name.count(".") == 1 and _within(name, ESTIMATORS)}
    assert layered == children


def test_importing_a_layer_loads_nothing_above_it():
    assert loaded_above(contract_layers()) == []


def test_the_simulator_never_imports_the_estimators_when_imported():
    """Every simulator module, imported: no estimators module is loaded."""
    assert loaded_above([[ESTIMATORS], [SIMULATOR]]) == []


def test_the_simulator_never_imports_the_estimators_in_its_source():
    assert simulator_imports_of_estimators(SRC) == []


def test_no_import_cycle():
    assert import_cycles(SRC) == []


def test_no_module_imports_four_or_more_private_names_of_another():
    assert private_name_imports(SRC) == []


def test_no_class_is_defined_inside_a_function():
    # the package, and the scripts a user reads beside it
    for root in (SRC, ROOT / "benchmarks", ROOT / "examples"):
        assert classes_in_functions(root) == [], root.name


def package_imports_from_inside(root: Path, package: str = ESTIMATORS) -> list[str]:
    """Each import of the bare ``package`` by one of its own modules: the package's lazy
    names (PEP 562, through strings) would hide a lower layer reaching a higher one from
    import-linter, so the modules import what they use from where it is defined."""
    return [f"{imp.importer}:{imp.line}: imports {imp.target}" for imp in imports(root)
            if imp.target == package and imp.importer != package and _within(imp.importer, package)]


def test_no_estimators_module_imports_the_bare_package():
    assert package_imports_from_inside(SRC) == []


def test_the_bare_package_check_sees_a_lazy_name_taken_from_the_container(tmp_path):
    root = _tree(tmp_path, {
        "estimators/__init__.py": "",
        "estimators/core/__init__.py": "",
        "estimators/core/base.py": "def f():\n    from estimators import FastStateObservation\n",
    })
    assert package_imports_from_inside(root) == ["estimators.core.base:2: imports estimators"]


# --- each check fails on a bad tree -----------------------------------------------------------


def _tree(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


def test_the_cycle_check_sees_a_cycle_through_a_function_level_import(tmp_path):
    src = _tree(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": "from .b import B\nA = 1\n",
        "pkg/b.py": "B = 2\n\ndef late():\n    from . import a\n    return a.A\n",
        "pkg/c.py": "from pkg import a\n",
    })
    assert import_cycles(src) == ["pkg.a -> pkg.b -> pkg.a"]
    (src / "pkg" / "b.py").write_text("B = 2\n")
    assert import_cycles(src) == []


def test_the_cycle_check_sees_a_module_importing_its_own_package_back(tmp_path):
    """``from . import name`` in a module its package's ``__init__`` imports is a cycle (the
    shape of a module reading the package's ``__version__``)."""
    src = _tree(tmp_path, {
        "pkg/__init__.py": "from .files import write\n__version__ = '1'\n",
        "pkg/files.py": "def write():\n    from . import __version__\n    return __version__\n",
    })
    assert import_cycles(src) == ["pkg -> pkg.files -> pkg"]


def test_the_cycle_check_sees_import_module_with_a_literal_name(tmp_path):
    src = _tree(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": "import importlib\n\ndef f():\n    return importlib.import_module('pkg.b')\n",
        "pkg/b.py": "import pkg.a\n",
    })
    assert import_cycles(src) == ["pkg.a -> pkg.b -> pkg.a"]


def test_the_private_names_check_counts_names_across_statements(tmp_path):
    src = _tree(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/low.py": "_a = _b = _c = _d = 1\n__dunder__ = 2\n",
        "pkg/high.py": "from .low import _a, _b, __dunder__\n\ndef f():\n    from pkg.low import _c\n    return _c\n",
    })
    assert private_name_imports(src) == []  # three private names (the dunder is not one)
    (src / "pkg" / "high.py").write_text("from .low import _a, _b\n\ndef f():\n    from pkg.low import _c, _d\n")
    assert private_name_imports(src) == ["pkg.high imports 4 private names of pkg.low: _a, _b, _c, _d"]


def test_the_class_check_sees_a_class_built_inside_a_function(tmp_path):
    src = _tree(tmp_path, {
        "pkg/__init__.py": "class Fine:\n    def method(self):\n        return 1\n",
        "pkg/adapter.py": "def make(base):\n    if base:\n        class Adapter(base):\n            pass\n"
                          "        return Adapter\n",
    })
    assert classes_in_functions(src) == ["pkg.adapter:3: class Adapter inside make()"]


def test_the_simulator_check_sees_a_function_level_import_of_the_estimators(tmp_path):
    src = _tree(tmp_path, {
        f"{SIMULATOR}/__init__.py": "",
        f"{SIMULATOR}/cli.py": "def main():\n    from estimators.core import base\n    return base\n",
        f"{ESTIMATORS}/__init__.py": "import blur_env\n",
    })
    assert simulator_imports_of_estimators(src) == ["blur_env.cli:2: imports estimators.core"]


def test_the_runtime_check_sees_a_lower_layer_loading_a_higher_one_by_name(tmp_path):
    """A lower layer that loads a higher one through ``importlib`` at import time: only the
    import sees it."""
    src = _tree(tmp_path, {
        "layered/__init__.py": "",
        "layered/high.py": "from . import low\n",
        "layered/low/__init__.py": "",
        "layered/low/sneaky.py": "import importlib\nname = 'layered.' + 'high'\nimportlib.import_module(name)\n",
    })
    assert loaded_above([["layered.high"], ["layered.low"]], src) == [
        "importing layered.low (and the layers below) loads layered.high"]
    (src / "layered" / "low" / "sneaky.py").write_text("")
    assert loaded_above([["layered.high"], ["layered.low"]], src) == []


BAD_ESTIMATORS = {
    # the project's shape: every layer present, the container's names loaded by name (PEP 562)
    f"{SIMULATOR}/__init__.py": "",
    f"{ESTIMATORS}/__init__.py": "import importlib\n\ndef __getattr__(name):\n"
                                 "    return importlib.import_module(f'.{name}', __name__)\n",
    **{f"{ESTIMATORS}/{name}/__init__.py": "" for name in
       ("experiments", "control", "wrappers", "sysid", "ibe", "moments", "recording", "core")},
    f"{ESTIMATORS}/cli.py": "from .experiments import runner\n",
    f"{ESTIMATORS}/experiments/runner.py": "from ..ibe import estimator\nimport blur_env\n",
    f"{ESTIMATORS}/ibe/estimator.py": "from ..core import base\n",
    f"{ESTIMATORS}/core/base.py": "import blur_env\n",
}


@pytest.mark.parametrize("bad, broken", [
    ({}, None),
    ({f"{ESTIMATORS}/core/batch.py": "def many():\n    from ..ibe import estimator\n"},
     "estimators.core is not allowed to import estimators.ibe"),
    ({f"{ESTIMATORS}/moments/ekf.py": "from ..recording import archive\n", f"{ESTIMATORS}/recording/archive.py": ""},
     "estimators.moments is not allowed to import estimators.recording"),
    ({f"{ESTIMATORS}/wrappers/single.py": "from ..control import lqr\n", f"{ESTIMATORS}/control/lqr.py": ""},
     "estimators.wrappers is not allowed to import estimators.control"),
    ({f"{SIMULATOR}/cli.py": "def main():\n    import estimators\n"}, "the simulator never imports the estimators"),
    ({f"{ESTIMATORS}/plugins/__init__.py": ""}, "The following modules are not listed as layers"),
])
def test_the_contract_fails_on_a_tree_that_breaks_it(tmp_path, bad, broken):
    """The real contract (pyproject.toml's section, copied) on a small tree of the project's
    shape: kept as it is; broken by an import against the layers (a function's too), by the
    simulator importing the estimators, or by a sub-package left out of the layers."""
    with open(ROOT / "pyproject.toml", "rb") as f:
        contracts = tomllib.load(f)["tool"]["importlinter"]
    src = _tree(tmp_path / "src", {**BAD_ESTIMATORS, **bad})
    _tree(tmp_path, {"importlinter.toml": _toml({"tool": {"importlinter": contracts}})})
    proc = lint_imports(cwd=tmp_path, path=src)
    # it read the tree here, not the installed project
    assert f"Analyzed {len(modules(src))} files" in proc.stdout, proc.stdout + proc.stderr
    if broken is None:
        assert proc.returncode == 0, proc.stdout + proc.stderr
    else:
        assert proc.returncode != 0 and broken in proc.stdout, proc.stdout + proc.stderr


def _toml(config: dict) -> str:
    """The import-linter section as TOML (strings, booleans and lists of strings suffice)."""
    section = config["tool"]["importlinter"]
    lines = ["[tool.importlinter]"]
    lines += [f"{k} = {json.dumps(v)}" for k, v in section.items() if k != "contracts"]
    for contract in section["contracts"]:
        lines.append("[[tool.importlinter.contracts]]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in contract.items()]
    return "\n".join(lines) + "\n"
