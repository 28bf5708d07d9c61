"""Shared fixtures: a real skillmemo-memd subprocess on loopback, always stopped afterwards."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from skillmemo.memory_server.process import MemdProcess

sys.path.insert(0, str(Path(__file__).parent))  # float_tol.py: tolerances the arithmetic justifies


@pytest.fixture
def memd(tmp_path):
    """A started memd (``.endpoint``, ``.client()``, ``.stop()``, ``.kill()``, ``.restart()``)."""
    proc = MemdProcess(tmp_path / "memd")
    proc.start()
    try:
        yield proc
    finally:
        proc.close()
