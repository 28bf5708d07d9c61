"""Which test modules the core-only pass of ``.ci/run`` runs (``pytest --only-extras-aware``, in a
venv without torch, pybullet and the other extras): those that can behave differently there.

A module can if it imports or skips on (``importorskip``) a module the venv lacks or a part that
needs an extra (policy_client, sim_bridge, robot_bridge, study), directly or through a test
helper, or names such a part's console script or module (``skillmemo-sim``, ``-m
skillmemo.study.fleet``).  The other modules import only the standard library, what the venv has
and ``skillmemo.protocol`` / ``skillmemo.client`` / ``skillmemo.memory_server``, whose code has no branch on the extras
and imports only the core's declared dependencies (``test_layering``): they run the same code on
the same packages as in the full venv's pass, which ran them, so that pass deselects them.

    extras_aware(Path("tests/study/test_cli.py"))         # True: the study's CLI without torch
    extras_aware(Path("tests/memory_server/test_store.py"))  # False
"""

from __future__ import annotations

import ast
import importlib.util
import re
import sys
from functools import lru_cache
from pathlib import Path

TESTS = Path(__file__).resolve().parent
CORE_PARTS = {"protocol", "client", "memory_server"}  # the parts the core venv has whole
# console scripts and modules of the parts that need an extra, as a test may start them
EXTRAS_NAMED = re.compile(r"skillmemo[-.](sim|study|robot|policy|lerobot|policy_client|sim_bridge|robot_bridge)\b")


def _helper(name: str) -> "Path | None":
    """A test helper module (``tests/float_tol.py``, ``tests/policy_client/policy_synth.py``) by name."""
    found = [f for f in (TESTS / f"{name}.py", *TESTS.glob(f"*/{name}.py")) if f.is_file()]
    return found[0] if found else None


@lru_cache(maxsize=None)
def extras_aware(path: Path) -> bool:
    """Whether a test module (or helper) can behave differently in a venv without the extras."""
    text = path.read_text()
    if EXTRAS_NAMED.search(text):
        return True
    for node in ast.walk(ast.parse(text, str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "importorskip":
            arg = node.args[0] if node.args else None
            if not (isinstance(arg, ast.Constant) and isinstance(arg.value, str)):
                return True  # skips on something this check cannot name
            names = [arg.value]
        else:
            continue
        for name in names:
            top = name.split(".")[0]
            if top == "skillmemo":
                if name.split(".")[1:2] and name.split(".")[1] not in CORE_PARTS:
                    return True
            elif top in sys.stdlib_module_names or top == "__future__":
                continue
            elif (helper := _helper(top)) is not None:
                if extras_aware(helper):
                    return True
            elif importlib.util.find_spec(top) is None:  # an extra, missing here
                return True
    return False
