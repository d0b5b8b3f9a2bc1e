"""The package imports, read from the source (AST, function bodies included): no cycle, no arrow pointing up
(``hoi`` → ``render``/``train``, ``render`` → ``train``), and a function-level import only for a heavy
optional dependency, with a comment saying why.

The checker is tested first on small packages written here, with a cycle hidden in a function body.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("hoi", "render", "train")  # the order of the arrows: each may import only those before it
# Imported inside functions on purpose: seconds to import, or needed by one optional path only.
HEAVY = {
    "mitsuba", "drjit", "ray", "mediapipe", "pyrender", "OpenGL", "webdataset", "tensorboardX", "matplotlib",
    "sklearn", "selenium", "smplx", "anny", "fast_simplification", "render.raster",
}  # fmt: skip
# Worker processes import their numerical libraries after setting the thread limits.
LAZY_FILES = {"hoi/jobs/processes.py"}


def _modules(root: Path, packages) -> dict[str, Path]:
    mods = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


def _imports(tree: ast.AST, module: str, is_package: bool) -> Iterator[tuple[ast.stmt, list[str], bool]]:
    """(statement, candidate module names, inside a function) for every import in the tree."""

    def walk(node: ast.AST, in_function: bool):
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                yield child, [a.name for a in child.names], in_function
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = module.split(".")[: None if is_package else -1]
                    base = base[: len(base) - (child.level - 1)]
                    name = ".".join([*base, *([child.module] if child.module else [])])
                else:
                    name = child.module or ""
                yield child, [name] + [f"{name}.{a.name}" for a in child.names], in_function
            yield from walk(child, inner)

    yield from walk(tree, False)


def _commented(lines: list[str], node: ast.stmt) -> bool:
    """A comment on the import's lines or the line above, or above the group of imports it belongs to."""
    if any("#" in line for line in lines[node.lineno - 2 : node.end_lineno]):
        return True
    k = node.lineno - 2
    while (k >= 0 and lines[k].strip().startswith(("from ", "import ", ")"))) or (
        k >= 0 and lines[k].startswith(" " * (node.col_offset + 4))
    ):
        k -= 1
    return k >= 0 and lines[k].strip().startswith("#")


def import_graph(root: Path, packages=PACKAGES) -> tuple[dict[str, set[str]], list[str]]:
    """({module: modules it imports, anywhere in it}, problems with function-level imports)."""
    mods = _modules(root, packages)
    graph: dict[str, set[str]] = {m: set() for m in mods}
    problems = []
    for module, path in mods.items():
        text = path.read_text()
        lines = text.splitlines()
        for node, names, lazy in _imports(ast.parse(text), module, path.name == "__init__.py"):
            targets = {n for n in names if n in mods and n != module}
            graph[module] |= targets
            if not lazy:
                continue
            where = f"{path.relative_to(root)}:{node.lineno}"
            rel = str(path.relative_to(root))
            heavy = any(n == h or n.startswith(h + ".") for n in names for h in HEAVY)
            if not heavy and rel not in LAZY_FILES:
                problems.append(f"{where}: {names[0]} imported inside a function (import it at the top)")
            elif not _commented(lines, node):
                problems.append(f"{where}: lazy import of {names[0]} without a comment saying why")
    return graph, problems


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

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
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def upward(graph: dict[str, set[str]], packages=PACKAGES) -> list[str]:
    rank = {p: i for i, p in enumerate(packages)}
    return sorted(
        f"{a} -> {b}" for a, bs in graph.items() for b in bs if rank[b.split(".")[0]] > rank[a.split(".")[0]]
    )


def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_checker_finds_a_cycle_hidden_in_a_function_and_an_upward_arrow(tmp_path):
    _write(
        tmp_path,
        {
            "low/__init__.py": "",
            "low/a.py": "from low import b\n",
            "low/b.py": "def f():\n    from low.c import g  # dodges the cycle\n    return g\n",
            "low/c.py": "import low.a\n\ndef g():\n    from high.x import y\n",
            "high/__init__.py": "",
            "low/d.py": "from . import a\n",
            "high/x.py": "y = 1\n",
        },
    )
    graph, problems = import_graph(tmp_path, ("low", "high"))
    assert graph["low.b"] == {"low.c"} and graph["low.d"] == {"low", "low.a"}
    assert cycles(graph) == [["low.a", "low.b", "low.c"]]
    assert upward(graph, ("low", "high")) == ["low.c -> high.x"]
    assert len(problems) == 2 and all("imported inside a function" in p for p in problems)


def test_the_checker_passes_a_clean_tree_and_a_commented_heavy_import(tmp_path):
    _write(
        tmp_path,
        {
            "low/__init__.py": "",
            "low/a.py": "def f():\n    import ray  # heavy\n",
            "low/b.py": "from low.a import f\n\n\ndef g():\n    import mitsuba\n",
        },
    )
    graph, problems = import_graph(tmp_path, ("low",))
    assert cycles(graph) == [] and upward(graph, ("low",)) == []
    assert problems == ["low/b.py:5: lazy import of mitsuba without a comment saying why"]


@pytest.fixture(scope="module")
def suite_graph():
    return import_graph(ROOT)


def test_the_packages_have_no_import_cycle(suite_graph):
    graph, _ = suite_graph
    assert len(graph) > 60  # every module of the three packages was read
    assert cycles(graph) == []


def test_arrows_point_down_only(suite_graph):
    graph, _ = suite_graph
    assert upward(graph) == []


def test_function_level_imports_are_heavy_optional_dependencies_with_a_reason(suite_graph):
    _, problems = suite_graph
    assert problems == []
