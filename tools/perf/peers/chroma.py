"""Chroma: a real Chroma server (``chroma run --path DIR --host 127.0.0.1 --port P``, from the
``chromadb`` package) queried with ``chromadb.HttpClient``.  Collections use Chroma's HNSW index
with cosine distance; each entry's gating sequence is a metadata field (base64 text).

chromadb is imported only when this peer is used (``pip install -e '.[peers]'``)."""

from __future__ import annotations

import importlib.metadata
import json
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np

from skillmemo.memory_server.process import free_port

from .base import BankSpec, Peer, PeerClient, ServerProcess, console_script, decode_values, encode_value


def _heartbeat(port: int) -> bool:
    """Whether the server answers its v2 heartbeat (plain HTTP, so no client library is needed)."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/v2/heartbeat", timeout=1.0) as r:
            return r.status == 200 and "nanosecond heartbeat" in json.loads(r.read())
    except (urllib.error.URLError, ConnectionError, TimeoutError, json.JSONDecodeError):
        return False


class ChromaClient(PeerClient):
    def __init__(self, port: int):
        import chromadb
        from chromadb.config import Settings

        self.client = chromadb.HttpClient(host="127.0.0.1", port=port, settings=Settings(anonymized_telemetry=False))
        self._cols: dict[str, object] = {}

    def _col(self, bank: BankSpec):
        col = self._cols.get(bank.name)
        if col is None:
            col = self._cols[bank.name] = self.client.get_collection(bank.name, embedding_function=None)
        return col

    def create(self, bank: BankSpec) -> None:
        self._cols[bank.name] = self.client.create_collection(bank.name, configuration={"hnsw": {"space": "cosine"}},
                                                              embedding_function=None)

    def insert(self, bank, rows, keys, values) -> list[int]:
        ids = [str(int(r)) for r in rows]
        self._col(bank).add(ids=ids, embeddings=np.ascontiguousarray(keys, dtype=np.float32),
                            metadatas=[{"value": encode_value(v)} for v in values])
        return [int(r) for r in rows]

    def search(self, bank, q, k):
        res = self._col(bank).query(query_embeddings=np.asarray(q, dtype=np.float32)[None], n_results=k,
                                    include=["metadatas"])
        ids = np.asarray([int(i) for i in res["ids"][0]], dtype=np.int64)
        return ids, decode_values([m["value"] for m in res["metadatas"][0]], bank)

    def count(self, bank) -> int:
        return int(self._col(bank).count())

    def close(self) -> None:
        self._cols.clear()
        self.client = None


class ChromaPeer(Peer):
    name = "chroma"

    def __init__(self):
        self.server: ServerProcess | None = None
        self.port: int | None = None

    def start(self, workdir: Path) -> dict:
        workdir = Path(workdir)
        self.port = free_port()
        self.server = ServerProcess(
            "chroma", [console_script("chroma"), "run", "--path", workdir / "chroma", "--host", "127.0.0.1", "--port", str(self.port)],
            workdir / "chroma.log", env={"ANONYMIZED_TELEMETRY": "False"})
        self.server.start(lambda: _heartbeat(self.port))
        return {"peer": self.name, "port": self.port}

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None

    @property
    def running(self) -> bool:
        return self.server is not None and self.server.running

    @classmethod
    def connect(cls, address: dict) -> ChromaClient:
        return ChromaClient(address["port"])

    def info(self) -> dict:
        server = None
        if self.port is not None:
            with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/api/v2/version", timeout=5.0) as r:
                server = json.loads(r.read())
        return {"versions": {"chromadb": importlib.metadata.version("chromadb"), "server": server},
                "index": "Chroma HNSW (cosine; defaults: max_neighbors 16, ef_construction 100, ef_search 100)",
                "durability": "Chroma's write-ahead log and SQLite under --path"}
