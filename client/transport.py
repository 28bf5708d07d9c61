"""The one transport under both memory clients: encode, send with the right congestion control,
wait with a deadline, decode.

:class:`~skillmemo.client.client.MemoryClient` (one memd) and
:class:`~skillmemo.client.sharded.ShardedMemory` (a bank over several memd shards) each hold
one :class:`Transport`; :class:`~skillmemo.memory_server.process.MemdProcess` probes a starting
memd with one.  A call is a typed request of :mod:`~skillmemo.protocol.wire` and a reply type:

    t = Transport("tcp/127.0.0.1:7447", timeout=0.1)
    banks = t.call(keys.admin_key("banks"), wire.EmptyRequest(v=wire.SCHEMA_VERSION), wire.BanksReply)

How a query leaves, so that no call waits past its deadline, whatever the server does:

* a call with a short deadline (< :data:`BLOCK_FROM_S`) goes out with ``CongestionControl.DROP``:
  with the send queue full (a frozen or overloaded server) Zenoh drops it rather than blocking,
  for at most ``wait_before_drop`` (1 ms) if it fits one batch (:data:`INLINE_SEND_BYTES`), so it
  is sent from the calling thread; a larger, fragmented one may be held up to
  ``max_wait_before_drop_fragments`` (50 ms), so a sender thread sends it and the caller waits
  for that thread only until its deadline;
* a call with a long deadline (bulk work: inserts of many rows, imports, admin) goes out with
  ``BLOCK``, so a busy link never drops it, always from a sender thread (BLOCK may hold a send
  for ``wait_before_close``, 5 s), again waited for only until the deadline.

A request the sender reaches after its caller's deadline is not sent at all.  Zenoh's own query
timer ends a query about 1 ms after its timeout (more on a loaded machine), so queries are given
their remaining time minus :data:`TIMER_LEAD_S`, and the call ends at its deadline.  Each request
carries its remaining time (``deadline_ms``, with ``sent_at``), so memd drops it, rather than
doing stale work, if it is still queued when the caller has given up.

``session.get`` per call, not a ``declare_querier`` per key: a querier fixes its timeout and
congestion control at declaration, while every call here has its own remaining time, and
bench/bench_memory.py measured no gain from it on the retrieval path (BENCHMARKS.md).

What does not fit one message is split here, for both clients (:meth:`Transport.insert_requests`,
:meth:`Transport.retrieve_requests`): no message is larger than ``max_message_bytes``
(``limits.MAX_PAYLOAD_BYTES``, 8 MB, on the ordinary transport), so that no single message makes
memd hold the GIL long enough to pass a small retrieval's budget (see limits.py).

* An insert whose request does not fit goes as consecutive requests of consecutive rows, each an
  exactly-once insert of its own with a request id derived from the caller's
  (:func:`piece_request_id`: the caller's own, then ``<id>.1``, ``<id>.2``, ...); the ids come
  back in row order.  The whole batch is first checked against the bank's schema, as the bank
  checks it (:meth:`~.schema.BankSchema.check_insert`), so a batch the bank would refuse is
  refused whole and nothing is sent.  A split insert is several commits: a crash, a lost reply or
  ``busy`` in the middle leaves a prefix of the pieces committed, and a retry of the whole call
  with the same request id (the error names it) stores exactly the pieces that were not.  The
  pieces depend only on the content and ``max_message_bytes``, so the retry must come from a
  client with the same limit (another split is refused ``request_id_reused``, nothing stored twice).
* A retrieval of several queries whose request, or whose reply (at most ``top_n`` ids,
  similarities and values per query, sized from the bank's schema), would not fit goes as
  consecutive requests of consecutive queries, all in flight at once, after the whole batch was
  checked as the bank checks it (:meth:`~.schema.BankSchema.check_queries`); the results are
  joined in query order.
* One entry or one query that alone does not fit is not split: the entry's insert is refused
  ``payload_too_large`` naming its size and the limit, and memd refuses a query whose reply
  does not fit the same way.

The session reconnects on its own: Zenoh retries the connect endpoints in the background
(``connect/exit_on_failure`` is off), so a client opened before memd, or across a memd restart,
starts working as soon as the server is back; a session that cannot open at all (client mode
without a router) is retried here in the background, and calls answer ``MemoryUnavailable``
meanwhile.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Callable, Sequence

import msgspec
import numpy as np
import zenoh

from skillmemo.protocol import limits, wire
from skillmemo.protocol.config import is_int
from skillmemo.protocol.errors import ErrorCode, MemoryBusy, MemoryRejected, MemoryUnavailable
from skillmemo.protocol.interface import check_timeout
from skillmemo.protocol.schema import BankSchema, Provenance, RetrievalResult
from .session import DEFAULT_ENDPOINT, ZenohArgs

log = logging.getLogger("skillmemo.transport")

INLINE_SEND_BYTES = 48 * 1024
TIMER_LEAD_S = 0.001
BLOCK_FROM_S = 0.5
SENDER_THREADS = 2
RETRY_PAUSE_S = 0.002  # between re-sends of a query nobody answered (no route yet)
# Sizing a retrieval's reply before it is sent (wire.RetrieveReply, measured): per query about
# 110 bytes of field names and array headers beside its top_n x (8 B id + 4 B similarity + the
# L x N float32 values), and a few bytes of envelope; with room to spare.
RESULT_OVERHEAD_BYTES = 160
REPLY_OVERHEAD_BYTES = 64
REQUEST_OVERHEAD_BYTES = 512  # a retrieval's fields beside its queries (names, feature space, deadline)
_DROP = zenoh.CongestionControl.DROP
_BLOCK = zenoh.CongestionControl.BLOCK


class Transport:
    """One Zenoh session (opened here, or borrowed) and the deadline discipline of every call."""

    def __init__(
        self,
        connect: str | Sequence[str] | None = None,
        *,
        mode: str = "client",
        zenoh_args: ZenohArgs | None = None,
        timeout: float = 1.0,
        session: zenoh.Session | None = None,
        max_message_bytes: int | None = None,
        name: str = "skillmemo-memd",
    ):
        """Open a session (or borrow ``session``).  ``connect`` defaults to tcp/127.0.0.1:7447.

        ``timeout`` is the default deadline of a call, in seconds.  ``max_message_bytes`` is the
        largest request sent; by default what the session's transport carries
        (``zenoh_args.max_message_bytes()``), or ``limits.MAX_PAYLOAD_BYTES`` for a borrowed
        ``session``.  ``name`` is what errors call the other side."""
        if not (isinstance(timeout, (int, float)) and timeout > 0):
            raise ValueError(f"timeout={timeout!r} must be a positive number of seconds")
        if max_message_bytes is not None:
            check_message_bytes(max_message_bytes)
        self.timeout = float(timeout)
        self.name = name
        self.own_session = session is None
        self.closed = False
        self._connected = threading.Event()
        self._sender: ThreadPoolExecutor | None = None  # started on the first send that could block
        self._sender_lock = threading.Lock()
        self.session: zenoh.Session | None = session
        self.max_message_bytes = limits.MAX_PAYLOAD_BYTES
        self.zenoh_args = zenoh_args
        if session is None:
            if zenoh_args is None:
                eps = [connect] if isinstance(connect, str) else list(connect or [DEFAULT_ENDPOINT])
                zenoh_args = ZenohArgs(mode=mode, connect=eps)
            self.zenoh_args = zenoh_args
            if max_message_bytes is None:
                max_message_bytes = zenoh_args.max_message_bytes()
            try:
                self.session = zenoh_args.open()
            except zenoh.ZError as exc:
                # Client mode cannot open without a router: keep trying in the background and
                # answer MemoryUnavailable meanwhile, so a robot may start before its memd.
                log.warning("memory server not reachable yet (%s); retrying in the background", exc)
                threading.Thread(target=self._open_loop, name="skillmemo-transport-open", daemon=True).start()
        if max_message_bytes is not None:
            self.max_message_bytes = max_message_bytes

    def _open_loop(self) -> None:
        delay = 0.05
        while not self.closed and self.session is None:
            time.sleep(delay)
            try:
                s = self.zenoh_args.open()
            except zenoh.ZError:
                delay = min(delay * 2, self.zenoh_args.retry_max_ms / 1e3)
                continue
            if self.closed:
                s.close()
            else:
                self.session = s
                self._connected.set()
                log.info("memory transport connected")

    # ------------------------------------------------------------------ the parts of a call
    def timeout_of(self, timeout) -> float:
        """A call's timeout: validated as every Memory validates it, else the default."""
        t = check_timeout(timeout)
        return self.timeout if t is None else t

    def ready(self, t: float, deadline: float) -> None:
        """Wait (until ``deadline``, monotonic) for a session; refuse on a closed transport."""
        if self.closed:
            raise MemoryRejected(ErrorCode.CLOSED, "client is closed")
        if self.session is None and not self._connected.wait(max(deadline - time.monotonic(), 0.0)):
            raise MemoryUnavailable(f"not connected to a {self.name} within {t * 1e3:.0f} ms (retrying in the background)")

    def encode(self, msg: wire.Request, remaining: float | None = None) -> bytes:
        """The request on the wire; with ``remaining`` (seconds) its ``deadline_ms`` and
        ``sent_at``.  Refused if larger than the protocol allows (``too_large``) or than this
        session's transport carries (``payload_too_large``), or if a field does not encode."""
        if remaining is not None:
            msg.deadline_ms, msg.sent_at = max(remaining, 1e-3) * 1e3, time.time()
        try:
            payload = wire.encode(msg)
        except (TypeError, msgspec.EncodeError, OverflowError) as exc:  # an argument msgpack cannot carry
            raise MemoryRejected(ErrorCode.BAD_REQUEST, f"request does not encode: {exc}") from None
        n = len(payload)
        if n > self.max_message_bytes:
            if n > limits.MAX_PAYLOAD_BYTES:
                raise MemoryRejected(ErrorCode.TOO_LARGE, f"request of {n} bytes exceeds {limits.MAX_PAYLOAD_BYTES}")
            raise MemoryRejected(ErrorCode.PAYLOAD_TOO_LARGE, f"request of {n} bytes exceeds this session's message limit of "
                                 f"{self.max_message_bytes} bytes (zenoh's low-latency transport does not fragment): "
                                 "not sent; split it into smaller requests")
        return payload

    def _query(self, key: str, payload: bytes, remaining: float, cc: zenoh.CongestionControl, fanout: bool):
        kw = {"target": zenoh.QueryTarget.ALL, "consolidation": zenoh.ConsolidationMode.NONE} if fanout else {}
        try:
            return self.session.get(key, payload=payload, timeout=max(remaining - TIMER_LEAD_S, 0.001), congestion_control=cc, **kw)
        except zenoh.ZError as exc:
            raise MemoryUnavailable(f"cannot query {key}: {exc}") from exc

    def send(self, key: str, payload: bytes, deadline: float, t: float, fanout: bool = False):
        """Send one query ending at ``deadline`` (monotonic; ``t`` the call's whole timeout, which
        picks the congestion control); returns its reply handler, or None when it could not be
        sent by the deadline.  ``fanout``: every matching queryable answers (target ALL, no
        consolidation), as a sharded retrieval needs.

        Sent from this thread only when that cannot block (a short deadline and one Zenoh batch);
        otherwise through the sender threads, waited for only until the deadline."""
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return None
        cc = _DROP if t < BLOCK_FROM_S else _BLOCK
        if cc is _DROP and len(payload) <= INLINE_SEND_BYTES:
            return self._query(key, payload, remaining, cc, fanout)
        with self._sender_lock:
            if self.closed:
                raise MemoryRejected(ErrorCode.CLOSED, "client is closed")
            if self._sender is None:
                self._sender = ThreadPoolExecutor(SENDER_THREADS, thread_name_prefix="skillmemo-send")
            fut = self._sender.submit(self._send_late, key, payload, deadline, cc, fanout)
        try:
            return fut.result(timeout=remaining)
        except FutureTimeout:
            fut.cancel()
            return None

    def _send_late(self, key: str, payload: bytes, deadline: float, cc: zenoh.CongestionControl, fanout: bool):
        remaining = deadline - time.monotonic()
        if remaining <= 0 or self.closed:
            return None  # the caller has given up: do not load the server with it
        return self._query(key, payload, remaining, cc, fanout)

    def answer(self, key: str, replies, t: float, reply_type: type):
        """(True, decoded reply) for the first reply, or (False, None) when there was none.
        A server refusal raises MemoryRejected; Zenoh's timeout MemoryUnavailable."""
        for reply in replies:
            if reply.ok is not None:
                return True, wire.decode_reply(reply_type, reply.ok.payload.to_bytes())
            err = reply.err.payload.to_bytes()
            if err.strip() == b"Timeout":
                # Zenoh's own answer when the deadline passes before a reply
                raise MemoryUnavailable(f"no {self.name} answered {key} within {t * 1e3:.0f} ms")
            raise wire.decode_error(err)
        return False, None

    # ------------------------------------------------------------------ whole calls
    def call(self, key: str, msg: wire.Request, reply_type: type, t: float):
        """One request with ``t`` seconds (already validated) for the whole exchange; the decoded
        reply of type ``reply_type`` (a :class:`wire.Reply` type, or :class:`wire.Stats`)."""
        deadline = time.monotonic() + t
        payload = self.encode(msg, t)  # refuse what does not encode before waiting for a connection
        self.ready(t, deadline)
        first = True
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            if not first or remaining < t - 0.001:  # tell the server the time that is really left
                payload = self.encode(msg, remaining)
            first = False
            handle = self.send(key, payload, deadline, t)
            if handle is None:
                raise MemoryUnavailable(f"no {self.name} answered {key} within {t * 1e3:.0f} ms "
                                        "(the request could not be sent in time)")
            answered, value = self.answer(key, handle, t, reply_type)
            if answered:
                return value
            # No reply and the deadline not reached: Zenoh had no route to a server (not
            # connected yet, or its declarations not propagated), or the server went away
            # before answering.  Send again until the deadline; an insert goes with the same
            # request_id, so a re-send of one that was stored gets the original ids.
            time.sleep(min(RETRY_PAUSE_S, max(deadline - time.monotonic(), 0.0)))
        raise MemoryUnavailable(f"no {self.name} answered {key} within {t * 1e3:.0f} ms")

    # ------------------------------------------------------------------ batches that do not fit one message
    def size_of(self, msg: wire.Request) -> int:
        """The bytes ``msg`` takes on the wire as :meth:`call` sends it (with its deadline fields)."""
        d, s = msg.deadline_ms, msg.sent_at
        msg.deadline_ms, msg.sent_at = 1.0, 1.0  # floats are always 9 bytes: the size does not depend on them
        try:
            return len(wire.encode(msg))
        except (TypeError, msgspec.EncodeError, OverflowError) as exc:
            raise MemoryRejected(ErrorCode.BAD_REQUEST, f"request does not encode: {exc}") from None
        finally:
            msg.deadline_ms, msg.sent_at = d, s

    def insert_requests(self, keys, values, provenance, feature_space, request_id: str,
                        schema_of: Callable[[], BankSchema]) -> list[wire.InsertRequest]:
        """An insert as requests that each fit ``max_message_bytes``: the one request when it
        fits (``schema_of`` is not called); else, after the whole batch passed the bank's checks
        (``schema_of()`` gives the bank's schema), consecutive row ranges, piece ``i`` under
        :func:`piece_request_id` ``(request_id, i)``.  An entry that alone does not fit is
        refused ``payload_too_large`` (``too_large`` above ``limits.MAX_PAYLOAD_BYTES``)."""
        whole = wire.insert_request(keys, values, provenance, feature_space, request_id)
        n = self.size_of(whole)
        if n <= self.max_message_bytes:
            return [whole]
        k, v, provs = schema_of().check_insert(keys, values, provenance, feature_space)  # (B, d), (B, L, N)
        single = isinstance(provenance, Provenance)
        rows = k.shape[0]
        pieces = max(2, -(-n // self.max_message_bytes))
        while True:
            cuts = np.linspace(0, rows, min(pieces, rows) + 1).round().astype(int)  # (pieces + 1,) even row ranges
            msgs = [wire.insert_request(k[a:b], v[a:b], provenance if single else provs[a:b], feature_space,
                                        piece_request_id(request_id, i))
                    for i, (a, b) in enumerate(zip(cuts[:-1], cuts[1:]))]
            sizes = [self.size_of(m) for m in msgs]
            worst = max(sizes)
            if worst <= self.max_message_bytes:
                return msgs
            if pieces >= rows:  # one entry alone does not fit: refused, naming its size and the limit
                big = msgs[sizes.index(worst)]
                big.deadline_ms, big.sent_at = 1.0, 1.0
                self.encode(big)
            pieces = min(rows, max(pieces + 1, -(-pieces * worst // self.max_message_bytes)))

    def retrieve_requests(self, queries, top_n, feature_space, delta, ungated: bool | None,
                          schema_of: Callable[[], BankSchema]) -> list[wire.RetrieveRequest]:
        """A retrieval as requests that each fit ``max_message_bytes``, and whose replies fit it
        too: the one request for a single query, or when the request and the largest reply it
        can get fit; else, after the whole batch passed the bank's checks, consecutive query
        ranges (answered in that order).  ``schema_of()`` gives the bank's schema, and is called
        only for several queries whose reply could be too large for a bank of any shape."""
        q = wire.f32_array(queries, "queries")  # (Q, d) or (d,)
        whole = wire.retrieve_request(q, top_n, feature_space, delta, ungated)
        if q.ndim != 2 or q.shape[0] < 2 or not is_int(top_n) or not 1 <= top_n <= limits.MAX_TOP_N:
            return [whole]  # nothing to split (memd refuses what is wrong, with the bank's message)
        limit = self.max_message_bytes
        n_q = q.shape[0]
        per_query_req = 4 * q.shape[1]
        fits_req = REQUEST_OVERHEAD_BYTES + n_q * per_query_req <= limit
        worst_values = 4 * limits.MAX_SEGMENT_LEN * limits.MAX_EXPERTS
        if fits_req and reply_bytes(n_q, top_n, worst_values) <= limit:
            return [whole]
        schema = schema_of()
        per_query_reply = reply_bytes(1, top_n, 4 * schema.segment_len * schema.n_experts) - REPLY_OVERHEAD_BYTES
        if fits_req and REPLY_OVERHEAD_BYTES + n_q * per_query_reply <= limit:
            return [whole]
        schema.check_queries(q, top_n, feature_space, delta)  # refused whole, with the bank's message
        per_piece = max(1, min((limit - REQUEST_OVERHEAD_BYTES) // per_query_req, (limit - REPLY_OVERHEAD_BYTES) // per_query_reply))
        cuts = np.linspace(0, n_q, -(-n_q // per_piece) + 1).round().astype(int)  # even query ranges
        return [wire.retrieve_request(q[a:b], int(top_n), feature_space, delta, ungated) for a, b in zip(cuts[:-1], cuts[1:])]

    # ------------------------------------------------------------------ a retrieval, arrays to results
    def retrieve(self, key: str, queries, top_n, feature_space, delta, schema_of: Callable[[], BankSchema], t: float,
                 deadline: float) -> list[RetrievalResult]:
        """One retrieval in one pass, from the caller's arrays to its results: the request (or,
        for a batch too large for one message, its pieces: :meth:`retrieve_requests`) built,
        encoded, sent with the deadline and its reply decoded here; ``t`` seconds in all, ending
        at ``deadline`` (monotonic).  A refusal raises MemoryRejected, no answer MemoryUnavailable."""
        msgs = self.retrieve_requests(queries, top_n, feature_space, delta, None, schema_of)
        if len(msgs) == 1:
            return wire.results(self.call(key, msgs[0], wire.RetrieveReply, t))
        [res] = self.retrieve_pieces([[(key, m) for m in msgs]], t, deadline)  # all in flight at once, joined in order
        if isinstance(res, MemoryRejected):
            raise res
        return res

    def retrieve_pieces(self, parts: list, t: float, deadline: float) -> list[list[RetrievalResult] | MemoryRejected]:
        """Send every piece of every request at once and collect: per request its results (its
        pieces' joined in order) or the first refusal of one of its pieces.  ``parts``: per
        request ``[(key, RetrieveRequest), ...]``, or the refusal it already got."""
        out: list = [p if isinstance(p, MemoryRejected) else [None] * len(p) for p in parts]
        todo = {(i, j): km for i, p in enumerate(parts) if not isinstance(p, MemoryRejected) for j, km in enumerate(p)}
        if todo:
            self.ready(t, deadline)
        while todo:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise MemoryUnavailable(f"no skillmemo-memd answered {len(todo)} of {len(parts)} retrievals within {t * 1e3:.0f} ms")
            handles = {ij: self.send(key, self.encode(msg, deadline - time.monotonic()), deadline, t)
                       for ij, (key, msg) in todo.items()}  # all in flight
            for (i, j), replies in handles.items():
                key = todo[(i, j)][0]
                if replies is None:
                    raise MemoryUnavailable(f"no skillmemo-memd answered {key} within {t * 1e3:.0f} ms "
                                            "(the request could not be sent in time)")
                try:
                    answered, value = self.answer(key, replies, t, wire.RetrieveReply)
                except MemoryRejected as exc:
                    if not isinstance(out[i], MemoryRejected):
                        out[i] = exc
                    answered = True
                else:
                    if answered and not isinstance(out[i], MemoryRejected):
                        out[i][j] = wire.results(value)
                if answered:
                    del todo[(i, j)]
            if todo:  # no route yet for some: as in Transport.call, retry until the deadline
                time.sleep(min(RETRY_PAUSE_S, max(deadline - time.monotonic(), 0.0)))
        return [o if isinstance(o, MemoryRejected) else [x for piece in o for x in piece] for o in out]

    def insert_pieces(self, key: str, msgs: list[wire.InsertRequest], t: float, deadline: float, call=None,
                      retry_id: str | None = None) -> list[int]:
        """Send the pieces of one insert (:meth:`insert_requests`) one after the other, each after
        the previous one's commit, within ``deadline`` (monotonic; ``t`` the whole call's timeout);
        the ids of every row, in order.  ``call(key, msg, reply_type, remaining)`` defaults to
        :meth:`call`.  A failure after the first piece says how many are committed and the request
        id whose retry completes the insert (``retry_id``, by default the first piece's)."""
        call = self.call if call is None else call
        retry_id = msgs[0].request_id if retry_id is None else retry_id
        ids: list[int] = []
        for i, m in enumerate(msgs):
            remaining = deadline - time.monotonic()
            try:
                if remaining <= 0:
                    raise MemoryUnavailable(f"no {self.name} answered the insert within {t * 1e3:.0f} ms")
                r = call(key, m, wire.InsertReply, remaining)
            except (MemoryUnavailable, MemoryBusy) as exc:
                if len(msgs) == 1:
                    raise
                why = (f"piece {i + 1} of {len(msgs)} of a split insert not done, {i} committed: retry the whole insert "
                       f"with request_id={retry_id!r} to complete it (committed pieces are not stored twice)")
                if isinstance(exc, MemoryBusy):
                    raise MemoryBusy(exc.code, f"{exc.message} ({why})") from None
                raise MemoryUnavailable(f"{exc} ({why})") from None
            ids += wire.ndarray(r.ids, "ids").tolist()
        return ids

    def fire(self, key: str, msg: wire.Request, timeout: float) -> None:
        """Send and forget (a sharded client's usage report): the answer is not waited for."""
        if self.session is None:
            raise MemoryUnavailable(f"not connected to a {self.name}")
        try:
            self.session.get(key, _ignore_reply, payload=self.encode(msg, timeout), timeout=timeout, congestion_control=_DROP)
        except zenoh.ZError as exc:
            raise MemoryUnavailable(f"cannot query {key}: {exc}") from exc

    def close(self) -> None:
        if self.closed:
            return
        with self._sender_lock:
            self.closed = True
            sender, self._sender = self._sender, None
        if sender is not None:
            sender.shutdown(wait=True, cancel_futures=True)  # a send in progress ends within its deadline
        if self.own_session and self.session is not None:
            self.session.close()

    def __enter__(self) -> "Transport":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def check_message_bytes(n) -> int:
    """A message size limit: an int in 1..``limits.MAX_PAYLOAD_BYTES`` (ValueError otherwise)."""
    if not (type(n) is int and 0 < n <= limits.MAX_PAYLOAD_BYTES):
        raise ValueError(f"max_message_bytes={n!r} must be an int in 1..{limits.MAX_PAYLOAD_BYTES}")
    return n


def reply_bytes(n_queries: int, top_n: int, value_bytes: int) -> int:
    """The largest retrieval reply of ``n_queries`` queries of ``top_n`` results whose values take
    ``value_bytes`` each (4 x L x N)."""
    return REPLY_OVERHEAD_BYTES + n_queries * (RESULT_OVERHEAD_BYTES + top_n * (12 + value_bytes))


def piece_request_id(request_id: str, i: int) -> str:
    """The request id of piece ``i`` of an insert split over several messages: the caller's own
    for piece 0 (so an insert that fits one message goes exactly as before), ``<request_id>.<i>``
    after it, or ``<digest of request_id>.<i>`` when that would pass ``limits.MAX_REQUEST_ID_LEN``.
    The same for the same call, so a retry with the same id sends the same pieces under the same ids.

    >>> piece_request_id("ep-7", 0), piece_request_id("ep-7", 2)
    ('ep-7', 'ep-7.2')
    """
    if i == 0:
        return request_id
    suffix = f".{i}"
    if len(request_id) + len(suffix) <= limits.MAX_REQUEST_ID_LEN:
        return request_id + suffix
    return hashlib.blake2b(request_id.encode(), digest_size=16).hexdigest() + suffix


class OverTransport:
    """What a memory client over one :class:`Transport` shows of it: its session and its
    default deadline (settable, validated as the constructor validates it)."""

    transport: Transport

    @property
    def session(self) -> zenoh.Session | None:
        return self.transport.session

    @property
    def timeout(self) -> float:
        """The default deadline of a call, in seconds."""
        return self.transport.timeout

    @timeout.setter
    def timeout(self, value: float) -> None:
        if not (isinstance(value, (int, float)) and value > 0):
            raise ValueError(f"timeout={value!r} must be a positive number of seconds")
        self.transport.timeout = float(value)

    @property
    def max_message_bytes(self) -> int:
        """The largest message this client sends, and the reply size its retrievals are split
        for (settable, in 1..``limits.MAX_PAYLOAD_BYTES``)."""
        return self.transport.max_message_bytes

    @max_message_bytes.setter
    def max_message_bytes(self, value: int) -> None:
        self.transport.max_message_bytes = check_message_bytes(value)


def _ignore_reply(reply) -> None:
    """A fire-and-forget query's answer is not waited for."""
