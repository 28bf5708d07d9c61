"""Worker pools of collection and evaluation: spawned processes that leave Ctrl-C to their parent;
and :class:`StopSignals`, which makes SIGTERM stop a command as Ctrl-C does.

A Ctrl-C at a terminal reaches the whole process group. A worker that handled it would print a
traceback of its own, and one still importing torch would print one from the spawn bootstrap. So
the workers start with SIGINT ignored: the parent ignores it while it spawns them (an ignored
signal stays ignored across exec) and each worker ignores it again in its initializer (for a
pool spawned from another thread). The parent handles Ctrl-C and terminates its pool.

Example (runs as is)::

    with spawn_pool(2) as pool:
        assert pool.map(abs, [-1, -2]) == [1, 2]
    with StopSignals() as stop:
        pass  # a long command: Ctrl-C or SIGTERM raise KeyboardInterrupt here, stop.status is then 130 / 143
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import threading
from typing import Any, Callable


def _ignore_sigint_then(initializer: Callable[..., Any] | None, *initargs: Any) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if initializer is not None:
        initializer(*initargs)


def spawn_pool(n: int, initializer: Callable[..., Any] | None = None, initargs: tuple = ()):
    """A ``spawn`` :class:`multiprocessing.pool.Pool` of ``n`` workers that ignore SIGINT.

    The workers start with SIGINT ignored (``SIG_IGN`` survives ``exec``) so a Ctrl-C while they
    start prints no traceback.  A Ctrl-C the caller gets in that window is not lost: SIGINT is
    blocked meanwhile, and Linux never discards a blocked signal as ignored, so it stays pending
    and is raised (``KeyboardInterrupt``) when it is unblocked, with the new pool terminated."""
    ctx = mp.get_context("spawn")
    if threading.current_thread() is not threading.main_thread():
        return ctx.Pool(n, initializer=_ignore_sigint_then, initargs=(initializer, *initargs))
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    pool = None
    try:
        pool = ctx.Pool(n, initializer=_ignore_sigint_then, initargs=(initializer, *initargs))
    finally:
        signal.signal(signal.SIGINT, before)
        try:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # a pending Ctrl-C is raised here
        except KeyboardInterrupt:
            if pool is not None:
                pool.terminate()
            raise
    return pool


class StopSignals:
    """``with StopSignals(on_stop) as stop:`` SIGINT (Ctrl-C) and SIGTERM (``kill PID``, a job
    scheduler, a parent stopping its children) raise :class:`KeyboardInterrupt` in the main
    thread, so that ``finally`` blocks run and the command can say what it kept.  The first
    signal also sets both to ignored (a second must not break that clean-up), records itself in
    ``stop.signum`` (``stop.status`` is 128 + it, ``stop.what`` "interrupted" or "terminated")
    and calls ``on_stop()`` before raising.  Only signals at their default disposition are taken
    (one the process was started ignoring stays ignored), only in the main thread; the previous
    handlers come back on exit."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, on_stop: Callable[[], Any] | None = None):
        self.on_stop = on_stop
        self.signum: int | None = None
        self._before: dict = {}

    @property
    def status(self) -> int:
        """The exit status of a command stopped by the signal: 130 for SIGINT, 143 for SIGTERM."""
        return 128 + (self.signum or signal.SIGINT)

    @property
    def what(self) -> str:
        return "terminated" if self.signum == signal.SIGTERM else "interrupted"

    def _handle(self, signum, frame) -> None:
        for s in self.SIGNALS:
            signal.signal(s, signal.SIG_IGN)
        self.signum = signum
        if self.on_stop is not None:
            self.on_stop()
        raise KeyboardInterrupt

    def __enter__(self) -> "StopSignals":
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                h = signal.getsignal(s)
                if h in (signal.default_int_handler, signal.SIG_DFL):
                    self._before[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._before.items():
            signal.signal(s, h)
        self._before.clear()
