"""memd: a real ``skillmemo-memd`` child process on ``tcp/127.0.0.1:<port>`` (multicast scouting
off), queried through the project's own MemoryClient, as the benchmarks in bench/ do."""

from __future__ import annotations

import importlib.metadata
import time
from pathlib import Path

from skillmemo.client.client import MemoryClient
from skillmemo.memory_server.process import MemdProcess
from skillmemo.protocol.schema import BankSchema, Provenance

from .base import BankSpec, Peer, PeerClient

FEATURE_SPACE = "perf-peers"


class MemdClient(PeerClient):
    def __init__(self, endpoint: str, index: str, timeout: float):
        self.index = index
        self.mem = MemoryClient(endpoint, mode="peer", timeout=timeout)
        self._prov = Provenance(robot_id="perf", task="peers")

    def create(self, bank: BankSpec) -> None:
        # delta -1: every retrieval is reliable, so every reply carries the L x N values, as the
        # other peers return their payloads with every hit
        self.mem.create_bank(BankSchema(bank.name, bank.dim, bank.n_experts, bank.seg_len, FEATURE_SPACE,
                                        capacity=bank.capacity, delta=-1.0, index=self.index))

    def insert(self, bank, rows, keys, values) -> list[int]:
        return [int(i) for i in self.mem.insert(bank.name, keys, values, self._prov, FEATURE_SPACE)]

    def search(self, bank, q, k):
        [r] = self.mem.retrieve(bank.name, q, k, FEATURE_SPACE)
        if r.values is None:
            raise RuntimeError(f"memd answered bank {bank.name!r} without values (reliable={r.reliable}, delta={r.delta})")
        return r.ids, r.values

    def settle(self, bank, wait: float = 600.0) -> None:
        """Wait until memd's background index rebuild (IVF above the exact crossover) is done."""
        deadline = time.monotonic() + wait
        while self.mem.stats(bank.name)["index"]["rebuilding"]:
            if time.monotonic() > deadline:
                raise RuntimeError(f"memd still rebuilding the index of {bank.name!r} after {wait:.0f} s")
            time.sleep(0.2)

    def count(self, bank) -> int:
        return int(self.mem.stats(bank.name)["entries"])

    def close(self) -> None:
        self.mem.close()


class MemdPeer(Peer):
    name = "memd"

    def __init__(self, index: str = "auto", extra_args: tuple[str, ...] = (), timeout: float = 10.0):
        """``index``: the banks' index (exact, ivf, or auto: exact below memd's crossover, IVF above);
        ``extra_args``: more skillmemo-memd flags (``--serve workers``); ``timeout``: each call's deadline."""
        self.index, self.extra_args, self.timeout = index, tuple(extra_args), timeout
        self.proc: MemdProcess | None = None

    def start(self, workdir: Path) -> dict:
        self.proc = MemdProcess(Path(workdir) / "memd", extra_args=self.extra_args, tied=True).start()
        return {"peer": self.name, "endpoint": self.proc.endpoint, "index": self.index, "timeout": self.timeout}

    def stop(self) -> None:
        if self.proc is not None:
            self.proc.close()
            self.proc = None

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.proc is not None and self.proc.proc.poll() is None

    @classmethod
    def connect(cls, address: dict) -> MemdClient:
        return MemdClient(address["endpoint"], address["index"], address["timeout"])

    def info(self) -> dict:
        return {"versions": {"skillmemo": importlib.metadata.version("skillmemo"),
                             "eclipse-zenoh": importlib.metadata.version("eclipse-zenoh")},
                "index": f"memd {self.index} (exact below the crossover, numpy IVF above)" if self.index == "auto" else f"memd {self.index}",
                "durability": "SQLite, an insert acknowledged once committed",
                "server_args": list(self.extra_args)}
