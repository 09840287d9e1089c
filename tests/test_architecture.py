"""Specifications of the package's shape: no import cycles, no oversized files, a lazy API.

The import graph is built from the source with ``ast`` (nothing is imported), twice: from the
imports a module runs when it is loaded (module level, ``if TYPE_CHECKING`` blocks left out),
and from every import including those inside functions (run on first call). A cycle in the
first graph breaks at import time; a cycle in the second is a layering error waiting to become
one, so both fail.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "gtkit"

MAX_LINES = 800
# Files allowed over MAX_LINES, each with the reason it is still one file. The restructuring of
# issue 12 splits these next; an entry is removed when its file is split.
OVERSIZED = {
    "gtkit/fbg/processing.py": "the FBG chain (read, check, reference, mode correction, features)",
}


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def _resolve(importer: str, is_pkg: bool, node: ast.ImportFrom) -> list[str]:
    """Absolute gtkit modules an ``ImportFrom`` names (a name may itself be a submodule)."""
    if node.level:
        base = importer.split(".") if is_pkg else importer.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    out = []
    for alias in node.names:
        sub = f"{target}.{alias.name}"
        out.append(sub if sub in MODULES else target)
    return out


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _imports(nodes: list[ast.stmt], importer: str, is_pkg: bool, functions: bool) -> set[str]:
    """gtkit modules imported by ``nodes`` (recursing into blocks; into defs if ``functions``)."""
    deps: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.If) and _is_type_checking(node):
            deps |= _imports(node.orelse, importer, is_pkg, functions)
            continue
        if isinstance(node, ast.Import):
            deps.update(a.name for a in node.names if a.name.startswith("gtkit"))
        elif isinstance(node, ast.ImportFrom):
            deps.update(m for m in _resolve(importer, is_pkg, node) if m.startswith("gtkit"))
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and not functions:
            continue
        for field in ("body", "orelse", "finalbody", "handlers"):
            sub = getattr(node, field, None)
            if isinstance(sub, list) and sub and isinstance(sub[0], ast.AST):
                deps |= _imports(sub, importer, is_pkg, functions)  # classes, try, if, defs
    return deps


def import_graph(*, functions: bool) -> dict[str, set[str]]:
    """``module -> gtkit modules it imports``: module level only, or including functions."""
    graph: dict[str, set[str]] = {}
    for name, path in MODULES.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        deps = _imports(tree.body, name, path.name == "__init__.py", functions)
        # Importing a.b.c runs a/__init__ and a/b/__init__ first: those edges are real too.
        for d in list(deps):
            parts = d.split(".")
            deps.update(".".join(parts[:k]) for k in range(1, len(parts)))
        graph[name] = {d for d in deps if d in MODULES and d != name}
    return graph


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component of more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                strong(w)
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
                out.append(sorted(comp))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(graph):
        if v not in index:
            strong(v)
    return sorted(out)


def test_cycle_finder_finds_a_planted_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert find_cycles(graph) == [["a", "b", "c"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_sees_relative_and_function_level_imports():
    mod = import_graph(functions=False)
    full = import_graph(functions=True)
    # gtkit.workflow imports the stages inside its stage functions, gtkit.config at the top
    assert "gtkit.config" in mod["gtkit.workflow"]
    assert "gtkit.extraction.pipeline" not in mod["gtkit.workflow"]
    assert "gtkit.extraction.pipeline" in full["gtkit.workflow"]


def test_no_import_cycle_at_module_level():
    assert find_cycles(import_graph(functions=False)) == []


def test_no_import_cycle_counting_function_level_imports():
    assert find_cycles(import_graph(functions=True)) == []


def test_formats_depend_on_no_stage():
    """formats/ is the bottom layer: any stage may read a file without importing another."""
    graph = import_graph(functions=True)
    allowed = {"gtkit", "gtkit.errors", "gtkit.io", "gtkit.config", "gtkit._gtkit"}
    for name, deps in graph.items():
        if name.startswith("gtkit.formats"):
            bad = {d for d in deps if not d.startswith("gtkit.formats") and d not in allowed}
            assert not bad, (name, bad)


def test_no_python_file_is_oversized_without_a_reason():
    too_big = {}
    for path in MODULES.values():
        n = len(path.read_text(encoding="utf-8").splitlines())
        rel = path.relative_to(ROOT).as_posix()
        if n > MAX_LINES and rel not in OVERSIZED:
            too_big[rel] = n
    assert not too_big, f"over {MAX_LINES} lines, split them or list them with a reason: {too_big}"
    # an allow-list entry whose file shrank is stale
    stale = [
        f
        for f in OVERSIZED
        if not (ROOT / f).is_file()
        or len((ROOT / f).read_text(encoding="utf-8").splitlines()) <= MAX_LINES
    ]
    assert not stale, f"remove from OVERSIZED (now split or small): {stale}"


@pytest.mark.parametrize(
    "name", ["calibrate", "extract", "build_dataset", "train", "evaluate", "run", "simulate"]
)
def test_the_stage_verbs_are_functions_in_a_fresh_interpreter(name):
    code = f"import gtkit, inspect; f = gtkit.{name}; print(inspect.isfunction(f), f.__module__)"
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    assert out[0] == "True", out


def test_importing_gtkit_and_the_cli_parser_loads_no_stage():
    """``gtkit --help`` builds the parser only: no numpy, no stage module, no Rust core."""
    code = (
        "import sys, gtkit.cli; gtkit.cli.build_parser(); "
        "print(sorted(m for m in sys.modules if m.startswith(('gtkit.', 'numpy', 'torch'))))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    loaded = eval(out)  # a printed list of str
    assert all(m.startswith("gtkit.cli") for m in loaded), loaded
