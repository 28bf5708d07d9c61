"""The one interface every peer implements, and the server-process helper two of them share.

A *peer* is a vector store a lab could start instead of memd.  Each one is a real server process
on loopback, started in a work directory and always stopped::

    with get("chroma")() as peer:
        address = peer.start(workdir)          # JSON-able: what a client in another process needs
        with peer.connect(address) as c:
            c.create(bank)
            ids = c.insert(bank, keys, values)  # the peer's ids, in row order
            found, vals = c.search(bank, q, 8)  # ids (k,), values (k, L, N), nearest first

A bank's values are what memd stores: one L x N gating sequence (float32) per entry.  The peers
store the same bytes (as base64 text in a payload field) and return them with every hit, so
each retrieval does the same work on every peer: the ids and the gating sequences of the top k.
"""

from __future__ import annotations

import base64
import os
import shutil
import socket
import subprocess
import sys
import time
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, ClassVar

import numpy as np

from skillmemo.memory_server.process import die_with_parent, stop_process


@dataclass(frozen=True)
class BankSpec:
    """A bank (memd) or collection (the others): its name, key dim d, N experts, segment length L
    and the number of entries it must hold without pruning."""

    name: str
    dim: int
    n_experts: int
    seg_len: int
    capacity: int

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "BankSpec":
        return cls(**d)


def encode_value(value: np.ndarray) -> str:
    """One (L, N) float32 gating sequence as the text the peers store: base64 of its raw bytes."""
    return base64.b64encode(np.ascontiguousarray(value, dtype=np.float32).tobytes()).decode("ascii")


def decode_values(texts, bank: BankSpec) -> np.ndarray:
    """The inverse of :func:`encode_value` for the hits of one search: (k, L, N) float32."""
    raw = b"".join(base64.b64decode(t) for t in texts)
    return np.frombuffer(raw, dtype=np.float32).reshape(len(texts), bank.seg_len, bank.n_experts)


class PeerClient(ABC):
    """One connection to a running peer.  Each method does one request (or one batch) and raises
    on any failure: nothing is retried or swallowed here."""

    @abstractmethod
    def create(self, bank: BankSpec) -> None:
        """Create an empty bank, cosine similarity."""

    @abstractmethod
    def insert(self, bank: BankSpec, rows: np.ndarray, keys: np.ndarray, values: np.ndarray) -> list[int]:
        """Insert entries ``rows`` (B,) int64 (the row numbers of the workload), ``keys`` (B, d)
        float32 and ``values`` (B, L, N) float32; return the peer's id of each row, in order."""

    @abstractmethod
    def search(self, bank: BankSpec, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-``k`` by cosine similarity for one query ``q`` (d,): (ids (k,) int64, values (k, L, N))."""

    def settle(self, bank: BankSpec) -> None:
        """After the inserts, what the peer's own docs say to do before searching (nothing by default)."""

    @abstractmethod
    def count(self, bank: BankSpec) -> int:
        """Entries in the bank."""

    @abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> "PeerClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Peer(ABC):
    """A peer's server: started in a work directory, stopped by :meth:`stop` (or leaving ``with``)."""

    name: ClassVar[str]

    @abstractmethod
    def start(self, workdir: Path) -> dict:
        """Start the server with its data under ``workdir``; wait until it answers; return its address."""

    @abstractmethod
    def stop(self) -> None:
        """Stop the server (SIGTERM, then SIGKILL after a grace period).  Safe to call twice."""

    @property
    @abstractmethod
    def running(self) -> bool:
        """Whether the server process is alive."""

    @classmethod
    @abstractmethod
    def connect(cls, address: dict) -> PeerClient:
        """A client of the server at ``address`` (from :meth:`start`), usable from any process."""

    @abstractmethod
    def info(self) -> dict:
        """For the results: package and server versions, the index the searches use, and how
        inserts are made durable."""

    def __enter__(self) -> "Peer":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def console_script(name: str) -> str:
    """The ``name`` console script of the interpreter running this (its venv), else on PATH."""
    here = Path(sys.executable).with_name(name)
    found = str(here) if here.exists() else shutil.which(name)
    if found is None:
        raise RuntimeError(f"no `{name}` command next to this Python or on PATH: pip install -e '.[peers]'")
    return found


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    """Whether a TCP connect to ``host:port`` succeeds now."""
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


class ServerProcess:
    """A server command run as a child process, its output in ``log_path``; :meth:`start` waits
    until ``ready()`` is true and raises ``RuntimeError`` with the log's tail if the process exits
    first or is not ready within ``wait`` seconds (and then stops it).  The server dies with the
    benchmark however the benchmark ends (``die_with_parent``)."""

    def __init__(self, name: str, cmd: list[str], log_path: Path, env: dict[str, str] | None = None):
        self.name, self.cmd, self.log_path = name, [str(c) for c in cmd], Path(log_path)
        self.env = env
        self.proc: subprocess.Popen | None = None
        self._log = None

    def start(self, ready: Callable[[], bool], wait: float = 120.0) -> "ServerProcess":
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(self.cmd, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env={**os.environ, **self.env} if self.env else None, preexec_fn=die_with_parent)
        deadline = time.monotonic() + wait
        while not ready():
            if self.proc.poll() is not None:
                rc = self.proc.returncode
                self.stop()
                raise RuntimeError(f"{self.name} server exited with {rc} before answering: "
                                   f"{' '.join(self.cmd)}\n{self.log_tail()}")
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"{self.name} server not ready after {wait:.0f} s: {' '.join(self.cmd)}\n{self.log_tail()}")
            time.sleep(0.1)
        return self

    def log_tail(self, n: int = 2000) -> str:
        return self.log_path.read_text(errors="replace")[-n:] if self.log_path.exists() else "(no log)"

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 20.0) -> int | None:
        if self.proc is None:
            return None
        rc = stop_process(self.proc, timeout=timeout)
        self.proc = None
        if self._log is not None:
            self._log.close()
            self._log = None
        return rc
