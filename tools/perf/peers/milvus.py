"""Milvus Lite: the ``milvus-lite`` package's standalone gRPC server (``milvus-lite server
--data-dir DIR --host 127.0.0.1 --port P``) queried with pymilvus' ``MilvusClient``.

Why the standalone server and not ``MilvusClient("x.db")``: a ``.db`` path makes pymilvus start
Milvus Lite's gRPC server on a thread *inside the calling process*, and Milvus Lite holds an
exclusive lock on its data directory, so a second process opening the same ``.db`` fails with
``DataDirLockedError`` (Milvus Lite's README: "Single process per data_dir"; tests/tools/test_peers.py
shows it).  Several client processes can only share one Milvus Lite through the standalone
server, which is also the fair match for memd and the Chroma server: one server process on
loopback, each client in its own process.

Collections: an INT64 primary key (the workload's row), a FLOAT_VECTOR ``key`` with a COSINE
index (``AUTOINDEX`` by default: HNSW on sealed segments when faiss is there, as it is with
milvus-lite; the unsealed memtable is searched by brute force), and the gating sequence as a
VARCHAR ``value`` (base64).  Milvus Lite's README also says writes to one collection must come
from one writer at a time; the runner inserts from one client.

pymilvus is imported only when this peer is used (``pip install -e '.[peers]'``)."""

from __future__ import annotations

import importlib.metadata
import math
import time
from pathlib import Path

import numpy as np

from skillmemo.memory_server.process import free_port

from .base import BankSpec, Peer, PeerClient, ServerProcess, console_script, decode_values, encode_value, port_open


class MilvusLiteClient(PeerClient):
    def __init__(self, port: int, index: str):
        from pymilvus import MilvusClient

        self.index = index
        # pymilvus pings every 10 s, idle or not; Milvus Lite's gRPC server keeps gRPC's defaults, which
        # allow no pings without calls, and after a few answers GOAWAY (too_many_pings): the next call
        # then reconnects. A client idle while another peer is measured would pay that in its next
        # figure, so keepalive is off (gRPC's own default for clients).
        self.client = MilvusClient(uri=f"http://127.0.0.1:{port}", grpc_options={"grpc.keepalive_time_ms": 2**31 - 1})

    def create(self, bank: BankSpec) -> None:
        from pymilvus import DataType

        c = self.client
        schema = c.create_schema(auto_id=False, enable_dynamic_field=False)
        schema.add_field("id", DataType.INT64, is_primary=True)
        schema.add_field("key", DataType.FLOAT_VECTOR, dim=bank.dim)
        schema.add_field("value", DataType.VARCHAR, max_length=4 * math.ceil(bank.seg_len * bank.n_experts * 4 / 3))
        ip = c.prepare_index_params()
        ip.add_index(field_name="key", index_type=self.index, metric_type="COSINE")
        c.create_collection(bank.name, schema=schema, index_params=ip)

    def insert(self, bank, rows, keys, values) -> list[int]:
        keys = np.ascontiguousarray(keys, dtype=np.float32)
        data = [{"id": int(r), "key": keys[j], "value": encode_value(values[j])} for j, r in enumerate(rows)]
        res = self.client.insert(bank.name, data)
        if res["insert_count"] != len(data):
            raise RuntimeError(f"milvus inserted {res['insert_count']} of {len(data)} rows into {bank.name!r}")
        return [int(i) for i in res["ids"]]

    def search(self, bank, q, k):
        [hits] = self.client.search(bank.name, data=[np.asarray(q, dtype=np.float32)], limit=k, anns_field="key",
                                    search_params={"metric_type": "COSINE"}, output_fields=["value"])
        ids = np.asarray([h["id"] for h in hits], dtype=np.int64)
        return ids, decode_values([h["entity"]["value"] for h in hits], bank)

    def settle(self, bank, wait: float = 600.0) -> None:
        """Flush (seal the memtable into segments) and wait until every row is indexed."""
        self.client.flush(bank.name)
        deadline = time.monotonic() + wait
        while (d := self.client.describe_index(bank.name, "key")).get("pending_index_rows", 0):
            if time.monotonic() > deadline:
                raise RuntimeError(f"milvus still indexing {bank.name!r} after {wait:.0f} s: {d}")
            time.sleep(0.2)

    def count(self, bank) -> int:
        return int(self.client.get_collection_stats(bank.name)["row_count"])

    def close(self) -> None:
        self.client.close()


class MilvusPeer(Peer):
    name = "milvus"

    def __init__(self, index: str = "AUTOINDEX"):
        self.index = index
        self.server: ServerProcess | None = None
        self.port: int | None = None

    def start(self, workdir: Path) -> dict:
        workdir = Path(workdir)
        self.port = free_port()
        self.server = ServerProcess(
            "milvus-lite", [console_script("milvus-lite"), "server", "--data-dir", workdir / "milvus", "--host", "127.0.0.1",
                            "--port", str(self.port)], workdir / "milvus.log")
        self.server.start(lambda: port_open(self.port))
        return {"peer": self.name, "port": self.port, "index": self.index}

    def stop(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None

    @property
    def running(self) -> bool:
        return self.server is not None and self.server.running

    @classmethod
    def connect(cls, address: dict) -> MilvusLiteClient:
        return MilvusLiteClient(address["port"], address["index"])

    def info(self) -> dict:
        server = None
        if self.port is not None:
            c = self.connect({"port": self.port, "index": self.index})
            try:
                server = c.client.get_server_version()
            finally:
                c.close()
        return {"versions": {"pymilvus": importlib.metadata.version("pymilvus"),
                             "milvus-lite": importlib.metadata.version("milvus-lite"), "server": server},
                "index": f"Milvus Lite {self.index} (COSINE)" + (
                    " = faiss HNSW on sealed segments (defaults: M 16, efConstruction 200, ef 64), brute force on the memtable"
                    if self.index == "AUTOINDEX" else ""),
                "durability": "Milvus Lite's WAL, memtable and Parquet segments under --data-dir"}
