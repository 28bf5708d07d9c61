"""Run ``skillmemo-memd`` as a child process on a free loopback port.

Used by the experiment runner, the tests and the benchmarks: the real daemon, started,
waited for, and always stopped::

    from skillmemo.memory_server.process import MemdProcess
    with MemdProcess("/tmp/memd-data").start() as memd:
        mem = memd.client()
        print(mem.list_banks())
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from skillmemo.protocol import keys, wire
from skillmemo.client.client import MemoryClient
from skillmemo.protocol.errors import MemoryUnavailable
from skillmemo.client.transport import Transport


_PORTS_FROM = 10000  # free_port's lowest port: above the well-known and most registered services


def _ephemeral_range() -> tuple[int, int]:
    """The kernel's range for the local ports of outgoing connections and of ``bind(port 0)``."""
    try:
        lo, hi = map(int, Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
        return lo, hi
    except (OSError, ValueError):
        return 32768, 60999  # Linux's default


def die_with_parent() -> None:
    """``preexec_fn`` of a child that must not outlive the process that starts it: on Linux the
    kernel sends it SIGTERM when that process dies, SIGKILL included (``prctl(PR_SET_PDEATHSIG)``);
    elsewhere nothing.  Start such a child from a thread that lives as long as the child should:
    the signal follows the thread that forked, not the process."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG


def stop_process(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
    """Send ``sig`` to a running ``proc``, wait up to ``timeout`` s, then SIGKILL it; its exit status."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def free_port() -> int:
    """A loopback TCP port that is free now, picked at random outside the kernel's ephemeral range.

    A port from ``bind(port 0)`` is an ephemeral one, which the kernel also hands to outgoing
    connections: between this call and the server's own bind, any client connecting anywhere
    (a Zenoh session of another test, a second suite) could take it, and the server then fails
    with "Address already in use" (seen under load).  Outside that range only another process
    picking the same port can take it.  Falls back to ``bind(port 0)`` if the range leaves none.
    """
    import random

    lo, hi = _ephemeral_range()
    ports = [p for p in range(_PORTS_FROM, 65536) if not lo <= p <= hi]
    rng = random.SystemRandom()
    for _ in range(200 if ports else 0):
        port = rng.choice(ports)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MemdProcess:
    """Start, stop, kill and restart a memd on ``tcp/127.0.0.1:<port>`` with data in ``data_dir``."""

    def __init__(self, data_dir: str | Path, port: int | None = None, extra_args: tuple[str, ...] = (), log_path: str | Path | None = None,
                 env: dict[str, str] | None = None, shard: str | None = None, router: str | None = None,
                 tied: bool = False):
        """``env`` adds variables to the daemon's environment (e.g. ``SKILLMEMO_MAX_DB_PAGES``);
        ``shard`` runs it as that shard (``--shard``), probed on the shard's own keys.

        ``router``: the endpoint of a Zenoh router (``tcp/127.0.0.1:PORT``) that memd joins as a
        Zenoh client (``--mode client --connect ROUTER``, no ``--listen``), as a lab deploys it
        behind one router; :attr:`endpoint` is then the router's, where clients connect and the
        start-up probe goes.  Without it memd is the router itself, listening on ``port``.

        ``tied``: memd dies with this process, however it ends (:func:`die_with_parent`; start it
        from the main thread then), for a benchmark that must leave nothing behind when killed."""
        if router is not None and port is not None:
            raise ValueError(f"MemdProcess: give port={port} or router={router!r}, not both (behind a router memd listens on nothing)")
        self.shard = shard
        self.router = router
        self.data_dir = Path(data_dir)
        self.env = dict(env or {})
        self.port = None if router is not None else (port or free_port())
        self._pick_port = port is None and router is None  # a first start that finds the port taken retries on another
        self.endpoint = router if router is not None else f"tcp/127.0.0.1:{self.port}"
        self.extra_args = tuple(extra_args)
        self.tied = tied
        self.log_path = Path(log_path) if log_path else self.data_dir.with_name(self.data_dir.name + ".log")
        self.proc: subprocess.Popen | None = None
        self._clients: list[MemoryClient] = []

    def command(self) -> list[str]:
        zenoh_flags = ("--mode", "client", "--connect", self.router) if self.router is not None else ("--listen", self.endpoint)
        return [sys.executable, "-m", "skillmemo.memory_server.daemon", "--data", str(self.data_dir),
                *zenoh_flags, *(("--shard", self.shard) if self.shard else ()), *self.extra_args]

    def start(self, wait: float = 60.0) -> "MemdProcess":
        """Start memd and wait until it answers (``RuntimeError`` with its log if it exits or is
        not ready within ``wait`` s).  A port picked by :func:`free_port` that another process
        took meanwhile is replaced by a new one, on the first start only: a restart keeps its
        endpoint, which clients already hold."""
        for _ in range(4 if self._pick_port else 0):
            seen = self.log_path.stat().st_size if self.log_path.exists() else 0
            try:
                return self._start(wait)
            except RuntimeError:
                if b"Address already in use" not in self.log_path.read_bytes()[seen:]:
                    raise
                self.stop()  # it has exited: reap it and close its log
            self.port = free_port()
            self.endpoint = f"tcp/127.0.0.1:{self.port}"
        return self._start(wait)

    def _start(self, wait: float) -> "MemdProcess":
        self._pick_port = False
        self.log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(self.command(), stdout=self.log, stderr=subprocess.STDOUT,
                                     env={**os.environ, **self.env} if self.env else None,
                                     preexec_fn=die_with_parent if self.tied else None)
        probe = Transport(self.endpoint, mode="peer", timeout=0.5)
        try:
            deadline = time.monotonic() + wait
            while True:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"memd exited with {self.proc.returncode}: {self.read_log()[-2000:]}")
                try:
                    key = keys.admin_key("banks") if self.shard is None else keys.shard_admin_key(self.shard, "banks")
                    probe.call(key, wire.empty(), wire.BanksReply, 0.5)
                    return self
                except MemoryUnavailable:
                    if time.monotonic() > deadline:
                        log = self.read_log()[-2000:]
                        self.stop()  # never leave a half-started server behind
                        raise RuntimeError(f"memd not ready after {wait}s: {log}") from None
                    time.sleep(0.05)
        finally:
            probe.close()

    def client(self, timeout: float = 5.0, mode: str = "peer") -> MemoryClient:
        c = MemoryClient(self.endpoint, mode=mode, timeout=timeout)
        self._clients.append(c)
        return c

    def read_log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int | None:
        if self.proc is None:
            return None
        rc = stop_process(self.proc, sig, timeout)
        self.proc = None
        self.log.close()
        return rc

    def kill(self) -> None:
        """SIGKILL: no flush, no clean shutdown (a crash)."""
        self.stop(signal.SIGKILL)

    def freeze(self, wait: float = 5.0) -> None:
        """SIGSTOP (memd accepts and answers nothing), and wait until the kernel reports every
        thread stopped: delivery is asynchronous, and a request sent right after the signal could
        otherwise still be served.  :meth:`thaw` resumes it."""
        self.proc.send_signal(signal.SIGSTOP)
        tasks = Path(f"/proc/{self.proc.pid}/task")
        t_end = time.monotonic() + wait
        while time.monotonic() < t_end:
            try:
                states = [(t / "stat").read_text().rsplit(")", 1)[1].split()[0] for t in tasks.iterdir()]
            except (FileNotFoundError, ProcessLookupError):
                return  # gone (or a thread ended meanwhile: look again next time)
            if states and all(st in ("T", "t") for st in states):
                return
            time.sleep(0.002)
        raise RuntimeError(f"memd pid {self.proc.pid} did not stop within {wait} s of SIGSTOP")

    def thaw(self) -> None:
        """SIGCONT after :meth:`freeze`."""
        self.proc.send_signal(signal.SIGCONT)

    def restart(self) -> "MemdProcess":
        self.stop()
        return self.start()

    def close(self) -> None:
        for c in self._clients:
            c.close()
        self._clients.clear()
        self.stop()

    def __enter__(self) -> "MemdProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


