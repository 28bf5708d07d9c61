"""A console script run as a user runs it, for the Ctrl-C / SIGTERM tests: in its own session
(its own process group, as a terminal job is), its stderr collected as it comes.

Guarded by generous timeouts only (``GUARD_S``): no timing bound.

    run = Running([script("skillmemo-sim"), "collect", "--out", "/tmp/d"])
    run.wait_for("collect")
    rc, err = run.stop(signal.SIGTERM, group=False)   # `kill PID`; group=True is a terminal's Ctrl-C
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import pytest

GUARD_S = 300  # anything slower than this is a hang, not a slow machine


def script(name: str) -> str:
    return shutil.which(name) or str(Path(sys.executable).with_name(name))


class Running:
    """A console script in its own process group, its stderr collected as it comes."""

    def __init__(self, cmd: list, stdout=subprocess.DEVNULL):
        self.p = subprocess.Popen([str(c) for c in cmd], stdout=stdout, stderr=subprocess.PIPE,
                                  start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        self.err = b""
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        while chunk := os.read(self.p.stderr.fileno(), 65536):
            self.err += chunk

    def wait_until(self, ready: Callable[[], bool], what: str) -> None:
        """Poll ``ready()`` until it holds; fail (and kill the group) if the process ends first or
        the guard runs out."""
        t_end = time.monotonic() + GUARD_S
        while not ready():
            if self.p.poll() is not None or time.monotonic() > t_end:
                self.kill()
                pytest.fail(f"{what} never happened (exit {self.p.returncode}):\n{self.err.decode(errors='replace')[-3000:]}")
            time.sleep(0.05)

    def wait_for(self, text: str) -> None:
        self.wait_until(lambda: text.encode() in self.err, repr(text))

    def stop(self, sig: int = signal.SIGINT, group: bool = True) -> tuple[int, str]:
        """Send ``sig`` to the whole group (a terminal's Ctrl-C) or to the process alone (``kill
        PID``); wait for the exit; (status, stderr)."""
        if group:
            os.killpg(self.p.pid, sig)
        else:
            os.kill(self.p.pid, sig)
        try:
            rc = self.p.wait(timeout=GUARD_S)
        except subprocess.TimeoutExpired:
            self.kill()
            pytest.fail(f"did not exit after signal {sig}")
        self._t.join(timeout=30)
        return rc, self.err.decode(errors="replace")

    def ctrl_c(self) -> tuple[int, str]:
        return self.stop(signal.SIGINT, group=True)

    def group_gone(self) -> bool:
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end:
            try:
                os.killpg(self.p.pid, 0)
            except ProcessLookupError:
                return True
            time.sleep(0.2)
        return False

    def kill(self) -> None:
        try:
            os.killpg(self.p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
