"""Shared fixtures: a real skillmemo-memd subprocess on loopback, always stopped afterwards; and
``--only-extras-aware``, the core-only pass of ``.ci/run`` (see ``core_selection.py``)."""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import pytest

from skillmemo.memory_server.process import MemdProcess

sys.path.insert(0, str(Path(__file__).parent))  # float_tol.py: tolerances the arithmetic justifies

from core_selection import extras_aware  # noqa: E402


@pytest.fixture
def memd(tmp_path):
    """A started memd (``.endpoint``, ``.client()``, ``.stop()``, ``.kill()``, ``.restart()``)."""
    proc = MemdProcess(tmp_path / "memd")
    proc.start()
    try:
        yield proc
    finally:
        proc.close()


def pytest_configure(config):
    # A background job of a non-interactive shell (`cmd &` in a script, a nohup'd CI step) starts
    # with SIGINT ignored, and an ignored signal stays ignored across fork and exec: the tests that
    # send Ctrl-C to a real skillmemo process would see it ignored (3 such failures in a stressed
    # run launched that way).  A handler, unlike SIG_IGN, is reset to the default at exec, so with
    # Python's own handler here every child starts with a normal Ctrl-C.
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_addoption(parser):
    parser.addoption("--only-extras-aware", action="store_true",
                     help="run only the test modules that can behave differently without the extras (tests/core_selection.py)")


def pytest_collection_modifyitems(config, items):
    if not config.getoption("--only-extras-aware"):
        return
    keep, drop = [], []
    for item in items:
        (keep if extras_aware(Path(str(item.fspath))) else drop).append(item)
    if drop:
        config.hook.pytest_deselected(items=drop)
        items[:] = keep
