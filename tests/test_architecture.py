"""The shape of the package: layers that import only downward, no import circles (function-level
imports counted), few function-level imports of the package's own modules, and modules and
functions of a readable size. ``docs/architecture.md`` states the rule this test enforces.

Run as a script (``python tests/test_architecture.py``) it prints the counts.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("ocbounce", "formulations")

# The floors, bottom up: a module may import its own floor (without a circle) or a lower one.
LAYERS: dict[str, int] = {
    "ocbounce.errors": 0, "ocbounce.exitcodes": 0, "ocbounce._validate": 0,
    "ocbounce._tables": 0, "ocbounce.progress": 0, "ocbounce.outputs": 0,
    "ocbounce._version": 0, "ocbounce.registry": 0,
    "ocbounce.statement": 1,
    "formulations": 2,
    "ocbounce.numerics": 3,
    "ocbounce.results": 4,
    "ocbounce.backends": 5,
    "ocbounce.simulation": 6,
    "ocbounce.studies": 7,
    "ocbounce.cli": 8,
    "ocbounce.__main__": 9,
    "ocbounce": 10,
}
MAX_MODULE_LINES = 1000
MAX_FUNCTION_LINES = 100
MAX_FUNCTION_LEVEL_IMPORTS = 15


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


def floor(module: str) -> int:
    """The floor of a module: that of the longest layer name it starts with."""
    best = max((k for k in LAYERS if module == k or module.startswith(k + ".")), key=len)
    return LAYERS[best]


def _targets(module: str, path: Path, node: ast.AST, mods: dict[str, Path]) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name in mods]
    assert isinstance(node, ast.ImportFrom)
    if node.level:
        pkg = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
        pkg = pkg[: len(pkg) - (node.level - 1)]
        base = ".".join(pkg + ([node.module] if node.module else []))
    else:
        base = node.module or ""
    out = []
    for alias in node.names:
        if f"{base}.{alias.name}" in mods:
            out.append(f"{base}.{alias.name}")
        elif base in mods:
            out.append(base)
    return out


def import_graph() -> tuple[dict[str, set[str]], list[str]]:
    """Every import between the package's modules (module level, inside functions and under
    ``TYPE_CHECKING`` alike), and the function-level ones as ``module:line -> target``."""
    mods = _modules()
    edges: dict[str, set[str]] = defaultdict(set)
    inner: list[str] = []
    for module, path in mods.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        in_function = {id(n) for f in ast.walk(tree)
                       if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                       for n in ast.walk(f) if isinstance(n, (ast.Import, ast.ImportFrom))}
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for target in _targets(module, path, node, mods):
                    if target != module:
                        edges[module].add(target)
                        if id(node) in in_function:
                            inner.append(f"{module}:{node.lineno} -> {target}")
    return edges, inner


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in list(edges):
        if v not in index:
            visit(v)
    return found


def upward(edges: dict[str, set[str]]) -> list[str]:
    return sorted(f"{m} -> {t}" for m, ts in edges.items() for t in ts if floor(t) > floor(m))


def sizes() -> tuple[list[str], list[str]]:
    """Modules over :data:`MAX_MODULE_LINES` and functions over :data:`MAX_FUNCTION_LINES`."""
    big, long_ = [], []
    for module, path in _modules().items():
        src = path.read_text(encoding="utf-8")
        if src.count("\n") > MAX_MODULE_LINES:
            big.append(f"{module} ({src.count(chr(10))} lines)")
        for node in ast.walk(ast.parse(src)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long_.append(f"{module}:{node.lineno} {node.name} ({n} lines)")
    return big, long_


def test_no_import_circles() -> None:
    edges, _ = import_graph()
    assert circles(edges) == []


def test_imports_only_go_down_the_floors() -> None:
    edges, _ = import_graph()
    assert upward(edges) == []


def test_few_function_level_imports_of_own_modules() -> None:
    _, inner = import_graph()
    assert len(inner) <= MAX_FUNCTION_LEVEL_IMPORTS, "\n".join(inner)


def test_backends_never_import_each_other() -> None:
    edges, _ = import_graph()
    bad = [f"{m} -> {t}" for m, ts in edges.items() for t in ts
           if m.startswith("ocbounce.backends.") and t.startswith("ocbounce.backends.")
           and m.split(".")[2] != t.split(".")[2] and t != "ocbounce.backends.base"]
    assert bad == []


def test_modules_and_functions_of_a_readable_size() -> None:
    big, long_ = sizes()
    assert big == [] and long_ == [], "\n".join(big + long_)


def test_the_floors_cover_every_module() -> None:
    for module in _modules():
        floor(module)  # raises ValueError (max of nothing) for a module outside every floor


if __name__ == "__main__":
    g, inner_imports = import_graph()
    big_modules, long_functions = sizes()
    print(f"modules: {len(_modules())}")
    print(f"import circles (function-level imports counted): {len(circles(g))}")
    for c in circles(g):
        print("   ", " <-> ".join(c))
    print(f"imports up the floors: {len(upward(g))}")
    for u in upward(g):
        print("   ", u)
    print(f"function-level imports of own modules: {len(inner_imports)}")
    for i in inner_imports:
        print("   ", i)
    print(f"modules over {MAX_MODULE_LINES} lines: {len(big_modules)}")
    for b in big_modules:
        print("   ", b)
    print(f"functions over {MAX_FUNCTION_LINES} lines: {len(long_functions)}")
    for f in long_functions:
        print("   ", f)
