"""The core-only pass's selection (``--only-extras-aware``, tests/core_selection.py): a test module runs
there if it can behave differently without the extras, and only then."""

from pathlib import Path

import pytest

from core_selection import extras_aware

CASES = {
    "a missing module": ("import not_an_installed_module_xyz\n", True),
    "a missing module, inside a test": ("def test_x():\n    from not_an_installed_module_xyz import f\n", True),
    "a skip on a missing module": ("import pytest\npytest.importorskip('not_an_installed_module_xyz')\n", True),
    "a skip on a name it cannot read": ("import pytest\nm = 'torch'\npytest.importorskip(m)\n", True),
    "a part that needs an extra": ("from skillmemo.sim_bridge.tasks import parse_task\n", True),
    "a console script of such a part": ("import subprocess\nsubprocess.run(['skillmemo-study', '--help'])\n", True),
    "a module of such a part, run with -m": ("CMD = ['python', '-m', 'skillmemo.study.fleet']\n", True),
    "the core only": ("import json\nimport numpy as np\nfrom skillmemo.memory_server.process import MemdProcess\n"
                      "from skillmemo.client.client import MemoryClient\n", False),
    "a skip on what the core has": ("import pytest\nzenoh = pytest.importorskip('zenoh')\n", False),
    "a test helper of the core": ("from float_tol import cosine_tol\nimport policy_synth\n", False),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_module_runs_in_the_core_pass_iff_it_can_behave_differently(tmp_path, case):
    source, aware = CASES[case]
    f = tmp_path / f"test_{abs(hash(case))}.py"
    f.write_text(source)
    assert extras_aware(f) is aware


def test_the_core_parts_own_tests_are_left_to_the_full_pass():
    tests = Path(__file__).resolve().parent
    assert not extras_aware(tests / "memory_server" / "test_store.py")
    assert not extras_aware(tests / "protocol" / "test_wire.py")
    assert extras_aware(tests / "study" / "test_cli.py")  # the study's CLI without torch: its import guard
