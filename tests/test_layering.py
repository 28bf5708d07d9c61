"""The import graph: protocol at the bottom; memory_server, policy_client and sim_bridge on it;
robot_bridge on protocol only; the study on top; and no part reaches into another part's private names."""

import ast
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
