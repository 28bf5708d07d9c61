"""One idempotent handler for SIGINT and SIGTERM per process, and a shutdown no signal interrupts.

A robot's shutdown (stop the servo loop, ``servoStop``, ``stopScript``, disconnect) must run to
its end whatever arrives meanwhile: a second Ctrl-C, a SIGTERM from a supervisor right after
the first, five of them 1 ms apart.  So there is one handler for both signals in a process
(:class:`StopOnce`), whoever installs it first (``skillmemo-robot``, or the first ``UR5eEnv`` of
a script), and every later user shares it::

    first signal           recorded (stop.signum); raised once in the main thread as
                           KeyboardInterrupt (or SystemExit(143) for SIGTERM where the owner
                           asked, as a plain script's env does), unless a shutdown holds it
    every later signal     counted (stop.count), never raised
    stop.hold() ... stop.release(deliver)
                           a shutdown in progress: a signal is recorded, not raised; with
                           deliver=True the outermost release raises it afterwards

Only signals at their default disposition are taken (one the process was started ignoring
stays ignored), only in the main thread; the previous handlers come back when the owner exits.
A signal cannot interrupt code between two Python bytecodes of another thread, so the servo
thread and the arm's own command lock (``URRtdeArm.close``) make the arm's stop final whatever
the main thread is doing.

Example (a script driving an env; Ctrl-C or ``kill`` ends in ``env.close()`` once)::

    with StopOnce() as stop:
        try:
            run()
        except KeyboardInterrupt:
            print(f"{stop.what}; {stop.count} signal(s)")
"""

from __future__ import annotations

import signal
import threading
from typing import Any, Callable

_ACTIVE: "StopOnce | None" = None


def active() -> "StopOnce | None":
    """The installed StopOnce of this process, or None."""
    return _ACTIVE


class StopOnce:
    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, on_stop: Callable[[], Any] | None = None, *, sigterm_exits: bool = False):
        self.on_stop = on_stop
        self.sigterm_exits = sigterm_exits
        self.signum: int | None = None
        self.count = 0
        self.raised = False
        self.installed = False
        self._depth = 0
        self._before: dict = {}

    @property
    def status(self) -> int:
        """The exit status of a command stopped by the signal: 130 for SIGINT, 143 for SIGTERM."""
        return 128 + (self.signum or signal.SIGINT)

    @property
    def what(self) -> str:
        return "terminated" if self.signum == signal.SIGTERM else "interrupted"

    def _handle(self, signum, frame) -> None:
        self.count += 1
        if self.signum is None:
            self.signum = signum
        if self.raised or self._depth:
            return
        self._raise()

    def _raise(self) -> None:
        self.raised = True
        if self.on_stop is not None:
            self.on_stop()
        if self.signum == signal.SIGTERM and self.sigterm_exits:
            raise SystemExit(128 + signal.SIGTERM)
        raise KeyboardInterrupt

    def hold(self) -> None:
        """A shutdown begins: signals from here are recorded, not raised, until :meth:`release`."""
        self._depth += 1

    def release(self, deliver: bool = True) -> None:
        """A shutdown ended; the outermost release raises a signal that arrived during it when ``deliver``."""
        self._depth = max(0, self._depth - 1)
        if not self._depth and deliver and self.signum is not None and not self.raised:
            self._raise()

    def __enter__(self) -> "StopOnce":
        global _ACTIVE
        if threading.current_thread() is threading.main_thread() and _ACTIVE is None:
            for s in self.SIGNALS:
                if signal.getsignal(s) in (signal.default_int_handler, signal.SIG_DFL):
                    self._before[s] = signal.signal(s, self._handle)
            self.installed = bool(self._before)
            if self.installed:
                _ACTIVE = self
        return self

    def __exit__(self, *exc) -> None:
        global _ACTIVE
        for s, h in self._before.items():
            signal.signal(s, h)
        self._before.clear()
        if _ACTIVE is self:
            _ACTIVE = None
        self.installed = False


# ---------------------------------------------------------------------- the envs' share of it
_ENV_OWNED: "StopOnce | None" = None
_ENV_USERS = 0
_ENV_LOCK = threading.Lock()


def acquire_for_env() -> StopOnce | None:
    """The process's StopOnce for an env that opens: the installed one, or one installed now
    (SIGTERM then exits 143, as a plain script expects) and removed when the last env releases."""
    global _ENV_OWNED, _ENV_USERS
    if threading.current_thread() is not threading.main_thread():
        return _ACTIVE
    with _ENV_LOCK:
        if _ACTIVE is None:
            stop = StopOnce(sigterm_exits=True).__enter__()
            if not stop.installed:
                return None
            _ENV_OWNED = stop
        _ENV_USERS += 1
        return _ACTIVE


def release_for_env() -> None:
    global _ENV_OWNED, _ENV_USERS
    with _ENV_LOCK:
        _ENV_USERS = max(0, _ENV_USERS - 1)
        if _ENV_USERS == 0 and _ENV_OWNED is not None and threading.current_thread() is threading.main_thread():
            owned, _ENV_OWNED = _ENV_OWNED, None
            owned.__exit__(None, None, None)
