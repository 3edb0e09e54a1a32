"""The import graph of ``app``, ``core`` and ``hardware``, read from the source (every import
statement, those inside functions too, and ``importlib.import_module("literal")``): no
cycles, and imports point ``app → hardware → core`` only."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("app", "core", "hardware")


def _modules() -> dict[str, Path]:
    """Module name → file, for every module of the three packages."""
    out: dict[str, Path] = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _resolve(target: str, names: list[str]) -> set[str]:
    """The project modules an import of ``names`` from ``target`` loads: a name that is a
    submodule (``from app import calibration``) is that module, anything else ``target``."""
    found = {f"{target}.{n}" for n in names if f"{target}.{n}" in MODULES}
    if target in MODULES and len(found) < len(names):
        found.add(target)
    return found


def imports_of(name: str, *, type_only: bool = True) -> set[str]:
    """The project modules ``name`` imports (``type_only=False``: without the imports under
    ``if TYPE_CHECKING:``, which never run)."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    skip: set[int] = set()
    if not type_only:
        for node in ast.walk(tree):
            if isinstance(node, ast.If) and _type_checking(node):
                skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    out: set[str] = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                out |= _resolve(alias.name, [])
                if alias.name in MODULES:
                    out.add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out |= _resolve(target, [a.name for a in node.names])
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            literal = node.args[0].value
            if literal.startswith("."):
                literal = package + literal
            if literal in MODULES:
                out.add(literal)
    out.discard(name)
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_graph_sees_every_kind_of_import():
    """The reader itself: a plain import, a relative one, one inside a function, a submodule
    named in ``from … import``, and ``importlib.import_module`` of a literal."""
    assert "app.commands.bench" in imports_of("app.cli")
    assert "app.config" in imports_of("app.arguments")  # from .config import …
    assert "app.benchmarks.rsi" in imports_of("app.commands.bench")  # inside run()
    assert "app.calibration" in imports_of("app.commands.calibrate")  # from app import calibration
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_module_imports_another_in_a_cycle():
    graph = {name: imports_of(name, type_only=False) for name in MODULES}
    assert cycles(graph) == []


@pytest.mark.parametrize(
    ("package", "forbidden"), [("core", ("app", "hardware")), ("hardware", ("app",))]
)
def test_imports_point_app_to_hardware_to_core(package, forbidden):
    """Type-only imports count here too: they are a dependency of the design."""
    wrong = {
        (name, dep)
        for name in MODULES
        if name.split(".")[0] == package
        for dep in imports_of(name)
        if dep.split(".")[0] in forbidden
    }
    assert wrong == set()
