"""Fixtures of the policy tests (helpers live in policy_synth.py, importable from the tests)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from policy_synth import make_episodes  # noqa: E402


@pytest.fixture
def episodes():
    return make_episodes()
