"""The shape of ``plant_emulator``, read with ``ast`` (nothing is imported).

Every import counts: module level, inside functions, under ``TYPE_CHECKING``,
and the submodule names of the lazy table in ``__init__``.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "plant_emulator"
#: Project packages the plant emulator must not import (it may use qempc and dbc).
FORBIDDEN = {"runtime", "partition_tools", "hil"}
MAX_LINES = 80


def _modules() -> dict[str, ast.Module]:
    return {("plant_emulator" if p.stem == "__init__" else f"plant_emulator.{p.stem}"):
            ast.parse(p.read_text(), str(p)) for p in sorted(PACKAGE.glob("*.py"))}


def _imports(name: str, tree: ast.Module) -> set[str]:
    """Absolute names of everything the module imports."""
    package = "plant_emulator"
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = f"{package}.{base}" if base else package
            out.add(base)
            if base == package:   # "from . import x"
                out.update(f"{package}.{alias.name}" for alias in node.names)
        elif (isinstance(node, ast.Assign) and name == package
              and any(isinstance(t, ast.Name) and t.id == "_LAZY" for t in node.targets)):
            out.update(f"{package}.{v.value}" for v in node.value.values)   # the lazy table
    return out


def test_no_import_of_runtime_partition_tools_or_hil():
    for name, tree in _modules().items():
        top = {imp.split(".")[0] for imp in _imports(name, tree)}
        assert not top & FORBIDDEN, f"{name} imports {sorted(top & FORBIDDEN)}"


def test_no_import_circles_between_modules():
    modules = _modules()
    graph = {name: {imp for imp in _imports(name, tree) if imp in modules and imp != name}
             for name, tree in modules.items()}
    graph["plant_emulator"] = set()    # the package's lazy table is a way in, not a dependency
    done: set[str] = set()

    def visit(name: str, path: tuple[str, ...]) -> None:
        if name in path:
            pytest.fail("import circle: " + " -> ".join(path[path.index(name):] + (name,)))
        if name in done:
            return
        for dep in sorted(graph[name]):
            visit(dep, path + (name,))
        done.add(name)

    for name in sorted(graph):
        visit(name, ())
    assert not any("plant_emulator" in deps for deps in graph.values())


def test_clock_does_not_depend_on_the_node():
    deps = _imports("plant_emulator.clock", _modules()["plant_emulator.clock"])
    assert not {"plant_emulator.node", "plant_emulator.scenarios"} & deps


def _is_kernel(fn: ast.FunctionDef) -> bool:
    return any("njit" in ast.unparse(d) for d in fn.decorator_list)


def test_functions_are_short():
    long = []
    for name, tree in _modules().items():
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)) and not _is_kernel(fn):
                lines = fn.end_lineno - fn.lineno + 1
                if lines > MAX_LINES:
                    long.append(f"{name}.{fn.name}: {lines} lines")
    assert not long
