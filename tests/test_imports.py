"""Dependency direction between our packages, read from the source with ``ast``.

The rule (DEVELOPERS.md): ``qempc`` <- ``dbc`` <- ``plant_emulator``, ``runtime``
<- ``partition_tools`` <- ``hil``; nothing imports ``hil``; no import circles
between modules. Every import counts: module level, inside functions, under
``TYPE_CHECKING``, ``importlib.import_module("...")`` / ``__import__("...")``
calls, and strings that name one of our modules (``"pkg.mod"`` or
``"pkg.mod:Attr"``, the form registries use).

A second check runs the runtime in a fresh interpreter and looks at
``sys.modules``: a vehicle install has no numba, scipy or matplotlib.
"""
from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path


from support import ROOT
PACKAGES = ("qempc", "dbc", "plant_emulator", "runtime", "partition_tools", "hil")
ALLOWED: dict[str, set[str]] = {
    "qempc": set(),
    "dbc": {"qempc"},
    "plant_emulator": {"qempc", "dbc"},
    "runtime": {"qempc", "dbc"},
    "partition_tools": {"qempc", "dbc", "plant_emulator", "runtime"},
    "hil": {"qempc", "dbc", "plant_emulator", "runtime", "partition_tools"},
}
HEAVY = ("numba", "scipy", "matplotlib", "casadi", "dask", "tqdm")
_MODULE_STRING = re.compile(r"^(%s)(\.[A-Za-z_]\w*)*(:[A-Za-z_]\w*)?$" % "|".join(PACKAGES))


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            out[_module_name(path)] = path
    return out


MODULES = _modules()


def _resolve(module: str, is_package: bool, level: int, target: str | None) -> str:
    """Absolute name of ``from <level dots><target> import ...`` inside ``module``."""
    base = module.split(".")
    if not is_package:
        base = base[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([target] if target else []))


def _closest_module(name: str) -> str | None:
    """``name`` or its longest prefix that is one of our modules."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def imports_of(module: str) -> list[tuple[int, str]]:
    """(line, imported module) for every import of ``module``, lazy ones and strings included."""
    path = MODULES[module]
    is_package = path.name == "__init__.py"
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = (_resolve(module, is_package, node.level, node.module) if node.level
                    else node.module or "")
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                found.append((node.lineno, sub if sub in MODULES else base))
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            text = node.value.strip()
            if _MODULE_STRING.match(text):
                found.append((node.lineno, text.split(":")[0]))
    return found


def _package(name: str) -> str:
    return name.split(".")[0]


def direction_violations() -> list[str]:
    """Imports against the allowed direction, as ``file:line: a -> b``."""
    out = []
    for module, path in MODULES.items():
        own = _package(module)
        for line, target in imports_of(module):
            other = _package(target)
            if other in PACKAGES and other != own and other not in ALLOWED[own]:
                out.append(f"{path.relative_to(ROOT)}:{line}: {module} -> {target}")
    return out


def module_graph() -> dict[str, set[str]]:
    """Our module -> the modules of ours it imports."""
    graph: dict[str, set[str]] = {}
    for module in MODULES:
        edges = {_closest_module(target) for _, target in imports_of(module)}
        graph[module] = {m for m in edges if m is not None and m != module}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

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
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_every_package_is_found():
    for package in PACKAGES:
        assert package in MODULES, f"{package}/__init__.py missing"
    assert len(MODULES) > 40


def test_imports_point_one_way():
    violations = direction_violations()
    assert not violations, "imports against the direction:\n" + "\n".join(violations)


def test_no_import_circles_between_modules():
    found = cycles(module_graph())
    assert not found, "import circles: " + "; ".join(" <-> ".join(c) for c in found)


def test_the_checker_sees_lazy_string_and_relative_imports(tmp_path, monkeypatch):
    """The parser itself: a function-level import, a registry string and a relative import."""
    fake = tmp_path / "runtime"
    fake.mkdir()
    (fake / "__init__.py").write_text("")
    (fake / "a.py").write_text(
        "def f():\n    import partition_tools.solver\n"
        "TARGET = 'hil.compare:run_compare'\n"
        "from .b import g\n")
    (fake / "b.py").write_text("from . import a\ndef g():\n    pass\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    monkeypatch.setattr(sys.modules[__name__], "MODULES",
                        {"runtime": fake / "__init__.py", "runtime.a": fake / "a.py",
                         "runtime.b": fake / "b.py"})
    targets = [t for _, t in imports_of("runtime.a")]
    assert targets == ["partition_tools.solver", "hil.compare", "runtime.b"] or \
        sorted(targets) == sorted(["partition_tools.solver", "hil.compare", "runtime.b"])
    assert len(direction_violations()) == 2
    assert cycles(module_graph()) == [["runtime.a", "runtime.b"]]


def _loaded_after(statement: str) -> set[str]:
    code = (f"import sys\n{statement}\n"
            "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                         check=True)
    return set(out.stdout.split())


def test_the_runtime_loads_no_heavy_or_offline_package():
    runtime_modules = sorted(m for m in MODULES if _package(m) == "runtime" and not m.endswith("__main__"))
    loaded = _loaded_after("\n".join(f"import {m}" for m in runtime_modules))
    forbidden = set(HEAVY) | {"plant_emulator", "partition_tools", "hil"}
    assert not loaded & forbidden, sorted(loaded & forbidden)
