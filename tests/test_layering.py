"""Who may import whom (docs/architecture.md, "Packages and imports"), read from the source.

Every ``.py`` file of each package is parsed with `ast` and each of its imports (at module level,
inside functions and classes, relative ones resolved, and ``importlib.import_module`` /
``__import__`` of a literal name) is checked against `ALLOWED`. A second test builds the graph of
`pipeline`'s (and `training`'s) modules from the same imports and looks for a cycle.
"""
from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: our packages and the ones of ours each may import (`rigformat` need not exist yet)
ALLOWED: dict[str, frozenset[str]] = {
    "catalog": frozenset(),
    "rigformat": frozenset(),
    "drivers": frozenset({"rigformat"}),
    # the simulated devices implement the driver interfaces and speak their line protocols
    # (drivers.interfaces, drivers.protocol, drivers.errors), so `sim` imports `drivers`
    "sim": frozenset({"catalog", "drivers", "rigformat"}),
    "pipeline": frozenset({"catalog", "rigformat"}),
    "training": frozenset({"catalog", "sim", "pipeline", "rigformat"}),
    "station": frozenset({"catalog", "drivers", "sim", "pipeline", "rigformat"}),
}
#: (package, imported package): the only files of the package that may import it
ONLY_FROM: dict[tuple[str, str], frozenset[str]] = {
    ("station", "training"): frozenset({"station/cli/train_cmd.py"}),
}
#: names of ours that none of the packages may import (they may import everything)
NOT_IMPORTED = ("benchmarks", "tests")
OURS = frozenset(ALLOWED) | frozenset(NOT_IMPORTED)

#: imports (importer, imported) that closed a cycle among a package's modules before this test,
#: each to be taken out of here when its cycle is broken (the test fails once one closes none, so
#: that the list never outlives its cycles); none is left: no package's modules import each other
#: in a cycle
KNOWN_CYCLE_EDGES: dict[str, frozenset[tuple[str, str]]] = {
    "pipeline": frozenset(),
    "training": frozenset(),
}


@dataclass(frozen=True)
class Import:
    file: str       # relative to the root, with forward slashes
    line: int
    target: str     # the absolute dotted module named (for ``from m import n``: m.n when that is a module)
    source: str     # the statement as written
    type_only: bool  # under ``if TYPE_CHECKING:``


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve(node: ast.ImportFrom, module: str, is_package: bool, where: str) -> str:
    """The absolute module a ``from ... import`` names (relative ones resolved as Python does)."""
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    if node.level - 1 >= len(base):
        raise ValueError(f"{where}: relative import beyond the top-level package")
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imports_of(path: Path, root: Path = ROOT, modules: frozenset[str] | None = None) -> list[Import]:
    """Every import of the file at `path` (a module under `root`), wherever it stands in the file.
    ``from m import n`` names ``m.n`` when that is one of `modules` (or a file or folder under
    `root`), else ``m``."""
    rel = path.relative_to(root).as_posix()
    module = module_name(path, root)
    is_package = path.name == "__init__.py"
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines()
    tree = ast.parse(text, filename=rel)

    def source(node: ast.stmt | ast.expr) -> str:
        seg = lines[node.lineno - 1:(node.end_lineno or node.lineno)]
        return " ".join(" ".join(seg).split())

    def is_module(name: str) -> bool:
        if modules is not None:
            return name in modules
        p = root.joinpath(*name.split("."))
        return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()

    out: list[Import] = []

    def visit(node: ast.AST, type_only: bool) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.body:
                visit(child, True)
            for child in node.orelse:
                visit(child, type_only)
            return
        if isinstance(node, ast.Import):
            for a in node.names:
                out.append(Import(rel, node.lineno, a.name, source(node), type_only))
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(node, module, is_package, f"{rel}:{node.lineno}")
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.append(Import(rel, node.lineno, sub if a.name != "*" and is_module(sub) else base, source(node),
                                  type_only))
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if name in ("import_module", "__import__"):
                out.append(Import(rel, node.lineno, node.args[0].value, source(node), type_only))
        for child in ast.iter_child_nodes(node):
            visit(child, type_only)

    visit(tree, False)
    return out


def package_files(package: str, root: Path = ROOT) -> list[Path]:
    d = root / package
    if not d.is_dir():
        return []
    return sorted(p for p in d.rglob("*.py") if "__pycache__" not in p.parts)


def layering_violations(root: Path = ROOT) -> list[str]:
    """One line per import that breaks `ALLOWED` / `ONLY_FROM` / `NOT_IMPORTED`: file, line, rule, statement."""
    bad = []
    for package, allowed in ALLOWED.items():
        for path in package_files(package, root):
            for imp in imports_of(path, root):
                top = imp.target.split(".")[0]
                if top == package or top not in OURS:
                    continue
                only = ONLY_FROM.get((package, top))
                if top in allowed or (only is not None and imp.file in only):
                    continue
                why = (f"{package} imports {top} only from {', '.join(sorted(only))}" if only is not None else
                       f"{package} may import {', '.join(sorted(allowed)) or 'none of our packages'}")
                bad.append(f"{imp.file}:{imp.line}: {package} imports {top} ({why}): {imp.source}")
    return bad


def module_graph(package: str, root: Path = ROOT) -> tuple[dict[str, set[str]], dict[tuple[str, str], Import]]:
    """Modules of `package` -> the modules of it each imports when it runs (``if TYPE_CHECKING:``
    left out; a module's own parent packages are not edges), and one import statement per edge."""
    files = {module_name(p, root): p for p in package_files(package, root)}
    names = frozenset(files)
    graph: dict[str, set[str]] = {m: set() for m in files}
    where: dict[tuple[str, str], Import] = {}
    for m, p in files.items():
        for imp in imports_of(p, root, names):
            if imp.type_only:
                continue
            t = imp.target
            while t and t not in names and "." in t:  # `import pkg.mod.func`-like names: the module
                t = t.rsplit(".", 1)[0]
            if t in names and t != m:
                graph[m].add(t)
                where.setdefault((m, t), imp)
    return graph, where


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return sorted(out)


def describe_cycle(comp: list[str], graph: dict[str, set[str]], where: dict[tuple[str, str], Import]) -> str:
    """One closed path through the component, each step with the file, line and statement."""
    members = set(comp)
    start = comp[0]
    # breadth-first from start's successors back to start, inside the component
    prev: dict[str, str] = {}
    frontier = [start]
    while frontier and start not in prev:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & members):
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    path = [start]
    v = prev[start]
    while v != start:
        path.append(v)
        v = prev[v]
    path.append(start)
    path.reverse()
    steps = []
    for a, b in zip(path, path[1:]):
        imp = where[(a, b)]
        steps.append(f"{a} -> {b} ({imp.file}:{imp.line}: {imp.source})")
    return "; ".join(steps)


# ---- the rules ----------------------------------------------------------------------------

def test_packages_import_only_what_their_layer_allows():
    assert package_files("pipeline") and package_files("training"), "the packages were not found"
    bad = layering_violations()
    assert not bad, "imports across the packages' layers:\n" + "\n".join(bad)


def _reaches(graph: dict[str, set[str]], a: str, b: str) -> bool:
    seen, todo = {a}, [a]
    while todo:
        for w in graph[todo.pop()]:
            if w == b:
                return True
            if w not in seen:
                seen.add(w)
                todo.append(w)
    return False


@pytest.mark.parametrize("package", sorted(KNOWN_CYCLE_EDGES))
def test_no_import_cycle_among_a_packages_modules(package):
    graph, where = module_graph(package)
    assert len(graph) > 5, f"{package}'s modules were not found"
    known = KNOWN_CYCLE_EDGES[package]
    stale = [f"{a} -> {b}" for a, b in sorted(known) if b not in graph.get(a, ()) or not _reaches(graph, b, a)]
    assert not stale, f"closes no cycle any more: {', '.join(stale)}; take it out of KNOWN_CYCLE_EDGES[{package!r}]"
    rest = {m: {t for t in ts if (m, t) not in known} for m, ts in graph.items()}
    found = [describe_cycle(c, rest, where) for c in cycles(rest)]
    assert not found, f"import cycles among {package}'s modules:\n" + "\n".join(found)


# ---- the checker itself, on planted files ---------------------------------------------------

def _write(root: Path, rel: str, text: str) -> None:
    p = root / rel
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)


def test_the_checker_finds_absolute_relative_lazy_and_dynamic_imports(tmp_path):
    _write(tmp_path, "pipeline/__init__.py", "")
    _write(tmp_path, "pipeline/a/__init__.py", "from . import b\n")
    _write(tmp_path, "pipeline/a/b.py", "import numpy\nfrom catalog import x\n\n"
                                         "def f():\n    from sim.rig import rig_preset\n")
    _write(tmp_path, "pipeline/a/c.py", "from ... import station\nfrom ..a import b\n")
    _write(tmp_path, "pipeline/d.py", "import importlib\n\ndef g():\n    return importlib.import_module('training.train')\n")
    _write(tmp_path, "station/__init__.py", "")
    _write(tmp_path, "station/cli/train_cmd.py", "def train():\n    from training.train import run_training\n")
    _write(tmp_path, "station/jobs.py", "from training import dataset\n")
    _write(tmp_path, "sim/__init__.py", "")
    _write(tmp_path, "sim/x.py", "from tests.helpers import y\n")
    with pytest.raises(ValueError, match="beyond the top-level package"):
        layering_violations(tmp_path)
    _write(tmp_path, "pipeline/a/c.py", "from .. import d\nfrom ..d import g\n")
    _write(tmp_path, "pipeline/a/e.py", "from ..a import b\nfrom ...station import jobs\n")
    with pytest.raises(ValueError, match="pipeline/a/e.py:2: relative import beyond"):
        layering_violations(tmp_path)
    _write(tmp_path, "pipeline/a/e.py", "from . import b\n")
    _write(tmp_path, "catalog/__init__.py", "from .parts import *\nfrom rigformat import rig\n")
    _write(tmp_path, "catalog/parts.py", "")
    bad = layering_violations(tmp_path)
    assert len(bad) == 5, bad
    text = "\n".join(bad)
    assert "pipeline/a/b.py:5: pipeline imports sim" in text and "from sim.rig import rig_preset" in text
    assert "pipeline/d.py:4: pipeline imports training" in text
    assert "station/jobs.py:1: station imports training (station imports training only from " \
           "station/cli/train_cmd.py)" in text
    assert "sim/x.py:1: sim imports tests" in text
    assert "catalog/__init__.py:2: catalog imports rigformat (catalog may import none of our packages)" in text
    # relative imports resolve to the package's own modules
    got = {(i.file, i.target) for p in package_files("pipeline", tmp_path) for i in imports_of(p, tmp_path)}
    assert {("pipeline/a/__init__.py", "pipeline.a.b"), ("pipeline/a/c.py", "pipeline.d"),
            ("pipeline/a/e.py", "pipeline.a.b")} <= got


def test_the_cycle_search_follows_lazy_imports_and_ignores_type_only_ones(tmp_path):
    _write(tmp_path, "pipeline/__init__.py", "")
    _write(tmp_path, "pipeline/k/__init__.py", "from pipeline.k import a\n")  # a package importing its module
    _write(tmp_path, "pipeline/k/a.py", "from pipeline.k import b\n")
    _write(tmp_path, "pipeline/k/b.py", "def f():\n    from pipeline.k.c import g\n")
    _write(tmp_path, "pipeline/k/c.py", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                         "    from pipeline.k import b\n\ndef g():\n    import pipeline.k.a\n")
    _write(tmp_path, "pipeline/m.py", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pipeline import n\n")
    _write(tmp_path, "pipeline/n.py", "import pipeline.m\n")
    graph, where = module_graph("pipeline", tmp_path)
    assert cycles(graph) == [["pipeline.k.a", "pipeline.k.b", "pipeline.k.c"]]
    d = describe_cycle(["pipeline.k.a", "pipeline.k.b", "pipeline.k.c"], graph, where)
    assert d.startswith("pipeline.k.a -> pipeline.k.b (pipeline/k/a.py:1: from pipeline.k import b)")
    assert "pipeline.k.b -> pipeline.k.c (pipeline/k/b.py:2: from pipeline.k.c import g)" in d
    assert d.endswith("pipeline.k.c -> pipeline.k.a (pipeline/k/c.py:6: import pipeline.k.a)")
