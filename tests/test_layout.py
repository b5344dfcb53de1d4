"""The layout the project keeps: imports point one way (train → models → pitorch) with no circle, no module imports
another module's private name, and no source file is longer than 400 lines."""

import ast
from pathlib import Path

from conftest import ROOT

PACKAGES = ("pitorch", "models", "train", "benchmarks")
INSTALLED_AS = {"models": "pitorch.models", "train": "pitorch.train"}   # package-dir in pyproject.toml
MAX_LINES = 400


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            name = ".".join((INSTALLED_AS.get(parts[0], parts[0]), *parts[1:]))
            out[name.removesuffix(".__init__")] = f
    return out


def _imports(name: str, path: Path, modules: dict) -> list[tuple[str, str]]:
    """(module imported, name imported) for every import of ``path``, module-level or inside functions."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for alias in node.names:
                sub = f"{mod}.{alias.name}"
                out.append((sub, "") if sub in modules else (mod, alias.name))
        elif isinstance(node, ast.Import):
            out.extend((alias.name, "") for alias in node.names)
    return out


def test_imports_point_one_way_without_a_circle():
    modules = _modules()
    graph = {name: {m for m, _ in _imports(name, path, modules) if m in modules and m != name}
             for name, path in modules.items()}
    rank = {"pitorch": 0, "pitorch.models": 1, "pitorch.train": 2, "benchmarks": 3}

    def layer(module):
        return rank[next(p for p in sorted(rank, key=len, reverse=True) if f"{module}.".startswith(f"{p}."))]

    assert sum(layer(m) == 1 for m in modules) > 10 and sum(layer(m) == 2 for m in modules) > 10
    assert any(layer(a) == 2 and layer(b) == 1 for a, deps in graph.items() for b in deps)   # the edges are seen
    upward = [(a, b) for a, deps in graph.items() for b in deps if layer(b) > layer(a)]
    assert not upward, f"imports against the layering train -> models -> pitorch: {upward}"
    state: dict[str, int] = {}

    def visit(v, path):
        state[v] = 1
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                raise AssertionError(f"import circle: {' -> '.join(path[path.index(w):] + [w])}")
            if w not in state:
                visit(w, path + [w])
        state[v] = 2

    for v in sorted(graph):
        if v not in state:
            visit(v, [v])


def test_no_private_name_is_imported_from_another_module():
    modules = _modules()
    private = [(name, mod, what) for name, path in modules.items() for mod, what in _imports(name, path, modules)
               if what.startswith("_") and not what.startswith("__") and mod.split(".")[0] in PACKAGES]
    assert not private, f"private names imported across modules: {private}"


def test_no_source_file_is_longer_than_400_lines():
    files = [f for pkg in (*PACKAGES, "tests") for f in (ROOT / pkg).rglob("*.py")]
    long = {str(f.relative_to(ROOT)): n for f in files if (n := len(f.read_text().splitlines())) > MAX_LINES}
    assert not long, f"files over {MAX_LINES} lines: {long}"
