"""Layering: ``risknet`` is the pure core, ``bridge`` runs one way, and no module uses
another's private names.

- nothing in ``risknet/`` imports ``bridge``, ``sumo_scenarios``, ``argparse`` or
  ``rich`` (at module level or inside a function): the core computes, the
  bridge simulates and talks to people;
- importing the core's entry points loads none of those, nor SUMO or Zenoh;
- only ``bridge/cli`` parses arguments or prints with rich, and nothing imports it;
- the parts of ``bridge`` import each other one way (cli -> benchmarks ->
  campaign -> sim -> events -> live/store), and no modules import each other
  in a circle (type-only imports under ``if TYPE_CHECKING:`` aside);
- no module imports an underscore-prefixed name from another project module
  (``from x import _y``); ``private_imports`` finds them in one package.
"""

from __future__ import annotations

import ast
import collections
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = next(p for p in Path(__file__).resolve().parents if (p / "pyproject.toml").is_file())
PROJECT_PACKAGES = ("risknet", "bridge", "sumo_scenarios")
FORBIDDEN_IN_CORE = ("bridge", "sumo_scenarios", "argparse", "rich")


def python_files(package: str, root: Path = ROOT) -> list[Path]:
    return sorted((root / package).rglob("*.py"))


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path, root: Path = ROOT) -> list[tuple[int, str, list[str]]]:
    """``(line, absolute module, imported names)`` of every import in ``path``, at any
    depth (module level, functions, classes); relative imports resolved."""
    this = module_name(path, root)
    package = this if path.name == "__init__.py" else this.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            out.extend((node.lineno, alias.name, []) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            out.append((node.lineno, module, [alias.name for alias in node.names]))
    return out


def _type_checking_lines(tree: ast.AST) -> set[int]:
    lines: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.body:
                lines.update(range(child.lineno, child.end_lineno + 1))
    return lines


def runtime_imports(path: Path, root: Path = ROOT) -> list[tuple[int, str, list[str]]]:
    """:func:`imported_modules` less the type-only ones (under ``if TYPE_CHECKING:``)."""
    skip = _type_checking_lines(ast.parse(path.read_text(), filename=str(path)))
    return [entry for entry in imported_modules(path, root) if entry[0] not in skip]


def is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_imports(package: str, root: Path = ROOT) -> list[str]:
    """``path:line: from x import _y`` for each underscore-prefixed name a module of
    ``package`` imports from another project module."""
    found = []
    for path in python_files(package, root):
        this = module_name(path, root)
        for line, module, names in imported_modules(path, root):
            if module.split(".")[0] not in PROJECT_PACKAGES or module == this:
                continue
            for name in names:
                if is_private(name):
                    where = path.relative_to(root)
                    found.append(f"{where}:{line}: from {module} import {name}")
    return found


def test_core_imports_no_bridge_scenarios_or_interface_libraries():
    found = [
        f"{path.relative_to(ROOT)}:{line}: {module}"
        for path in python_files("risknet")
        for line, module, _ in imported_modules(path)
        if module.split(".")[0] in FORBIDDEN_IN_CORE
    ]
    assert found == []


def test_the_checks_see_function_level_relative_and_private_imports(tmp_path):
    pkg = tmp_path / "risknet" / "sub"
    pkg.mkdir(parents=True)
    (tmp_path / "risknet" / "__init__.py").write_text("")
    (tmp_path / "risknet" / "other.py").write_text("_hidden = 1\n__version__ = '1'\n")
    (pkg / "__init__.py").write_text("from .mod import _own_package_private\n")
    (pkg / "mod.py").write_text(
        "from risknet.other import __version__\n"
        "def f():\n"
        "    import argparse\n"
        "    from ..other import _hidden\n"
        "    from . import _sibling\n"
        "_own_package_private = _sibling = 0\n"
    )
    modules = {m for _, m, _ in imported_modules(pkg / "mod.py", tmp_path)}
    assert modules == {"risknet.other", "argparse", "risknet.sub"}
    assert private_imports("risknet", tmp_path) == [
        "risknet/sub/__init__.py:1: from risknet.sub.mod import _own_package_private",
        "risknet/sub/mod.py:4: from risknet.other import _hidden",
        "risknet/sub/mod.py:5: from risknet.sub import _sibling",
    ]


def test_measure_modules_do_not_import_the_registry():
    # one way: risknet.measures lists the baselines, the baselines know nothing of it
    found = [
        f"{path.relative_to(ROOT)}:{line}: {module}"
        for path in python_files("risknet/baselines")
        for line, module, _ in imported_modules(path)
        if module == "risknet.measures"
    ]
    assert found == []


@pytest.mark.parametrize("package", ["risknet", "sumo_scenarios", "bridge"])
def test_no_private_names_imported_across_modules(package):
    assert private_imports(package) == []


def test_importing_the_core_loads_no_bridge_sumo_zenoh_or_cli_libraries():
    code = (
        "import risknet, risknet.engine, risknet.measures, risknet.field; import sys; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('bridge', 'sumo_scenarios', 'libsumo', 'zenoh', 'argparse', 'rich')))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert result.stdout.strip() == "[]"


def test_only_the_command_line_parses_arguments_prints_with_rich_or_is_imported_as_such():
    found = []
    for package in ("bridge", "sumo_scenarios"):
        for path in python_files(package):
            if module_name(path).startswith("bridge.cli"):
                continue
            for line, module, _ in imported_modules(path):
                top = module.split(".")[0]
                if top in ("argparse", "rich") or module.startswith("bridge.cli"):
                    found.append(f"{path.relative_to(ROOT)}:{line}: {module}")
    assert found == []


# The parts of bridge and what each may import (at run time, at any depth).
BRIDGE_LAYERS = {
    "bridge.cli": {"bridge.benchmarks", "bridge.campaign", "bridge.sim", "bridge.events",
                   "bridge.live", "bridge.store", "bridge.report", "bridge.recordings",
                   "bridge.dashboard", "bridge.serve", "bridge.control"},
    # the browser view: reads runs from live (Zenoh) and store (Parquet), the road from sim
    "bridge.dashboard": {"bridge.sim", "bridge.live", "bridge.store"},
    "bridge.report": {"bridge.campaign", "bridge.events", "bridge.store"},
    "bridge.benchmarks": {"bridge.campaign", "bridge.sim", "bridge.events", "bridge.live",
                          "bridge.store", "bridge.recordings", "bridge.serve", "bridge.control"},
    "bridge.campaign": {"bridge.sim", "bridge.events", "bridge.live", "bridge.store"},
    "bridge.sim": {"bridge.events", "bridge.live", "bridge.store"},
    "bridge.events": {"bridge.store"},
    "bridge.live": {"bridge.store"},
    # recordings in and out: the replay feeds the same sinks as a SUMO run (store, live)
    # without SUMO, so it sits beside sim, not on it
    "bridge.recordings": {"bridge.live", "bridge.store"},
    "bridge.store": set(),
    # the scoring service: the engine behind a queryable, built on the live codec and
    # the stored schema (no SUMO); the command line and the benchmarks start it
    "bridge.serve": {"bridge.live", "bridge.store"},
    # external control: commands applied between steps, built on the live layer; the run
    # gets its hooks from the command line, so only cli and benchmarks import it
    "bridge.control": {"bridge.live", "bridge.store"},
}  # fmt: skip


def _bridge_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = collections.defaultdict(set)
    for path in python_files("bridge"):
        this = module_name(path)
        for _, module, _ in runtime_imports(path):
            if module.startswith("bridge.") and module != this:
                graph[this].add(module)
    return graph


def _part(module: str) -> str:
    return ".".join(module.split(".")[:2])


def test_the_parts_of_bridge_import_each_other_one_way():
    parts = {_part(module_name(p)) for p in python_files("bridge")} - {"bridge"}
    assert parts == set(BRIDGE_LAYERS), "a new part of bridge needs its place in the layers"
    wrong = sorted(
        f"{module} -> {target}"
        for module, targets in _bridge_graph().items()
        for target in targets
        if _part(target) != _part(module)
        and _part(module) != "bridge"
        and _part(target) not in BRIDGE_LAYERS[_part(module)]
    )
    assert wrong == []


def test_no_bridge_modules_import_each_other_in_a_circle():
    graph = _bridge_graph()
    modules = {module_name(p) for p in python_files("bridge")}

    def resolve(target: str) -> str:  # "bridge.x.name" imported from a package: the package
        while target not in modules and "." in target:
            target = target.rpartition(".")[0]
        return target

    edges = {m: {resolve(t) for t in ts} - {m} for m, ts in graph.items()}
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles = []

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(edges.get(module, ())):
            if state.get(target) == 1:
                cycles.append(" -> ".join([*path[path.index(target) :], target]))
            elif target not in state:
                visit(target, [*path, target])
        state[module] = 2

    for module in sorted(edges):
        if module not in state:
            visit(module, [module])
    assert cycles == []
