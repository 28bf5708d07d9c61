"""Worker pools of collection and evaluation: spawned processes that leave Ctrl-C to their parent.

A Ctrl-C at a terminal reaches the whole process group. A worker that handled it would print a
traceback of its own, and one still importing torch would print one from the spawn bootstrap. So
the workers start with SIGINT ignored: the parent ignores it while it spawns them (an ignored
signal stays ignored across exec) and each worker ignores it again in its initializer (for a
pool spawned from another thread). The parent handles Ctrl-C and terminates its pool.

Example (runs as is)::

    with spawn_pool(2) as pool:
        assert pool.map(abs, [-1, -2]) == [1, 2]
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
    """A ``spawn`` :class:`multiprocessing.pool.Pool` of ``n`` workers that ignore SIGINT."""
    main = threading.current_thread() is threading.main_thread()
    before = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        return mp.get_context("spawn").Pool(n, initializer=_ignore_sigint_then, initargs=(initializer, *initargs))
    finally:
        if main:
            signal.signal(signal.SIGINT, before)
