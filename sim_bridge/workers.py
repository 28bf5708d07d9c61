"""Worker pools of collection and evaluation: spawned processes that leave Ctrl-C to their parent;
and :class:`StopSignals`, which makes SIGTERM stop a command as Ctrl-C does.

A worker never lets an error escape its pool's initializer: a pool replaces a worker whose
initializer raised with a new one, which raises again, forever (a policy factory raising
TypeError in each worker of ``skillmemo-sim eval --workers 2`` re-created them 1,333 times in ten
minutes).  What fails while a worker sets up is raised by its first job instead, and what a job
raises travels to the parent as :func:`portable` makes it: an error that would not unpickle
there (the parent's result thread would die, and the pool wait forever) comes as a RuntimeError
with its text.

A Ctrl-C at a terminal reaches the whole process group. A worker that handled it would print a
traceback of its own, and one still importing torch would print one from the spawn bootstrap. So
the workers start with SIGINT blocked: the parent's spawning thread blocks it while it spawns them
(the signal mask survives fork and exec) and each worker ignores it in its initializer. The parent
handles Ctrl-C and terminates its pool; one that comes while the pool is spawned is held and
handled once the pool exists.

Example (runs as is)::

    with spawn_pool(2) as pool:
        assert pool.map(abs, [-1, -2]) == [1, 2]
    with StopSignals() as stop:
        pass  # a long command: Ctrl-C or SIGTERM raise KeyboardInterrupt here, stop.status is then 130 / 143
"""

from __future__ import annotations

import multiprocessing as mp
from multiprocessing import resource_tracker
import pickle
import signal
import threading
from typing import Any, Callable


def portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling (the way a pool sends a job's error to its parent), else a
    RuntimeError with its type and text."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # any error of the error's own pickling: it must not reach the pool's result thread
        return RuntimeError(f"{type(exc).__name__}: {exc}")


def _ignore_sigint_then(initializer: Callable[..., Any] | None, *initargs: Any) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if initializer is not None:
        initializer(*initargs)


def spawn_pool(n: int, initializer: Callable[..., Any] | None = None, initargs: tuple = ()):
    """A ``spawn`` :class:`multiprocessing.pool.Pool` of ``n`` workers that ignore SIGINT.

    The workers start with SIGINT blocked, so a Ctrl-C while they start prints no traceback, and
    ignore it from their initializer on.  A Ctrl-C the caller gets while they are spawned is held
    and handled after, by the caller's own handler (``KeyboardInterrupt`` by default), with the
    new pool terminated.  Held, not ignored: the process has other threads, which do not block
    SIGINT, so the kernel hands it to one of them, and Python then runs the main thread's handler
    *of that moment*; with SIG_IGN installed meanwhile it dropped the Ctrl-C ("Signal 2 ignored
    due to race condition") and a study under load ran to its end."""
    ctx = mp.get_context("spawn")
    if threading.current_thread() is not threading.main_thread():
        return ctx.Pool(n, initializer=_ignore_sigint_then, initargs=(initializer, *initargs))
    # the resource tracker first: starting it (the first spawn of a process) unblocks the caller's
    # SIGINT on its way out (CPython's resource_tracker.ensure_running), and the workers must
    # inherit it blocked
    resource_tracker.ensure_running()
    held: list[int] = []
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})  # inherited by the workers
    try:
        before = signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    except BaseException:  # a Ctrl-C already under way is handled by the caller's handler here
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
        raise
    pool = None
    try:
        pool = ctx.Pool(n, initializer=_ignore_sigint_then, initargs=(initializer, *initargs))
    finally:
        signal.signal(signal.SIGINT, before)  # a Ctrl-C whose handler is due runs the holding one
        try:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # one pending for the process runs `before`
            if held:
                signal.raise_signal(signal.SIGINT)  # the held one, to the caller's handler now
        except BaseException:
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
