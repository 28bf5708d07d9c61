"""The import graph: protocol (the contracts) at the bottom; the client (MemoryClient, ShardedMemory,
the transport, the Zenoh session flags, open_memory) on it; memory_server and policy_client on both;
sim_bridge on protocol; robot_bridge on protocol and the client's session; the study on top; no
part reaches into another part's private names; and no module-level import circle, between parts
or between the modules of one part."""

import ast
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# part -> the parts it may import (besides itself)
ALLOWED = {
    "protocol": set(),
    "client": {"protocol"},  # open_memory's local mode: the skillmemo.memory entry point, not an import
    "memory_server": {"protocol", "client"},  # skillmemo-mem and MemdProcess are clients of memd
    "policy_client": {"protocol", "client"},
    "sim_bridge": {"protocol"},
    "robot_bridge": {"protocol", "client"},  # the Zenoh session of its perception (client.session)
    "study": {"protocol", "client", "memory_server", "policy_client", "sim_bridge", "robot_bridge"},
}


def imports(part):
    """(file, line, imported part, imported module, names) of every absolute skillmemo import in a part."""
    for f in sorted((ROOT / part).rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module.startswith("skillmemo."):
                yield f, node.lineno, node.module.split(".")[1], node.module, [a.name for a in node.names]
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("skillmemo."):
                        yield f, node.lineno, a.name.split(".")[1], a.name, []


@pytest.mark.parametrize("part", sorted(ALLOWED))
def test_imports_only_go_down(part):
    bad = [f"{f.relative_to(ROOT)}:{ln} imports {mod}" for f, ln, dep, mod, _ in imports(part)
           if dep != part and dep not in ALLOWED[part]]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("part", sorted(ALLOWED))
def test_no_private_names_across_parts(part):
    bad = [f"{f.relative_to(ROOT)}:{ln} imports {mod}:{n}" for f, ln, dep, mod, names in imports(part)
           for n in names if dep != part and (n.startswith("_") or any(s.startswith("_") for s in mod.split(".")[2:]))]
    assert not bad, "\n".join(bad)


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _module_of(f: Path) -> str:
    """The dotted skillmemo module a source file is (``skillmemo.client.client``)."""
    rel = f.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(["skillmemo", *parts])


def private_uses(part):
    """(file, line, what) of every use of another skillmemo module's private name in a part:
    ``from .m import _x`` / ``from skillmemo.p.m import _x`` (relative imports too, so modules of
    one part are covered), and ``x._name`` where ``x`` is a name imported from another module
    (``from . import client; client._arr``, ``import skillmemo.protocol.wire as w; w._encoder``)."""
    for f in sorted((ROOT / part).rglob("*.py")):
        here = _module_of(f)
        package = here if f.name == "__init__.py" else here.rsplit(".", 1)[0]
        tree = ast.parse(f.read_text(), str(f))
        imported: dict[str, str] = {}  # local name -> the module it came from (or is)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                if not mod.startswith("skillmemo"):
                    continue
                for a in node.names:
                    if _private(a.name) and mod != here:
                        yield f, node.lineno, f"imports {mod}:{a.name}"
                    imported[a.asname or a.name] = f"{mod}.{a.name}"
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("skillmemo."):
                        imported[a.asname or a.name.split(".")[0]] = a.name
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _private(node.attr) and isinstance(node.value, ast.Name) \
                    and node.value.id in imported and imported[node.value.id] != here:
                yield f, node.lineno, f"uses {node.value.id}.{node.attr} ({imported[node.value.id]})"


# Cross-module private uses that are allowed (none: issue 20's point 4 made the studies' shared
# helpers public in study/common.py).
KNOWN: dict[str, set[str]] = {}


@pytest.mark.parametrize("part", sorted(ALLOWED) + ["bench", "tools"])
def test_no_private_attributes_across_modules(part):
    bad = []
    for f, ln, what in private_uses(part):
        rel = str(f.relative_to(ROOT))
        name = what.split()[1]
        if name not in KNOWN.get(rel, ()):
            bad.append(f"{rel}:{ln} {what}")
    assert not bad, "\n".join(bad)


def test_the_private_use_check_catches_what_it_should(tmp_path):
    """The checker itself, on a made-up part: each form is found, public names and a module's
    own private names are not."""
    pkg = tmp_path / "fake"
    pkg.mkdir()
    (pkg / "a.py").write_text("_x = 1\ndef _f(): pass\nprint(_x, _f)\n")
    (pkg / "b.py").write_text("from . import a\nfrom .a import _f\nimport skillmemo.fake.a as aa\n"
                              "a._x\naa._f()\na.__name__\na.public\n")
    globals()["ROOT"], old = tmp_path, ROOT
    try:
        found = sorted(what for _, _, what in private_uses("fake"))
    finally:
        globals()["ROOT"] = old
    assert found == ["imports skillmemo.fake.a:_f", "uses a._x (skillmemo.fake.a)", "uses aa._f (skillmemo.fake.a)"]


def _dist_name(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _guarded(tree: ast.AST) -> set[int]:
    """Line numbers of imports inside a ``try`` that handles ImportError (an optional import)."""
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try) and any(h.type is not None and re.search(r"\b(ImportError|ModuleNotFoundError)\b",
                                                                               ast.unparse(h.type)) for h in node.handlers):
            lines |= {n.lineno for stmt in node.body for n in ast.walk(stmt) if isinstance(n, (ast.Import, ast.ImportFrom))}
    return lines


@pytest.mark.parametrize("part", ["protocol", "client", "memory_server"])
def test_the_core_imports_only_its_declared_dependencies(part):
    """protocol, the client and memory_server (what ``EXTRAS=core`` installs) import only the standard library
    and the project's own dependencies (no extra), but for optional imports guarded by
    ``except ImportError``: so the core-only venv runs their code as the full one does, and the
    core-only pass of .ci/run need not run their tests again (tests/core_selection.py)."""
    import importlib.metadata as md

    core = {_dist_name(re.match(r"[A-Za-z0-9._-]+", r).group(0)) for r in md.requires("skillmemo") or [] if "extra ==" not in r}
    provided = md.packages_distributions()  # import name -> distributions
    bad = []
    for f in sorted((ROOT / part).rglob("*.py")):
        tree = ast.parse(f.read_text(), str(f))
        optional = _guarded(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top in sys.stdlib_module_names or top in ("__future__", "skillmemo") or node.lineno in optional:
                    continue
                dists = {_dist_name(d) for d in provided.get(top, [])}
                if not dists & core:
                    bad.append(f"{f.relative_to(ROOT)}:{node.lineno} imports {top} (distribution {sorted(dists) or '?'}), "
                               f"not a core dependency {sorted(core)}")
    assert not bad, "\n".join(bad)


PARTS = sorted(ALLOWED)


def _import_nodes(tree: ast.Module, deferred: bool):
    """The import statements of a module: those it runs when it is imported (at module level,
    inside ``if``, ``try`` and ``with`` too) and, with ``deferred``, those inside functions and
    classes as well; never those under ``if TYPE_CHECKING``."""
    todo = list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If):
            if "TYPE_CHECKING" not in ast.unparse(node.test):
                todo += node.body
            todo += node.orelse
        elif isinstance(node, (ast.Try, getattr(ast, "TryStar", ast.Try))):
            todo += node.body + node.orelse + node.finalbody + [s for h in node.handlers for s in h.body]
        elif isinstance(node, (ast.With, ast.For, ast.While)):
            todo += node.body + getattr(node, "orelse", [])
        elif deferred and isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            todo += node.body


def module_graph(parts=None, *, deferred: bool = True) -> dict[str, set[str]]:
    """skillmemo module -> the skillmemo modules it imports (relative imports resolved; ``from pkg
    import sub`` is an edge to the submodule ``pkg.sub``); ``deferred=False``: only those it
    imports at import time."""
    files = {_module_of(f): f for part in (parts or PARTS) for f in sorted((ROOT / part).rglob("*.py"))}
    graph: dict[str, set[str]] = {m: set() for m in files}
    for here, f in files.items():
        package = here if f.name == "__init__.py" else here.rsplit(".", 1)[0]
        for node in _import_nodes(ast.parse(f.read_text(), str(f)), deferred):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in files else mod for a in node.names]
            graph[here] |= {t for t in targets if t in files and t != here}
    return graph


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out = []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def test_no_import_circle_between_modules():
    """No import circle anywhere in the parts, within a part or across parts: none at module level
    (which Python would fail on, or half-initialise a module), and none through an import deferred
    into a function either, which only hides the circle from Python, not from a reader (study's
    common -> fewshot -> prechecks -> common was one)."""
    circles = import_circles(module_graph())
    assert not circles, "import circles:\n" + "\n".join(" <-> ".join(c) for c in circles)


def test_the_circle_check_catches_what_it_should(tmp_path):
    """The checker itself, on a made-up part: a circle through relative, absolute and
    ``from pkg import sub`` imports is found, one through an import inside a function too; imports
    under TYPE_CHECKING are not edges."""
    pkg = tmp_path / "fake"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .b import f\n")
    (pkg / "b.py").write_text("from skillmemo.fake.sub import c\ndef f():\n    from . import d\n")
    (pkg / "sub" / "c.py").write_text("try:\n    from .. import a\nexcept ImportError:\n    pass\n")
    (pkg / "d.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from . import b\n")
    globals()["ROOT"], old = tmp_path, ROOT
    try:
        graph, at_import = module_graph(["fake"]), module_graph(["fake"], deferred=False)
    finally:
        globals()["ROOT"] = old
    assert graph["skillmemo.fake.d"] == set() and graph["skillmemo.fake.b"] == {"skillmemo.fake.sub.c", "skillmemo.fake.d"}
    assert at_import["skillmemo.fake.b"] == {"skillmemo.fake.sub.c"}
    assert import_circles(at_import) == [["skillmemo.fake.a", "skillmemo.fake.b", "skillmemo.fake.sub.c"]]
    (pkg / "d.py").write_text("def g():\n    from .a import f\n")  # a circle only through deferred imports
    (pkg / "sub" / "c.py").write_text("")
    globals()["ROOT"] = tmp_path
    try:
        graph, at_import = module_graph(["fake"]), module_graph(["fake"], deferred=False)
    finally:
        globals()["ROOT"] = old
    assert import_circles(at_import) == [] and import_circles(graph) == [["skillmemo.fake.a", "skillmemo.fake.b", "skillmemo.fake.d"]]


def test_protocol_holds_contracts_not_clients():
    """protocol is data and its validation and encoding: it opens no Zenoh session (the clients
    and the session flags are the client part's) and defines no Memory implementation."""
    bad = []
    for f in sorted((ROOT / "protocol").rglob("*.py")):
        tree = ast.parse(f.read_text(), str(f))
        for node in ast.walk(tree):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else []
            bad += [f"{f.relative_to(ROOT)}:{node.lineno} imports {n}" for n in names if n.split(".")[0] == "zenoh"]
            if isinstance(node, ast.ClassDef) and node.name != "Memory" and any(
                    isinstance(b, ast.Name) and b.id == "Memory" for b in node.bases):
                bad.append(f"{f.relative_to(ROOT)}:{node.lineno} defines {node.name}, a Memory implementation")
    assert not bad, "\n".join(bad)
