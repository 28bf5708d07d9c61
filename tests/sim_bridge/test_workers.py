"""spawn_pool and Ctrl-C: a Ctrl-C that comes while the workers are spawned is handled once the pool
exists (the pool terminated), and the workers start with SIGINT blocked.  In the stressed suite
(one core beside a CPU hog) the study's Ctrl-C test failed so: the kernel handed the signal to
another thread of the study while its main thread blocked it, Python then ran the main thread's
handler of that moment, SIG_IGN, and the study ran to its end."""

from __future__ import annotations

import multiprocessing as mp
import signal
import socket
import threading
from pathlib import Path

import pytest

from skillmemo.sim_bridge.workers import spawn_pool


def _sig_blocked(pid: int) -> bool:
    status = Path(f"/proc/{pid}/status").read_text()
    mask = int(status.split("SigBlk:")[1].split()[0], 16)
    return bool(mask & (1 << (signal.SIGINT - 1)))


def test_a_ctrl_c_taken_by_another_thread_while_the_pool_spawns_is_handled_after(monkeypatch):
    ctx = mp.get_context("spawn")
    real_pool = type(ctx).Pool
    stop = threading.Event()
    other = threading.Thread(target=stop.wait, daemon=True)  # a thread that does not block SIGINT
    other.start()
    r, w = socket.socketpair()
    w.setblocking(False)
    r.settimeout(60)
    pools = []

    def pool_after_a_ctrl_c(self, *args, **kwargs):
        # the main thread blocks SIGINT here: the signal goes to the other thread, as the kernel
        # chooses; wait until its C handler ran (it writes to the wakeup fd), then spawn
        signal.pthread_kill(other.ident, signal.SIGINT)
        try:
            got = r.recv(1)
        except TimeoutError:  # a guard, not a bound: the signal would have been handled in microseconds
            pytest.fail("the Ctrl-C was discarded (SIGINT ignored while the pool spawns)")
        assert got == bytes([signal.SIGINT])
        pools.append(real_pool(self, *args, **kwargs))
        return pools[-1]

    monkeypatch.setattr(type(ctx), "Pool", pool_after_a_ctrl_c)
    old_fd = signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False)
    try:
        with pytest.raises(KeyboardInterrupt):
            spawn_pool(1)
    finally:
        signal.set_wakeup_fd(old_fd)
        stop.set()
        r.close()
        w.close()
    [pool] = pools
    for p in pool._pool:  # terminated: its workers are gone
        p.join(60)
        assert p.exitcode is not None
    assert signal.pthread_sigmask(signal.SIG_BLOCK, []) == set()  # the caller's mask is back
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # and its handler


def test_the_workers_start_with_sigint_blocked_and_the_caller_gets_its_mask_back():
    with spawn_pool(2) as pool:
        assert pool.map(abs, [-1, -2]) == [1, 2]
        assert all(_sig_blocked(p.pid) for p in pool._pool)
    assert signal.pthread_sigmask(signal.SIG_BLOCK, []) == set()
