"""Load a bench/chaos module by path (bench/ is not a package)."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CHAOS = ROOT / "bench" / "chaos"
if str(CHAOS) not in sys.path:
    sys.path.insert(0, str(CHAOS))  # the drills import their shared _report module as a sibling, as when run as scripts


def load(name: str):
    mod_name = f"skillmemo_chaos_{name}"
    if mod_name in sys.modules:
        return sys.modules[mod_name]
    spec = importlib.util.spec_from_file_location(mod_name, CHAOS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = mod  # dataclasses look their module up by name
    spec.loader.exec_module(mod)
    return mod
