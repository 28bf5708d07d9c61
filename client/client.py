"""MemoryClient: the thin Zenoh client of ``skillmemo-memd``, shared by the CLI and the robots.

It implements :class:`skillmemo.protocol.interface.Memory`, so code written against the
in-process ``LocalMemory`` (``open_memory("local")``) runs unchanged over the network.

* Every call has a deadline (``timeout`` seconds, per client and overridable per call by the
  keyword-only ``timeout=`` every method takes, validated as :class:`LocalMemory` does).  No
  reply by then, or no server at all, raises :class:`MemoryUnavailable`; the caller decides
  how to degrade (the policy falls back to its own gating for that chunk).  The deadline holds
  whatever the server does, frozen included: the client's :class:`~.transport.Transport` (the
  one ShardedMemory uses too) sends a short call with ``CongestionControl.DROP`` and a long one
  with ``BLOCK``, from a sender thread waited for only until the deadline whenever the send
  could block.  Each request carries its remaining time (``deadline_ms``, with ``sent_at``), so
  memd drops it, rather than doing stale work, if it is still queued when the caller has given up.
* Every request and reply is a typed message of :mod:`~skillmemo.protocol.wire`.  A retrieval
  goes in one pass (:meth:`~.transport.Transport.retrieve`): this client names the bank's key
  and the deadline, the transport builds the request from the caller's arrays, sends it and
  gives back the decoded results.
* Inserts are exactly once: each carries a ``request_id`` (a fresh one per call unless the
  caller passes its own), so the client's own re-send after a lost reply, and a caller's retry
  with the same id, are answered with the original ids.
* A refusal raises :class:`MemoryRejected` with the server's code and message.
* No message is larger than :attr:`MemoryClient.max_message_bytes` (8 MB on zenoh's ordinary
  transport, ``limits.MAX_PAYLOAD_BYTES``; about 40 KB on the low-latency one, which does not
  fragment and whose link an oversized message would break; see :mod:`.session`).  An insert or
  a retrieval of several queries that does not fit is split into consecutive requests by the
  transport (:meth:`~.transport.Transport.insert_requests`, :meth:`~.transport.Transport.retrieve_requests`):
  a split insert is several exactly-once commits under ids derived from its request id, and
  returns every row's id in order; a split retrieval joins its results in query order.  One entry
  or one query that alone does not fit is refused with ``payload_too_large`` naming its size and
  the limit.
* The session reconnects on its own: Zenoh retries the connect endpoints in the background
  (``connect/exit_on_failure`` is off), so a client opened before memd, or across a memd
  restart, starts working as soon as the server is back.

Example (with ``skillmemo-memd`` running on the default endpoint)::

    from skillmemo.client.client import MemoryClient
    with MemoryClient(connect="tcp/127.0.0.1:7447", timeout=0.05) as mem:
        print(mem.list_banks())
"""

from __future__ import annotations

import time
import uuid
from typing import Sequence

import zenoh

from skillmemo.protocol import wire
from skillmemo.protocol import keys as _keys  # (``keys`` is also the name of insert's parameter)
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable
from skillmemo.protocol.interface import Memory, RetrievalRequest
from skillmemo.protocol.schema import BankSchema, EntryInfo, PruneCriteria, PruneReport, RetrievalResult, check_request_id
from .session import ZenohArgs
from .transport import OverTransport, Transport


class MemoryClient(OverTransport, Memory):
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
        self.transport = Transport(connect, mode=mode, zenoh_args=zenoh_args, timeout=timeout, session=session,
                                   max_message_bytes=max_message_bytes)
        self._keys: dict[str, str] = {}  # bank -> its retrieve key expression, built once
        self._schemas: dict[str, BankSchema] = {}  # bank -> its schema, fetched when a batch must be split

    @property
    def zenoh_args(self) -> ZenohArgs | None:
        """How the session was opened (None for a borrowed one)."""
        return self.transport.zenoh_args

    def _call(self, key: str, msg: wire.Request, reply_type: type, timeout) -> object:
        return self.transport.call(key, msg, reply_type, self.transport.timeout_of(timeout))

    # ------------------------------------------------------------------ Memory
    def create_bank(self, schema: BankSchema, exist_ok: bool = False, *, timeout: float | None = None) -> BankSchema:
        self.transport.timeout_of(timeout)
        if not isinstance(schema, BankSchema):
            raise MemoryRejected(ErrorCode.BAD_REQUEST, f"create_bank needs a BankSchema, got {type(schema).__name__}")
        msg = wire.CreateRequest(v=wire.SCHEMA_VERSION, schema=wire.schema_wire(schema), exist_ok=bool(exist_ok))
        return wire.schema(self._call(_keys.admin_key("create"), msg, wire.SchemaReply, timeout).schema)

    def list_banks(self, *, timeout: float | None = None) -> list[BankSchema]:
        return [wire.schema(s) for s in self._call(_keys.admin_key("banks"), wire.empty(), wire.BanksReply, timeout).banks]

    def _schema_of(self, bank: str, deadline: float):
        """``schema_of`` for the transport's splitting: the bank's schema (its stats' ``schema``,
        fetched once per bank within ``deadline``; memd refuses an unknown bank with its own message)."""
        def get() -> BankSchema:
            if bank not in self._schemas:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise MemoryUnavailable(f"no skillmemo-memd answered {bank!r}'s schema in time (needed to split the batch)")
                schema = BankSchema.from_wire(self._call(_keys.bank_key(bank, "stats"), wire.empty(), wire.Stats, remaining)["schema"])
                if len(self._schemas) < 1024:
                    self._schemas[bank] = schema
                return schema
            return self._schemas[bank]
        return get

    def insert(self, bank, keys, values, provenance, feature_space, *, request_id: str | None = None,
               timeout: float | None = None) -> list[int]:
        """As :meth:`Memory.insert`; a batch larger than one message goes as several exactly-once
        inserts, one after the other (see :mod:`.transport`): a failure part-way says how many are
        committed, and a retry of the whole call with the same ``request_id`` completes it."""
        t = self.transport.timeout_of(timeout)
        deadline = time.monotonic() + t
        rid = uuid.uuid4().hex if request_id is None else check_request_id(request_id)
        key = _keys.bank_key(bank, "insert")
        msgs = self.transport.insert_requests(keys, values, provenance, feature_space, rid, self._schema_of(bank, deadline))
        return self.transport.insert_pieces(key, msgs, t, deadline)

    def retrieve(self, bank, queries, top_n, feature_space, delta=None, *, timeout: float | None = None) -> list[RetrievalResult]:
        t = self.transport.timeout_of(timeout)
        key = (self._keys.get(bank) if type(bank) is str else None) or self._retrieve_key(bank)
        deadline = time.monotonic() + t
        return self.transport.retrieve(key, queries, top_n, feature_space, delta, self._schema_of(bank, deadline), t, deadline)

    def _retrieve_key(self, bank) -> str:
        key = _keys.bank_key(bank, "retrieve")  # refuses a bad name
        if len(self._keys) < 1024:
            self._keys[bank] = key
        return key

    def retrieve_many(self, requests, *, timeout: float | None = None) -> list[list[RetrievalResult] | MemoryRejected]:
        """Send every request at once (memd answers a backlog with one search per group), then
        collect the replies; ``timeout`` bounds the whole batch.  A refusal of one request is
        returned in its slot; no answer by the deadline raises MemoryUnavailable.  A request too
        large for one message goes as several (see :meth:`retrieve`), joined in its slot."""
        tr = self.transport
        t = tr.timeout_of(timeout)
        if not isinstance(requests, (list, tuple)) or not all(isinstance(r, RetrievalRequest) for r in requests):
            raise MemoryRejected(ErrorCode.BAD_REQUEST, "retrieve_many needs a list of RetrievalRequest")
        deadline = time.monotonic() + t
        parts: list = []  # per request: [(key, message), ...] for its pieces, or the refusal it gets
        for r in requests:
            try:
                key = _keys.bank_key(r.bank, "retrieve")
                msgs = tr.retrieve_requests(r.queries, r.top_n, r.feature_space, r.delta, None, self._schema_of(r.bank, deadline))
                for m in msgs:
                    tr.encode(m)  # refused in its slot if it does not encode
                parts.append([(key, m) for m in msgs])
            except MemoryRejected as exc:
                parts.append(exc)
        return tr.retrieve_pieces(parts, t, deadline)

    def feedback(self, bank, ids, success, *, request_id: str | None = None, timeout: float | None = None) -> int:
        rid = uuid.uuid4().hex if request_id is None else check_request_id(request_id)
        msg = wire.FeedbackRequest(v=wire.SCHEMA_VERSION, ids=wire.id_list(ids), success=success, request_id=rid)
        return self._call(_keys.bank_key(bank, "feedback"), msg, wire.FoundReply, timeout).found

    def prune(self, bank, criteria, dry_run=False, *, timeout: float | None = None) -> PruneReport:
        self.transport.timeout_of(timeout)
        key = _keys.bank_key(bank, "prune")
        if not isinstance(criteria, PruneCriteria):
            raise MemoryRejected(ErrorCode.BAD_REQUEST, f"prune needs PruneCriteria, got {type(criteria).__name__}")
        msg = wire.PruneRequest(v=wire.SCHEMA_VERSION, criteria=wire.criteria_wire(criteria), dry_run=bool(dry_run))
        return wire.report(self._call(key, msg, wire.PruneReply, timeout))

    def delete(self, bank, ids, *, timeout: float | None = None) -> int:
        msg = wire.DeleteRequest(v=wire.SCHEMA_VERSION, ids=wire.id_list(ids))
        return self._call(_keys.bank_key(bank, "delete"), msg, wire.DeletedReply, timeout).deleted

    def stats(self, bank=None, *, timeout: float | None = None) -> dict:
        if bank is None:
            st = self._call(_keys.admin_key("stats"), wire.empty(), wire.Stats, timeout)
            st.pop("server", None)
            return st
        return self._call(_keys.bank_key(bank, "stats"), wire.empty(), wire.Stats, timeout)

    def server_stats(self, *, timeout: float | None = None) -> dict:
        """Stats of every bank plus the server's own block (id, queries handled, queue depth)."""
        return self._call(_keys.admin_key("stats"), wire.empty(), wire.Stats, timeout)

    def entries(self, bank, offset=0, limit=100, with_arrays=False, *, timeout: float | None = None) -> list[EntryInfo]:
        msg = wire.EntriesRequest(v=wire.SCHEMA_VERSION, offset=wire.plain(offset), limit=wire.plain(limit),
                                  with_arrays=bool(with_arrays))
        return [wire.entry(e) for e in self._call(_keys.bank_key(bank, "entries"), msg, wire.EntriesReply, timeout).entries]

    def entry(self, bank, entry_id, *, timeout: float | None = None) -> EntryInfo:
        msg = wire.EntryRequest(v=wire.SCHEMA_VERSION, id=wire.plain(entry_id))
        return wire.entry(self._call(_keys.bank_key(bank, "entry"), msg, wire.EntryReply, timeout).entry)

    def servers(self, timeout: float | None = None) -> list[str]:
        """Ids of the memd servers whose liveliness token is visible (waits up to ``timeout``
        for a first one, since a fresh session may not have heard of any yet)."""
        t = self.transport.timeout_of(timeout)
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
        self.transport.close()
