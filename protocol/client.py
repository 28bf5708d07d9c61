"""MemoryClient: the thin Zenoh client of ``skillmemo-memd``, shared by the CLI and the robots.

It implements :class:`skillmemo.protocol.interface.Memory`, so code written against the
in-process :class:`~skillmemo.memory_server.local.LocalMemory` runs unchanged over the network.

* Every call has a deadline (``timeout`` seconds, per client and overridable per call).  No
  reply by then, or no server at all, raises :class:`MemoryUnavailable`; the caller decides
  how to degrade (the policy falls back to its own gating for that chunk).
* A refusal raises :class:`MemoryRejected` with the server's code and message.
* The session reconnects on its own: Zenoh retries the connect endpoints in the background
  (``connect/exit_on_failure`` is off), so a client opened before memd, or across a memd
  restart, starts working as soon as the server is back.

Example (with ``skillmemo-memd`` running on the default endpoint)::

    from skillmemo.protocol.client import MemoryClient
    with MemoryClient(connect="tcp/127.0.0.1:7447", timeout=0.05) as mem:
        print(mem.list_banks())
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Sequence

import numpy as np
import zenoh

from . import codec, keys, limits
from .errors import ErrorCode, MemoryRejected, MemoryUnavailable
from .interface import Memory
from .schema import BankSchema, EntryInfo, PruneCriteria, PruneReport, Provenance, RetrievalResult
from .session import DEFAULT_ENDPOINT, ZenohArgs

log = logging.getLogger("skillmemo.client")


class MemoryClient(Memory):
    def __init__(
        self,
        connect: str | Sequence[str] | None = None,
        *,
        mode: str = "client",
        zenoh_args: ZenohArgs | None = None,
        timeout: float = 1.0,
        session: zenoh.Session | None = None,
    ):
        """Open a session (or borrow ``session``).  ``connect`` defaults to tcp/127.0.0.1:7447."""
        if not (isinstance(timeout, (int, float)) and timeout > 0):
            raise ValueError(f"timeout={timeout!r} must be a positive number of seconds")
        self.timeout = float(timeout)
        self._own_session = session is None
        self._closed = False
        self._connected = threading.Event()
        self.session: zenoh.Session | None = session
        if session is None:
            if zenoh_args is None:
                eps = [connect] if isinstance(connect, str) else list(connect or [DEFAULT_ENDPOINT])
                zenoh_args = ZenohArgs(mode=mode, connect=eps)
            self._zargs = zenoh_args
            try:
                self.session = zenoh_args.open()
            except zenoh.ZError as exc:
                # Client mode cannot open without a router: keep trying in the background and
                # answer MemoryUnavailable meanwhile, so a robot may start before its memd.
                log.warning("memory server not reachable yet (%s); retrying in the background", exc)
                self._opener = threading.Thread(target=self._open_loop, name="skillmemo-client-open", daemon=True)
                self._opener.start()

    def _open_loop(self) -> None:
        delay = 0.05
        while not self._closed and self.session is None:
            time.sleep(delay)
            try:
                s = self._zargs.open()
            except zenoh.ZError:
                delay = min(delay * 2, self._zargs.retry_max_ms / 1e3)
                continue
            if self._closed:
                s.close()
            else:
                self.session = s
                self._connected.set()
                log.info("memory client connected")

    # ------------------------------------------------------------------ transport
    def _call(self, key: str, msg: dict | None, timeout: float | None = None, json_reply: bool = False):
        if self._closed:
            raise MemoryRejected(ErrorCode.CLOSED, "client is closed")
        t = self.timeout if timeout is None else float(timeout)
        if self.session is None and not self._connected.wait(t):
            raise MemoryUnavailable(f"not connected to a skillmemo-memd within {t * 1e3:.0f} ms (retrying in the background)")
        payload = codec.encode(msg or {})
        if len(payload) > limits.MAX_PAYLOAD_BYTES:
            raise MemoryRejected(ErrorCode.TOO_LARGE, f"request of {len(payload)} bytes exceeds {limits.MAX_PAYLOAD_BYTES}")
        deadline = time.monotonic() + t
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            try:
                replies = self.session.get(key, payload=payload, timeout=remaining)
            except zenoh.ZError as exc:
                raise MemoryUnavailable(f"cannot query {key}: {exc}") from exc
            for reply in replies:
                if reply.ok is not None:
                    data = reply.ok.payload.to_bytes()
                    if json_reply:
                        return json.loads(data)
                    try:
                        return codec.decode(data)
                    except MemoryRejected as exc:
                        raise MemoryRejected(ErrorCode.INTERNAL, f"server reply does not decode: {exc.message}") from None
                err = reply.err.payload.to_bytes()
                if err.strip() == b"Timeout":
                    # Zenoh's own answer when the deadline passes before a reply
                    raise MemoryUnavailable(f"no skillmemo-memd answered {key} within {t * 1e3:.0f} ms")
                raise codec.decode_error(err)
            # No reply and the deadline not reached: Zenoh had no route to a server (not
            # connected yet, or its declarations not propagated).  Try again until the deadline.
            time.sleep(min(0.002, max(deadline - time.monotonic(), 0.0)))
        raise MemoryUnavailable(f"no skillmemo-memd answered {key} within {t * 1e3:.0f} ms")

    # ------------------------------------------------------------------ Memory
    def create_bank(self, schema: BankSchema, exist_ok: bool = False) -> BankSchema:
        r = self._call(keys.admin_key("create"), {"schema": schema.to_wire(), "exist_ok": bool(exist_ok)})
        return BankSchema.from_wire(r["schema"])

    def list_banks(self) -> list[BankSchema]:
        return [BankSchema.from_wire(s) for s in self._call(keys.admin_key("banks"), {})["banks"]]

    def insert(self, bank, keys_, values, provenance, feature_space, *, timeout: float | None = None) -> list[int]:
        if isinstance(provenance, Provenance):
            prov = provenance.to_wire()
        else:
            prov = [p.to_wire() for p in provenance]
        r = self._call(
            keys.bank_key(bank, "insert"),
            {"keys": _f32(keys_), "values": _f32(values), "prov": prov, "feature_space": feature_space},
            timeout,
        )
        return np.asarray(r["ids"]).tolist()

    def retrieve(self, bank, queries, top_n, feature_space, delta=None, *, timeout: float | None = None) -> list[RetrievalResult]:
        r = self._call(
            keys.bank_key(bank, "retrieve"),
            {"q": _f32(queries), "top_n": top_n, "feature_space": feature_space, "delta": delta},
            timeout,
        )
        return [RetrievalResult.from_wire(x) for x in r["results"]]

    def feedback(self, bank, ids, success, *, timeout: float | None = None) -> int:
        return int(self._call(keys.bank_key(bank, "feedback"), {"ids": _ids(ids), "success": success}, timeout)["found"])

    def prune(self, bank, criteria: PruneCriteria, dry_run=False) -> PruneReport:
        r = self._call(keys.bank_key(bank, "prune"), {"criteria": criteria.to_wire(), "dry_run": bool(dry_run)})
        return PruneReport.from_wire(r)

    def delete(self, bank, ids) -> int:
        return int(self._call(keys.bank_key(bank, "delete"), {"ids": _ids(ids)})["deleted"])

    def stats(self, bank=None) -> dict:
        if bank is None:
            st = self._call(keys.admin_key("stats"), {}, json_reply=True)
            st.pop("server", None)
            return st
        return self._call(keys.bank_key(bank, "stats"), {}, json_reply=True)

    def server_stats(self) -> dict:
        """Stats of every bank plus the server's own block (id, queries handled, queue depth)."""
        return self._call(keys.admin_key("stats"), {}, json_reply=True)

    def entries(self, bank, offset=0, limit=100, with_arrays=False) -> list[EntryInfo]:
        r = self._call(keys.bank_key(bank, "entries"), {"offset": offset, "limit": limit, "with_arrays": bool(with_arrays)})
        return [EntryInfo.from_wire(e) for e in r["entries"]]

    def entry(self, bank, entry_id) -> EntryInfo:
        return EntryInfo.from_wire(self._call(keys.bank_key(bank, "entry"), {"id": entry_id})["entry"])

    def servers(self, timeout: float | None = None) -> list[str]:
        """Ids of the memd servers whose liveliness token is visible (waits up to ``timeout``
        for a first one, since a fresh session may not have heard of any yet)."""
        t = self.timeout if timeout is None else float(timeout)
        deadline = time.monotonic() + t
        while True:
            out: list[str] = []
            if self.session is not None:
                remaining = max(deadline - time.monotonic(), 0.001)
                for reply in self.session.liveliness().get(keys.memd_liveliness_wildcard(), timeout=remaining):
                    if reply.ok is not None:
                        out.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
            if out or time.monotonic() >= deadline:
                return sorted(out)
            time.sleep(0.01)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._own_session and self.session is not None:
            self.session.close()


def _f32(x) -> np.ndarray:
    """Arrays go out as float32 (what the bank stores); refuse what cannot be an array."""
    arr = np.asarray(x)
    if arr.dtype.kind not in "fiu":
        raise MemoryRejected(ErrorCode.BAD_REQUEST, f"array of dtype {arr.dtype} is not numeric")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _ids(ids) -> list[int]:
    if isinstance(ids, np.ndarray):
        return ids.astype(np.int64).tolist()
    return [int(i) if isinstance(i, (np.integer,)) else i for i in ids]
