"""The import graph: protocol at the bottom; memory_server, policy_client and sim_bridge on it;
robot_bridge on protocol only; the study on top; and no part reaches into another part's private names."""

import ast
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# part -> the parts it may import (besides itself)
ALLOWED = {
    "protocol": set(),
    "memory_server": {"protocol"},
    "policy_client": {"protocol"},
    "sim_bridge": {"protocol"},
    "robot_bridge": {"protocol"},
    "study": {"protocol", "memory_server", "policy_client", "sim_bridge", "robot_bridge"},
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
    """The dotted skillmemo module a source file is (``skillmemo.protocol.client``)."""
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


@pytest.mark.parametrize("part", sorted(ALLOWED) + ["bench"])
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


@pytest.mark.parametrize("part", ["protocol", "memory_server"])
def test_the_core_imports_only_its_declared_dependencies(part):
    """protocol and memory_server (what ``EXTRAS=core`` installs) import only the standard library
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
