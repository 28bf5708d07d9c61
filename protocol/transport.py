"""The one transport under both memory clients: encode, send with the right congestion control,
wait with a deadline, decode.

:class:`~skillmemo.protocol.client.MemoryClient` (one memd) and
:class:`~skillmemo.protocol.sharded.ShardedMemory` (a bank over several memd shards) each hold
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

The session reconnects on its own: Zenoh retries the connect endpoints in the background
(``connect/exit_on_failure`` is off), so a client opened before memd, or across a memd restart,
starts working as soon as the server is back; a session that cannot open at all (client mode
without a router) is retried here in the background, and calls answer ``MemoryUnavailable``
meanwhile.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Sequence

import msgspec
import zenoh

from . import limits, wire
from .errors import ErrorCode, MemoryRejected, MemoryUnavailable
from .interface import check_timeout
from .session import DEFAULT_ENDPOINT, ZenohArgs

log = logging.getLogger("skillmemo.transport")

INLINE_SEND_BYTES = 48 * 1024
TIMER_LEAD_S = 0.001
BLOCK_FROM_S = 0.5
SENDER_THREADS = 2
RETRY_PAUSE_S = 0.002  # between re-sends of a query nobody answered (no route yet)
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
        if max_message_bytes is not None and not (
                type(max_message_bytes) is int and 0 < max_message_bytes <= limits.MAX_PAYLOAD_BYTES):
            raise ValueError(f"max_message_bytes={max_message_bytes!r} must be an int in 1..{limits.MAX_PAYLOAD_BYTES}")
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


def _ignore_reply(reply) -> None:
    """A fire-and-forget query's answer is not waited for."""
