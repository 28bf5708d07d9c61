"""MemoryClient: the thin Zenoh client of ``skillmemo-memd``, shared by the CLI and the robots.

It implements :class:`skillmemo.protocol.interface.Memory`, so code written against the
in-process ``LocalMemory`` (``open_memory("local")``) runs unchanged over the network.

* Every call has a deadline (``timeout`` seconds, per client and overridable per call by the
  keyword-only ``timeout=`` every method takes, validated as :class:`LocalMemory` does).  No
  reply by then, or no server at all, raises :class:`MemoryUnavailable`; the caller decides
  how to degrade (the policy falls back to its own gating for that chunk).  The deadline holds
  whatever the server does, frozen included: a short call goes out with
  ``CongestionControl.DROP`` (a full send queue drops it instead of blocking the caller for
  seconds), and any send that could still block (a fragmented payload, or a long call sent with
  ``BLOCK`` so that bulk work is never dropped) runs on a sender thread the caller waits for only
  until its deadline (see :data:`BLOCK_FROM_S`).  Each request carries its remaining time
  (``deadline_ms``, with ``sent_at``), so memd drops it, rather than doing stale work, if it is
  still queued when the caller has given up.
* Inserts are exactly once: each carries a ``request_id`` (a fresh one per call unless the
  caller passes its own), so the client's own re-send after a lost reply, and a caller's retry
  with the same id, are answered with the original ids.
* A refusal raises :class:`MemoryRejected` with the server's code and message.
* A request larger than the session carries is refused before it is sent, with
  ``payload_too_large`` naming its size and the limit (:attr:`MemoryClient.max_message_bytes`:
  64 MB on zenoh's ordinary transport; about 40 KB on the low-latency one, which does not
  fragment and whose link an oversized message would break; see :mod:`.session`).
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
import uuid
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Sequence

import msgspec
import numpy as np
import zenoh

from . import codec, limits, wire
from . import keys as _keys  # (``keys`` is also the name of insert's parameter)
from .errors import ErrorCode, MemoryRejected, MemoryUnavailable
from .interface import Memory, RetrievalRequest, check_timeout
from .schema import (
    DEADLINE_MS,
    SENT_AT,
    BankSchema,
    EntryInfo,
    PruneCriteria,
    PruneReport,
    Provenance,
    RetrievalResult,
    check_request_id,
)
from .session import DEFAULT_ENDPOINT, ZenohArgs

log = logging.getLogger("skillmemo.client")

# How a query leaves, so that no call waits past its deadline, whatever the server does:
#
# * a call with a short deadline (< BLOCK_FROM_S) goes out with CongestionControl.DROP: with the
#   send queue full (a frozen or overloaded server) Zenoh drops it rather than blocking, for at
#   most ``wait_before_drop`` (1 ms) if it fits one batch (INLINE_SEND_BYTES), so it is sent from
#   the calling thread; a larger, fragmented one may be held up to
#   ``max_wait_before_drop_fragments`` (50 ms), so a sender thread sends it and the caller
#   waits for that thread only until its deadline;
# * a call with a long deadline (bulk work: imports, exports, admin) goes out with BLOCK, so a
#   busy link never drops it, always from a sender thread (BLOCK may hold a send for
#   ``wait_before_close``, 5 s), again waited for only until the deadline.
#
# A request the sender reaches after its caller's deadline is not sent at all.  Zenoh's own
# query timer ends a query about 1 ms after its timeout (more on a loaded machine), so queries
# are given their remaining time minus TIMER_LEAD_S, and the call ends at its deadline.
INLINE_SEND_BYTES = 48 * 1024
TIMER_LEAD_S = 0.001
BLOCK_FROM_S = 0.5
SENDER_THREADS = 2
_DROP = zenoh.CongestionControl.DROP
_BLOCK = zenoh.CongestionControl.BLOCK


class MemoryClient(Memory):
    remote = True

    def __init__(
        self,
        connect: str | Sequence[str] | None = None,
        *,
        mode: str = "client",
        zenoh_args: ZenohArgs | None = None,
        timeout: float = 1.0,
        session: zenoh.Session | None = None,
        max_message_bytes: int | None = None,
    ):
        """Open a session (or borrow ``session``).  ``connect`` defaults to tcp/127.0.0.1:7447.

        ``max_message_bytes`` is the largest request this client sends; by default what the
        session's transport carries (``zenoh_args.max_message_bytes()``), or
        ``limits.MAX_PAYLOAD_BYTES`` for a borrowed ``session`` (pass
        ``limits.LOW_LATENCY_MAX_PAYLOAD_BYTES`` for a borrowed low-latency one)."""
        if not (isinstance(timeout, (int, float)) and timeout > 0):
            raise ValueError(f"timeout={timeout!r} must be a positive number of seconds")
        if max_message_bytes is not None and not (
                type(max_message_bytes) is int and 0 < max_message_bytes <= limits.MAX_PAYLOAD_BYTES):
            raise ValueError(f"max_message_bytes={max_message_bytes!r} must be an int in 1..{limits.MAX_PAYLOAD_BYTES}")
        self.timeout = float(timeout)
        self._own_session = session is None
        self._closed = False
        self._connected = threading.Event()
        self._sender: ThreadPoolExecutor | None = None  # started on the first large request
        self._sender_lock = threading.Lock()
        self._keys: dict[str, str] = {}  # bank -> its retrieve key expression, built once
        self.session: zenoh.Session | None = session
        self.max_message_bytes = limits.MAX_PAYLOAD_BYTES
        if session is None:
            if zenoh_args is None:
                eps = [connect] if isinstance(connect, str) else list(connect or [DEFAULT_ENDPOINT])
                zenoh_args = ZenohArgs(mode=mode, connect=eps)
            self._zargs = zenoh_args
            if max_message_bytes is None:
                max_message_bytes = zenoh_args.max_message_bytes()
            try:
                self.session = zenoh_args.open()
            except zenoh.ZError as exc:
                # Client mode cannot open without a router: keep trying in the background and
                # answer MemoryUnavailable meanwhile, so a robot may start before its memd.
                log.warning("memory server not reachable yet (%s); retrying in the background", exc)
                self._opener = threading.Thread(target=self._open_loop, name="skillmemo-client-open", daemon=True)
                self._opener.start()
        if max_message_bytes is not None:
            self.max_message_bytes = max_message_bytes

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
    def _deadline(self, timeout) -> float:
        """The per-call timeout: validated exactly as LocalMemory validates it, else the default."""
        t = check_timeout(timeout)
        return self.timeout if t is None else t

    def _ready(self, t: float, deadline: float) -> None:
        if self._closed:
            raise MemoryRejected(ErrorCode.CLOSED, "client is closed")
        if self.session is None and not self._connected.wait(max(deadline - time.monotonic(), 0.0)):
            raise MemoryUnavailable(f"not connected to a skillmemo-memd within {t * 1e3:.0f} ms (retrying in the background)")

    def _encode(self, msg: dict | wire.Request | None, remaining: float | None = None) -> bytes:
        """The request on the wire (a typed message, or a map for the generic codec); with
        ``remaining`` (seconds) its ``deadline_ms``.  Refused if larger than the protocol allows
        (``too_large``) or than this session's transport carries (``payload_too_large``)."""
        try:
            if isinstance(msg, wire.Request):
                if remaining is not None:
                    msg.deadline_ms, msg.sent_at = max(remaining, 1e-3) * 1e3, time.time()
                payload = wire.encode(msg)
            else:
                body = dict(msg or {})
                if remaining is not None:
                    body[DEADLINE_MS] = max(remaining, 1e-3) * 1e3
                    body[SENT_AT] = time.time()
                payload = codec.encode(body)
        except TypeError as exc:  # an argument msgpack cannot carry
            raise MemoryRejected(ErrorCode.BAD_REQUEST, f"request does not encode: {exc}") from None
        n = len(payload)
        if n > self.max_message_bytes:
            if n > limits.MAX_PAYLOAD_BYTES:
                raise MemoryRejected(ErrorCode.TOO_LARGE, f"request of {n} bytes exceeds {limits.MAX_PAYLOAD_BYTES}")
            raise MemoryRejected(ErrorCode.PAYLOAD_TOO_LARGE, f"request of {n} bytes exceeds this session's message limit of "
                                 f"{self.max_message_bytes} bytes (zenoh's low-latency transport does not fragment): "
                                 "not sent; split it into smaller requests")
        return payload

    def _query(self, key: str, payload: bytes, remaining: float, cc: zenoh.CongestionControl):
        try:
            return self.session.get(key, payload=payload, timeout=max(remaining - TIMER_LEAD_S, 0.001), congestion_control=cc)
        except zenoh.ZError as exc:
            raise MemoryUnavailable(f"cannot query {key}: {exc}") from exc

    def _get(self, key: str, payload: bytes, deadline: float, t: float):
        """Send one query ending at ``deadline`` (monotonic); returns its reply handler.

        Sent from this thread only when that cannot block (a short deadline and one Zenoh
        batch); otherwise through the sender threads, waited for only until the deadline."""
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise MemoryUnavailable(f"no skillmemo-memd answered {key} within {t * 1e3:.0f} ms")
        cc = _DROP if t < BLOCK_FROM_S else _BLOCK
        if cc is _DROP and len(payload) <= INLINE_SEND_BYTES:
            return self._query(key, payload, remaining, cc)
        with self._sender_lock:
            if self._closed:
                raise MemoryRejected(ErrorCode.CLOSED, "client is closed")
            if self._sender is None:
                self._sender = ThreadPoolExecutor(SENDER_THREADS, thread_name_prefix="skillmemo-client-send")
            fut = self._sender.submit(self._send_late, key, payload, deadline, cc)
        try:
            handle = fut.result(timeout=remaining)
        except FutureTimeout:
            fut.cancel()
            raise MemoryUnavailable(f"no skillmemo-memd answered {key} within {t * 1e3:.0f} ms "
                                    "(the request could not be sent in time)") from None
        if handle is None:
            raise MemoryUnavailable(f"no skillmemo-memd answered {key} within {t * 1e3:.0f} ms")
        return handle

    def _send_late(self, key: str, payload: bytes, deadline: float, cc: zenoh.CongestionControl):
        remaining = deadline - time.monotonic()
        if remaining <= 0 or self._closed:
            return None  # the caller has given up: do not load the server with it
        return self._query(key, payload, remaining, cc)

    @staticmethod
    def _answer(key: str, replies, t: float, json_reply: bool = False, reply_type: type | None = None):
        """(True, decoded reply) for the first reply, or (False, None) when there was none;
        ``reply_type`` a typed reply of :mod:`~skillmemo.protocol.wire`, else a map.
        A server refusal raises MemoryRejected; Zenoh's timeout MemoryUnavailable."""
        for reply in replies:
            if reply.ok is not None:
                data = reply.ok.payload.to_bytes()
                if json_reply:
                    return True, json.loads(data)
                if reply_type is not None:
                    return True, wire.decode_reply(reply_type, data)
                try:
                    return True, codec.decode(data)
                except MemoryRejected as exc:
                    raise MemoryRejected(ErrorCode.INTERNAL, f"server reply does not decode: {exc.message}") from None
            err = reply.err.payload.to_bytes()
            if err.strip() == b"Timeout":
                # Zenoh's own answer when the deadline passes before a reply
                raise MemoryUnavailable(f"no skillmemo-memd answered {key} within {t * 1e3:.0f} ms")
            raise codec.decode_error(err)
        return False, None

    def _call(self, key: str, msg: dict | wire.Request | None, t: float, json_reply: bool = False,
              reply_type: type | None = None):
        """One request with ``t`` seconds (already validated) for the whole exchange."""
        deadline = time.monotonic() + t
        payload = self._encode(msg, t)  # refuse what does not encode before waiting for a connection
        self._ready(t, deadline)
        first = True
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            if not first or remaining < t - 0.001:  # tell the server the time that is really left
                payload = self._encode(msg, remaining)
            first = False
            answered, value = self._answer(key, self._get(key, payload, deadline, t), t, json_reply, reply_type)
            if answered:
                return value
            # No reply and the deadline not reached: Zenoh had no route to a server (not
            # connected yet, or its declarations not propagated), or the server went away
            # before answering.  Send again until the deadline; an insert goes with the same
            # request_id, so a re-send of one that was stored gets the original ids.
            time.sleep(min(0.002, max(deadline - time.monotonic(), 0.0)))
        raise MemoryUnavailable(f"no skillmemo-memd answered {key} within {t * 1e3:.0f} ms")

    # ------------------------------------------------------------------ Memory
    def create_bank(self, schema: BankSchema, exist_ok: bool = False, *, timeout: float | None = None) -> BankSchema:
        t = self._deadline(timeout)
        if not isinstance(schema, BankSchema):
            raise MemoryRejected(ErrorCode.BAD_REQUEST, f"create_bank needs a BankSchema, got {type(schema).__name__}")
        r = self._call(_keys.admin_key("create"), {"schema": schema.to_wire(), "exist_ok": bool(exist_ok)}, t)
        return BankSchema.from_wire(r["schema"])

    def list_banks(self, *, timeout: float | None = None) -> list[BankSchema]:
        t = self._deadline(timeout)
        return [BankSchema.from_wire(s) for s in self._call(_keys.admin_key("banks"), {}, t)["banks"]]

    def insert(self, bank, keys, values, provenance, feature_space, *, request_id: str | None = None,
               timeout: float | None = None) -> list[int]:
        t = self._deadline(timeout)
        rid = uuid.uuid4().hex if request_id is None else check_request_id(request_id)
        key = _keys.bank_key(bank, "insert")
        if isinstance(provenance, Provenance):
            prov = _prov(provenance)
        elif isinstance(provenance, (list, tuple)) and all(isinstance(p, Provenance) for p in provenance):
            prov = [_prov(p) for p in provenance]
        else:
            raise MemoryRejected(ErrorCode.BAD_REQUEST, "provenance must be Provenance records")
        msg = wire.InsertRequest(v=wire.SCHEMA_VERSION, keys=_arr(keys, "keys"), values=_arr(values, "values"), prov=prov,
                                 feature_space=_plain(feature_space), request_id=rid)
        return wire.ndarray(self._call(key, msg, t, reply_type=wire.InsertReply).ids, "ids").tolist()

    def retrieve(self, bank, queries, top_n, feature_space, delta=None, *, timeout: float | None = None) -> list[RetrievalResult]:
        t = self._deadline(timeout)
        key = (self._keys.get(bank) if type(bank) is str else None) or self._retrieve_key(bank)
        r = self._call(key, _retrieve_msg(queries, top_n, feature_space, delta), t, reply_type=wire.RetrieveReply)
        return [wire.result(x) for x in r.results]

    def _retrieve_key(self, bank) -> str:
        key = _keys.bank_key(bank, "retrieve")  # refuses a bad name
        if len(self._keys) < 1024:
            self._keys[bank] = key
        return key

    def retrieve_many(self, requests, *, timeout: float | None = None) -> list[list[RetrievalResult] | MemoryRejected]:
        """Send every request at once (memd answers a backlog with one search per group), then
        collect the replies; ``timeout`` bounds the whole batch.  A refusal of one request is
        returned in its slot; no answer by the deadline raises MemoryUnavailable."""
        t = self._deadline(timeout)
        if not isinstance(requests, (list, tuple)) or not all(isinstance(r, RetrievalRequest) for r in requests):
            raise MemoryRejected(ErrorCode.BAD_REQUEST, "retrieve_many needs a list of RetrievalRequest")
        deadline = time.monotonic() + t
        out: list = [None] * len(requests)
        todo: dict[int, tuple[str, wire.RetrieveRequest]] = {}
        for i, r in enumerate(requests):
            try:
                key = _keys.bank_key(r.bank, "retrieve")
                msg = _retrieve_msg(r.queries, r.top_n, r.feature_space, r.delta)
                self._encode(msg)  # refused in its slot if it does not encode
                todo[i] = (key, msg)
            except MemoryRejected as exc:
                out[i] = exc
        self._ready(t, deadline)
        while todo:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise MemoryUnavailable(f"no skillmemo-memd answered {len(todo)} of {len(requests)} retrievals within {t * 1e3:.0f} ms")
            handles = {i: self._get(key, self._encode(msg, deadline - time.monotonic()), deadline, t)
                       for i, (key, msg) in todo.items()}  # all in flight
            for i, replies in handles.items():
                try:
                    answered, value = self._answer(todo[i][0], replies, t, reply_type=wire.RetrieveReply)
                except MemoryRejected as exc:
                    out[i], answered = exc, True
                else:
                    if answered:
                        out[i] = [wire.result(x) for x in value.results]
                if answered:
                    del todo[i]
            if todo:  # no route yet for some: as in _call, retry until the deadline
                time.sleep(min(0.002, max(deadline - time.monotonic(), 0.0)))
        return out

    def feedback(self, bank, ids, success, *, request_id: str | None = None, timeout: float | None = None) -> int:
        t = self._deadline(timeout)
        rid = uuid.uuid4().hex if request_id is None else check_request_id(request_id)
        return int(self._call(_keys.bank_key(bank, "feedback"), {"ids": _ids(ids), "success": success, "request_id": rid}, t)["found"])

    def prune(self, bank, criteria, dry_run=False, *, timeout: float | None = None) -> PruneReport:
        t = self._deadline(timeout)
        key = _keys.bank_key(bank, "prune")
        if not isinstance(criteria, PruneCriteria):
            raise MemoryRejected(ErrorCode.BAD_REQUEST, f"prune needs PruneCriteria, got {type(criteria).__name__}")
        return PruneReport.from_wire(self._call(key, {"criteria": criteria.to_wire(), "dry_run": bool(dry_run)}, t))

    def delete(self, bank, ids, *, timeout: float | None = None) -> int:
        t = self._deadline(timeout)
        return int(self._call(_keys.bank_key(bank, "delete"), {"ids": _ids(ids)}, t)["deleted"])

    def stats(self, bank=None, *, timeout: float | None = None) -> dict:
        t = self._deadline(timeout)
        if bank is None:
            st = self._call(_keys.admin_key("stats"), {}, t, json_reply=True)
            st.pop("server", None)
            return st
        return self._call(_keys.bank_key(bank, "stats"), {}, t, json_reply=True)

    def server_stats(self, *, timeout: float | None = None) -> dict:
        """Stats of every bank plus the server's own block (id, queries handled, queue depth)."""
        return self._call(_keys.admin_key("stats"), {}, self._deadline(timeout), json_reply=True)

    def entries(self, bank, offset=0, limit=100, with_arrays=False, *, timeout: float | None = None) -> list[EntryInfo]:
        t = self._deadline(timeout)
        r = self._call(_keys.bank_key(bank, "entries"), {"offset": offset, "limit": limit, "with_arrays": bool(with_arrays)}, t)
        return [EntryInfo.from_wire(e) for e in r["entries"]]

    def entry(self, bank, entry_id, *, timeout: float | None = None) -> EntryInfo:
        t = self._deadline(timeout)
        return EntryInfo.from_wire(self._call(_keys.bank_key(bank, "entry"), {"id": entry_id}, t)["entry"])

    def servers(self, timeout: float | None = None) -> list[str]:
        """Ids of the memd servers whose liveliness token is visible (waits up to ``timeout``
        for a first one, since a fresh session may not have heard of any yet)."""
        t = self._deadline(timeout)
        deadline = time.monotonic() + t
        while True:
            out: list[str] = []
            if self.session is not None:
                remaining = max(deadline - time.monotonic(), 0.001)
                for reply in self.session.liveliness().get(_keys.memd_liveliness_wildcard(), timeout=remaining):
                    if reply.ok is not None:
                        out.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
            if out or time.monotonic() >= deadline:
                return sorted(out)
            time.sleep(0.01)

    def close(self) -> None:
        if self._closed:
            return
        with self._sender_lock:
            self._closed = True
            sender, self._sender = self._sender, None
        if sender is not None:
            sender.shutdown(wait=True, cancel_futures=True)  # a send in progress ends within its deadline
        if self._own_session and self.session is not None:
            self.session.close()


def _f32(x, what: str) -> np.ndarray:
    """Arrays go out as float32 (what the bank stores); refuse what cannot be a numeric array,
    with the bank's own message."""
    try:
        arr = np.asarray(x)
    except (ValueError, TypeError) as exc:
        raise MemoryRejected(ErrorCode.BAD_REQUEST, f"{what} is not an array: {exc}") from None
    if arr.dtype.kind not in "fiu":
        raise MemoryRejected(ErrorCode.BAD_REQUEST, f"{what} must be numeric, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _arr(x, what: str) -> msgspec.msgpack.Ext:
    return wire.array(x if type(x) is np.ndarray and x.dtype == np.float32 and x.flags.c_contiguous else _f32(x, what))


def _plain(x):
    """A numpy scalar as its Python value (what the generic codec did); anything else as it is."""
    return x.item() if isinstance(x, np.generic) else x


def _prov(p: Provenance) -> wire.ProvenanceWire:
    return wire.ProvenanceWire(p.robot_id, p.task, p.episode, p.created)


def _retrieve_msg(queries, top_n, feature_space, delta) -> wire.RetrieveRequest:
    # top_n, feature_space and delta travel as given: the server validates them
    return wire.RetrieveRequest(v=wire.SCHEMA_VERSION, q=_arr(queries, "queries"), top_n=_plain(top_n),
                                feature_space=_plain(feature_space), delta=_plain(delta))


def _ids(ids):
    """An id list as a wire list; anything else goes as it is, for the server to refuse."""
    if isinstance(ids, np.ndarray):
        return ids.tolist()
    if isinstance(ids, (list, tuple)):
        return [int(i) if isinstance(i, np.integer) else i for i in ids]
    return ids
