"""The import graph of ffloop and ffloop.drivers: no cycle, and the core never imports the simulator.

The graph is read from the source (``ast``), so an import inside a function counts as much
as one at the top of a module: both are a dependency, the lazy one only later. Imports under
``if TYPE_CHECKING:`` are left out: they are annotations, never run.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("ffloop",)
CORE = ("ffloop.ff", "ffloop.optics", "ffloop.daemon")
SIMULATOR = ("ffloop.drivers.sim", "ffloop.simulate")


def _within(module: str, packages: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


def modules(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the packages, by dotted name (a package by its ``__init__``)."""
    found = {}
    for package in PACKAGES:
        for path in (root / package).rglob("*.py"):
            parts = path.relative_to(root).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skipped: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skipped.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    return skipped


def _imported_names(name: str, path: Path) -> Iterator[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    skipped = _type_checking_nodes(tree)
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join([*base, *([node.module] if node.module else [])])
            else:
                source = node.module or ""
            # ``from P import m`` depends on the module P.m when there is one, else on P
            yield from (f"{source}.{alias.name}" for alias in node.names)


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """Module -> the modules of the packages it imports (lazily or not)."""
    known = modules(root)
    graph: dict[str, set[str]] = {}
    for name, path in known.items():
        targets = set()
        for imported in _imported_names(name, path):
            while imported and imported not in known:
                imported = imported.rpartition(".")[0]
            if imported and imported != name:
                targets.add(imported)
        graph[name] = targets
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while (w := stack.pop()) != v:
                on_stack.discard(w)
                component.append(w)
            on_stack.discard(v)
            component.append(v)
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def test_the_graph_sees_lazy_imports_and_leaves_out_type_checking_ones() -> None:
    graph = import_graph()
    assert "ffloop.ff.configure" in graph["ffloop.daemon.runner"]  # inside a method
    assert "ffloop.config" in graph["ffloop.daemon.runner"]  # at the top
    assert "ffloop.config" not in graph["ffloop.drivers.factory"]  # under TYPE_CHECKING only
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_module_of_ffloop_or_drivers_imports_itself_through_others() -> None:
    assert cycles(import_graph()) == []


def test_the_core_imports_no_simulator_module() -> None:
    graph = import_graph()
    found = {
        module: sorted(t for t in targets if _within(t, SIMULATOR))
        for module, targets in graph.items()
        if _within(module, CORE)
    }
    assert {m: t for m, t in found.items() if t} == {}


def test_drivers_never_import_the_configuration() -> None:
    # The configuration builds the drivers' arguments (driver_options, simulated_bench_setup).
    graph = import_graph()
    found = [
        m
        for m, targets in graph.items()
        if _within(m, ("ffloop.drivers",)) and "ffloop.config" in targets
    ]
    assert found == []
