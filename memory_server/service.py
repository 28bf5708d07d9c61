"""The Zenoh face of a :class:`~.local.LocalMemory`: one queryable, worker threads, errors as data.

One queryable on ``skillmemo/v1/**`` receives every request.  How a request is served
(``serve``): ``"hybrid"`` (the default) answers a small retrieval on Zenoh's callback thread
when no worker is busy and nothing is queued, and hands everything else to the workers, which
batch what has piled up; ``"workers"`` always hands over (the callback only stamps and queues);
``"inline"`` answers every small retrieval on the callback thread.  Every query is finished
(``with query:``) whatever happens, so no client waits for its timeout.  A bad request is
answered with ``reply_err`` carrying ``{"v", "code", "message"}`` (``wire.ErrorReply``); the memory validates before it
changes anything, so a rejected request changes nothing.

Requests are decoded straight into their typed messages (:mod:`skillmemo.protocol.wire`:
strict types, unknown fields refused, wrong schema version -> ``bad_version``); ranges the
memory checks itself (``top_n``, ``delta``, ``feature_space``, ids, offsets, ``request_id``)
are handed over, so a bad one gets exactly the error :class:`~.local.LocalMemory` gives in-process.

Bounded work and fairness (the limits are in :mod:`skillmemo.protocol.limits`):

* two lanes: ``workers`` threads serve small requests; ``large_workers`` threads (default 1)
  serve large ones (a payload above ``LARGE_PAYLOAD_BYTES``, or a retrieval needing more than
  ``LARGE_CELLS`` similarities, counted as its bank's index scans them (``Bank.search_cells``:
  every row for the exact scan, the centroids and probed lists for an IVF, so a one-query
  retrieval of a 10^6-entry IVF bank is small), or ``LARGE_RESULTS`` results), one request at a time each, so a
  small request never queues behind a large one, and large ones cannot take all the memory:
  the large lane holds at most ``large_lane_bytes`` of payloads (queued and in service; one
  request is always admitted into an empty lane), and a large request beyond that is answered
  ``busy`` on arrival, before it is decoded (counted in ``server.rejected``, the lane's bytes in
  ``server.large_lane_bytes``);
* a small worker merges the retrievals already waiting into one batch (one search per
  (bank, top_n, delta) group) up to ``MERGE_CELLS`` similarities and ``MAX_MERGED`` requests;
* the search itself runs in chunks of ``SEARCH_CHUNK_WORK`` multiply-adds with the bank's lock
  released between chunks (:meth:`LocalMemory.retrieve_many`);
* the large lane serves a large retrieval one search step at a time, and between steps it waits
  (at most ``YIELD_MAX_S``) while small work is running or queued: a small retrieval that arrives
  behind a 1024-query one is answered first.  Before, when one search took the whole retrieval,
  the small one got the bank's lock and the GIL only when the scheduler happened to hand them
  over (a Python lock is not fair): p90 108-163 ms, worst 225 ms and 1.8 s at load 11; stepping,
  p90 26-30 ms, worst 31-243 ms at load 12 (``bench/chaos/hol.py``).  A large retrieval served
  in k steps records k latency samples in its bank's stats.

Stale work: a request carries ``deadline_ms`` (the time its client waits) and ``sent_at``; one
still queued after that (on memd's clock since it arrived, or since it was sent, allowing
``clock_tolerance_s`` of clock disagreement) is answered ``expired`` without being done, and
counted (``server.expired``).

Rejections are counted by code (``server.rejected``) and logged at most once per code every
``log_interval_s`` seconds, with the count of the ones not logged in between.

Reply sizes: no reply is larger than ``max_reply_bytes`` (memd sets it to its session's
:func:`~skillmemo.client.session.message_limit`: ``limits.MAX_PAYLOAD_BYTES``, 8 MB, on
zenoh's ordinary transport, about 40 KB on the low-latency one, which does not fragment and
whose link an oversized message breaks).  An ``entries`` page is cut short to fit (a shorter
page is still a page: the next one starts after it); a reply that cannot shrink (a retrieval of
too many queries sent as one request, bypassing the clients' split; one query's top-N of very
large entries; one entry's arrays) is refused with ``payload_too_large`` naming its size and the
limit.  A request above ``limits.MAX_PAYLOAD_BYTES`` is refused ``too_large`` from Zenoh's
callback, on the size Zenoh reports: never copied out of Zenoh, decoded or queued on a lane.

Stats are answered as JSON (encoding ``application/json``), so any Zenoh tool can read them::

    z_get -s 'skillmemo/v1/_admin/stats'     # every bank
    z_get -s 'skillmemo/v1/*/stats'          # one reply per bank, on its own key

A shard (``shard="a"``, ``skillmemo-memd --shard a``) serves ``skillmemo/v1/_shard/a/**`` only
(:mod:`skillmemo.protocol.keys`), answers each query on its own concrete key (so a fan-out query
``skillmemo/v1/_shard/*/<bank>/retrieve`` tells the client which shard answered), names itself
in every error reply (``{"code", "message", "shard"}``), allocates entry ids in its own id space
(:func:`skillmemo.client.sharded.id_space`, set on the LocalMemory by memd), and declares a
second liveliness token ``skillmemo/v1/_alive/shard/a/<server_id>``.  A retrieval marked
``ungated`` (a sharded client's) is answered with this shard's top-N, values included, and no
usage counted; the client reports what made the merged top-N with a ``usage`` request
(:meth:`~.bank.Bank.record_usage`).

    z_get -s 'skillmemo/v1/_shard/*/_admin/stats'   # one reply per shard
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import sys
import threading
import time
import uuid
from collections import Counter
from dataclasses import dataclass

import numpy as np
import zenoh

from skillmemo.protocol import defaults, keys, limits, wire
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, reject

from .local import LocalMemory, ServedRetrieval

log = logging.getLogger("skillmemo.memd")

_JSON = zenoh.Encoding.APPLICATION_JSON
REJECT_LOG_INTERVAL_S = 10.0  # at most one log line per rejection code this often
SWITCH_INTERVAL_S = 0.0005  # the GIL hand-over interval in memd: small requests get a turn soon
# serve="hybrid": a retrieval arriving sooner than this after the previous one arrived, or after
# the last inline answer was sent, means a backlog is forming (Zenoh holds further queries while
# its thread answers one inline), so it goes to the workers, which batch; one client in a closed
# loop is never this fast (its round trip is longer)
INLINE_GAP_S = 0.0002
_KEY_CACHE = 4096  # key expressions whose (bank, op) split is remembered
_MSGPACK = zenoh.Encoding("application/msgpack")
_NO_PAYLOAD_OPS = ("stats", "banks")  # readable by a generic tool without a payload
YIELD_MAX_S = 0.05  # the longest a large retrieval waits for small work between two search steps
YIELD_POLL_S = 0.0002  # how often it looks again meanwhile


SERVE_MODES = ("hybrid", "workers", "inline")  # see MemoryService


@dataclass
class _Item:
    """A decoded request waiting for a worker."""

    t0: float  # time.perf_counter() when it arrived
    query: zenoh.Query
    key: str
    bank: str  # "" for the stats wildcard
    op: str
    msg: wire.Request  # the typed request (protocol/wire.py)
    expires: float | None  # perf_counter() after which nobody waits for the answer
    cells: int = 1  # similarities a retrieval needs (queries x entries)
    large: bool = False


class _RejectionLog:
    """One log line per rejection code per ``interval`` seconds, saying how many went unlogged."""

    def __init__(self, interval: float):
        self.interval = float(interval)
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._unlogged: Counter = Counter()

    def admit(self, code: str) -> int | None:
        """None: do not log this one; else log it, with this many unlogged since the last line."""
        now = time.monotonic()
        with self._lock:
            last = self._last.get(code)
            if last is not None and now - last < self.interval:
                self._unlogged[code] += 1
                return None
            self._last[code] = now
            return self._unlogged.pop(code, 0)


class ByteBudget:
    """The large lane's byte cap: ``admit(n)`` takes ``n`` bytes if they fit under ``cap`` (or if
    nothing is held: one request of any size is always admitted), ``release(n)`` gives them back."""

    def __init__(self, cap: int):
        if not (type(cap) is int and cap > 0):
            raise ValueError(f"large_lane_bytes={cap!r} must be a positive int")
        self.cap = cap
        self.held = 0
        self._lock = threading.Lock()

    def admit(self, n: int) -> bool:
        with self._lock:
            if self.held and self.held + n > self.cap:
                return False
            self.held += n
            return True

    def release(self, n: int) -> None:
        with self._lock:
            self.held -= n


class MemoryService:
    def __init__(self, memory: LocalMemory, session: zenoh.Session, workers: int = defaults.MEMD_WORKERS, server_id: str | None = None,
                 large_workers: int = 1, log_interval_s: float = REJECT_LOG_INTERVAL_S,
                 clock_tolerance_s: float = defaults.CLOCK_TOLERANCE_S, serve: str = "hybrid", shard: str | None = None,
                 max_reply_bytes: int = limits.MAX_PAYLOAD_BYTES, large_lane_bytes: int = limits.LARGE_LANE_BYTES):
        if workers < 1:
            raise ValueError(f"workers={workers} must be >= 1")
        if large_workers < 1:
            raise ValueError(f"large_workers={large_workers} must be >= 1")
        if not clock_tolerance_s >= 0:
            raise ValueError(f"clock_tolerance_s={clock_tolerance_s} must be >= 0")
        if serve not in SERVE_MODES:
            raise ValueError(f"serve={serve!r} must be one of {list(SERVE_MODES)}")
        if not (type(max_reply_bytes) is int and 0 < max_reply_bytes <= limits.MAX_PAYLOAD_BYTES):
            raise ValueError(f"max_reply_bytes={max_reply_bytes!r} must be an int in 1..{limits.MAX_PAYLOAD_BYTES}")
        self.max_reply_bytes = max_reply_bytes
        self.lane = ByteBudget(large_lane_bytes)  # payload bytes in the large lane, queued or in service
        self.serve = serve
        self.shard = None if shard is None else keys.check_name(shard, "shard")
        self.clock_tolerance_s = float(clock_tolerance_s)
        self.memory = memory
        self.session = session
        self.server_id = server_id or uuid.uuid4().hex[:12]
        self._queue: queue.SimpleQueue = queue.SimpleQueue()  # small lane; C-level: the cheapest hand-over
        self._large: queue.SimpleQueue = queue.SimpleQueue()  # large lane: (payload bytes, work) or None
        self._threads = [threading.Thread(target=self._work, name=f"memd-worker-{i}", daemon=True) for i in range(workers)]
        self._large_threads = [threading.Thread(target=self._work_large, name=f"memd-large-{i}", daemon=True)
                               for i in range(large_workers)]
        self._queryable = None
        self._token = None
        self._shard_token = None
        self._count_lock = threading.Lock()
        self.handled = 0
        self.batched = 0  # retrievals answered as part of a batch of several
        self.large = 0  # requests served by the large lane
        self.inline = 0  # retrievals answered on Zenoh's callback thread
        self.cpu_s = 0.0  # thread CPU time spent on small requests (decode to reply), and how many
        self.cpu_requests = 0
        self._last_arrival = 0.0  # perf_counter() of the last query (hybrid's backlog hint)
        self._parsed: dict[str, tuple[str, str, str]] = {}  # key expression -> (bank, op, reply key), valid ones only
        self._busy = 0  # small-lane workers in the middle of a batch (changed under _count_lock; read as a hint)
        self._inline = 0  # small retrievals being answered on Zenoh's threads (same)
        self.rejected: Counter = Counter()  # by error code (expired included)
        self._rejections = _RejectionLog(log_interval_s)

    def start(self) -> None:
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        for t in self._threads + self._large_threads:
            t.start()
        served = f"{keys.PREFIX}/**" if self.shard is None else keys.shard_queryable(self.shard)
        self._queryable = self.session.declare_queryable(served, self._on_query)
        self._token = self.session.liveliness().declare_token(keys.memd_liveliness(self.server_id))
        if self.shard is not None:
            self._shard_token = self.session.liveliness().declare_token(keys.shard_liveliness(self.shard, self.server_id))

    def _on_query(self, query: zenoh.Query) -> None:
        # Runs on a Zenoh thread.  A small retrieval with no backlog (serve="hybrid") is
        # answered right here: no hand-over to a worker, whose wake-up costs more than the
        # search.  Anything else is stamped and handed over (a big payload straight to the large
        # lane, without being decoded here); with a backlog the workers batch it.
        t0 = time.perf_counter()
        p = query.payload
        n = 0 if p is None else len(p)
        if n > limits.MAX_PAYLOAD_BYTES:  # answered too_large right here: never copied out of Zenoh, never queued
            self._prepare(t0, query)
            return
        if n > limits.LARGE_PAYLOAD_BYTES:
            self._to_large(n, (t0, query), query)
            return
        gap, self._last_arrival = t0 - self._last_arrival, t0
        if self.serve != "workers" and (self.serve == "inline" or (
                gap > INLINE_GAP_S and self._busy == 0 and self._queue.empty())):
            if str(query.key_expr).endswith("/retrieve"):
                c0 = time.thread_time()
                it = self._prepare(t0, query)
                if it is None:
                    return
                if it.large:
                    self._to_large(n, it, query)
                    return
                with self._count_lock:
                    self._inline += 1
                    self.inline += 1  # counted before the reply, as every counter: a stats read after it sees it
                try:
                    self._run([it])
                finally:
                    with self._count_lock:
                        self._inline -= 1
                self._count(cpu_s=time.thread_time() - c0, cpu_requests=1)
                self._last_arrival = time.perf_counter()  # a query waiting meanwhile arrives "now": a backlog
                return
        self._queue.put((t0, query))

    def stop(self) -> None:
        """Stop taking queries, finish the queued ones, and join the workers."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        if self._shard_token is not None:
            self._shard_token.undeclare()
            self._shard_token = None
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None
        for _ in self._threads:
            self._queue.put(None)
        for t in self._threads:
            t.join()
        for _ in self._large_threads:  # after the small lane: it may still hand work over
            self._large.put(None)
        for t in self._large_threads:
            t.join()

    def _count(self, handled: int = 0, batched: int = 0, large: int = 0, inline: int = 0, cpu_s: float = 0.0,
               cpu_requests: int = 0) -> None:
        with self._count_lock:
            self.cpu_s += cpu_s
            self.cpu_requests += cpu_requests
            self.handled += handled
            self.batched += batched
            self.large += large
            self.inline += inline

    # ------------------------------------------------------------------ workers
    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            c0 = time.thread_time()
            batch: list[_Item] = []
            cells = 0
            stop = False
            # Take whatever else is already waiting: concurrent retrievals from many robots are
            # answered with one search per (bank, top_n, delta) group, up to MERGE_CELLS.
            while True:
                it = self._prepare(*item)
                if it is not None and it.large:
                    p = it.query.payload
                    self._to_large(0 if p is None else len(p), it, it.query)
                elif it is not None:
                    batch.append(it)
                    cells += it.cells
                    if it.op != "retrieve":  # merged no further: a write waits for its commit, and
                        break  # nothing queued after it may wait with it (it runs after the retrievals)
                if len(batch) >= limits.MAX_MERGED or cells >= limits.MERGE_CELLS:
                    break
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                if item is None:
                    stop = True
                    break
            if batch:
                with self._count_lock:
                    self._busy += 1
                try:
                    self._run(batch)
                finally:
                    with self._count_lock:
                        self._busy -= 1
            self._count(cpu_s=time.thread_time() - c0, cpu_requests=len(batch))
            if stop:
                self._queue.put(None)  # not ours to swallow: one sentinel per worker
                return

    def _to_large(self, nbytes: int, work, query: zenoh.Query) -> None:
        """Queue ``work`` (an _Item, or (t0, query) not decoded yet) on the large lane, or answer
        ``busy`` when its ``nbytes`` of payload would take the lane past ``large_lane_bytes``."""
        if self.lane.admit(nbytes):
            self._large.put((nbytes, work))
            return
        with query:
            self._reply_error(query, str(query.key_expr), reject(
                ErrorCode.BUSY, f"large-request lane full: {self.lane.held} bytes held, this request's {nbytes} would pass "
                f"the cap of {self.lane.cap} bytes (memd --large-lane-mb); nothing done, retry later"))

    def _work_large(self) -> None:
        while True:
            entry = self._large.get()
            if entry is None:
                return
            nbytes, item = entry
            try:
                it = item if isinstance(item, _Item) else self._prepare(*item, lane_large=True)
                del item
                if it is not None:
                    # counted before the reply, as every counter: a stats read after it sees it
                    self._count(large=1, handled=1 if it.op == "retrieve" else 0)
                    if it.op == "retrieve":
                        if not self._expired(it):
                            self._retrieve_stepwise(it)
                    else:
                        self._run([it])
                del it  # the query and its payload go before the lane's bytes are given back
            finally:
                self.lane.release(nbytes)

    def _small_work(self) -> bool:
        """Whether a small request is being answered or waits (a hint, read without the lock)."""
        return self._inline > 0 or self._busy > 0 or not self._queue.empty()

    def _retrieve_stepwise(self, it: _Item) -> None:
        """Answer one large retrieval a search step at a time, letting small work go first in between
        (at most YIELD_MAX_S per step); dropped as ``expired`` if its deadline passes meanwhile."""
        with it.query:
            m = it.msg
            q = m.q if m.q.ndim == 2 else m.q[None]  # (Q, d)
            try:
                b = self.memory.bank(it.bank)
                b.validate_queries(m.q, m.top_n, m.feature_space, m.delta)  # the whole request, as one: limits, shape, space
                step = max(1, min(limits.SEARCH_CHUNK_WORK // max(b.n * b.schema.key_dim, 1),
                                  limits.SEARCH_CHUNK_RESULTS // max(m.top_n, 1)))
                results = []
                for a in range(0, q.shape[0], step):
                    if a:
                        t_end = time.perf_counter() + YIELD_MAX_S
                        while self._small_work() and time.perf_counter() < t_end:
                            time.sleep(YIELD_POLL_S)
                        late = time.perf_counter() - it.expires if it.expires is not None else 0.0
                        if late > 0:
                            raise reject(ErrorCode.EXPIRED, f"deadline passed {late * 1e3:.1f} ms into the search "
                                         f"({a} of {q.shape[0]} queries done): not done")
                    req = ServedRetrieval(it.bank, q[a : a + step] if m.q.ndim == 2 else m.q, m.top_n, m.feature_space,
                                          m.delta, received=it.t0, ungated=bool(m.ungated))
                    [ans] = self.memory.retrieve_many([req])
                    if isinstance(ans, MemoryRejected):
                        raise ans
                    results += ans
                body = wire.encode(wire.RetrieveReply(results=[wire.result_wire(r) for r in results]))
                self._check_reply(body, "retrieve fewer queries per request")
            except Exception as exc:  # MemoryRejected, or a bug: both answered as data
                self._reply_error(it.query, it.key, exc)
                return
            it.query.reply(it.key, body, encoding=_MSGPACK)

    def _prepare(self, t0: float, query: zenoh.Query, lane_large: bool = False) -> _Item | None:
        """Decode a query and read its envelope; None when it has been answered already (a bad
        or expired request).  Sets ``large`` for a retrieval beyond the small lane's bounds."""
        key = str(query.key_expr)
        try:
            parts = None if key in self._parsed else key.split("/")  # (a known key is not split again)
            reply_key = key
            if parts is None:
                bank, op, reply_key = self._parsed[key]
            elif self.shard is None and len(parts) == 4 and "*" in parts[2] and parts[3] == "stats":
                bank, op = "", "stats*"
            else:
                if self.shard is None:
                    bank, op = keys.parse_bank_key(key)
                else:  # skillmemo/v1/_shard/<this shard, or a wildcard>/<bank>/<op>
                    shard, bank, op = keys.parse_shard_key(key)
                    if "*" in bank:
                        raise reject(ErrorCode.BAD_REQUEST, f"a shard answers one bank per query, not {bank!r}: "
                                     f"ask {keys.PREFIX}/{keys.SHARD}/*/{keys.ADMIN}/stats for every bank")
                    if shard != self.shard and op not in keys.SHARD_FANOUT_OPS:  # a write to every shard at once
                        raise reject(ErrorCode.BAD_REQUEST, f"{op} on the wildcard shard name {shard!r} refused: a wildcard "
                                     f"shard name is for {', '.join(keys.SHARD_FANOUT_OPS)} only; a write names its shard "
                                     f"({keys.PREFIX}/{keys.SHARD}/{self.shard}/{bank}/{op}); nothing was done")
                if bank == keys.ADMIN:
                    if op not in keys.ADMIN_OPS:
                        raise reject(ErrorCode.BAD_REQUEST, f"unknown admin op {op!r}")
                else:
                    if op not in keys.BANK_OPS:
                        raise reject(ErrorCode.BAD_REQUEST, f"unknown op {op!r}")
                    keys.check_name(bank, "bank")
                if self.shard is not None:  # answered on this shard's own key, whatever the query's pattern
                    reply_key = (keys.shard_admin_key(self.shard, op) if bank == keys.ADMIN
                                 else keys.shard_bank_key(self.shard, bank, op))
                if len(self._parsed) < _KEY_CACHE:
                    self._parsed[key] = (bank, op, reply_key)
            p = query.payload
            if p is None and op in _NO_PAYLOAD_OPS + ("stats*",):
                msg = wire.EmptyRequest(v=wire.SCHEMA_VERSION)
            else:
                if p is not None:
                    wire.check_size(len(p))  # before the copy: an oversized payload costs its length, not its bytes
                msg = wire.decode_request(op, p.to_bytes() if p is not None else None)
            ms, sent_at = msg.deadline_ms, msg.sent_at
            expires = None
            if ms is not None:
                expires = t0 + ms / 1e3  # waited in our queue
                if sent_at is not None:  # waited before we read it (the clocks agree within the tolerance)
                    expires = min(expires, t0 + (sent_at + ms / 1e3 + self.clock_tolerance_s - time.time()))
            it = _Item(t0, query, reply_key, bank, op, msg, expires)
            if self._expired(it):
                return None
            if op == "retrieve":
                q = msg.q = wire.ndarray(msg.q, "q")  # (d,) or (Q, d), a view of the payload
                n_q = q.shape[0] if q.ndim == 2 else 1
                try:
                    it.cells = self.memory.bank(bank).search_cells(n_q)  # what its index scans, not n_q x entries
                except MemoryRejected:
                    it.cells = n_q  # refused with the memory's own message when it runs
                results = n_q * max(msg.top_n, 1)
                it.large = it.cells > limits.LARGE_CELLS or results > limits.LARGE_RESULTS
            it.large = it.large or lane_large
            return it
        except Exception as exc:  # MemoryRejected, or a bug: both answered as data
            with query:
                self._reply_error(query, key, exc)
            return None

    def _expired(self, it: _Item) -> bool:
        """Answer ``expired`` (and count it) if nobody waits for this request any more."""
        if it.expires is None:
            return False
        late = time.perf_counter() - it.expires
        if late <= 0:
            return False
        with it.query:
            self._reply_error(it.query, it.key, reject(
                ErrorCode.EXPIRED, f"deadline passed {late * 1e3:.1f} ms before a worker took the request: not done"))
        return True

    def _run(self, batch: list[_Item]) -> None:
        live = [it for it in batch if not self._expired(it)]
        retrieves = [it for it in live if it.op == "retrieve"]
        # counted before the replies: a client's stats read after its reply sees its request counted
        self._count(handled=len(batch), batched=len(retrieves) if len(retrieves) > 1 else 0)
        if retrieves:  # first: a write in the batch may wait for its commit
            self._retrieve_batch(retrieves)
        for it in live:
            if it.op != "retrieve":
                with it.query:
                    self._handle(it)

    def _retrieve_batch(self, items: list[_Item]) -> None:
        """Answer retrieve queries (one or several) through :meth:`LocalMemory.retrieve_many`,
        which searches once per (bank, top_n, delta) group and records each query's latency
        from the moment it was queued."""
        with contextlib.ExitStack() as stack:
            requests: list[ServedRetrieval] = []
            pending: list[_Item] = []
            for it in items:
                stack.enter_context(it.query)
                m = it.msg
                try:
                    requests.append(ServedRetrieval(it.bank, m.q, m.top_n, m.feature_space, m.delta, received=it.t0,
                                                    ungated=bool(m.ungated)))
                except Exception as exc:  # MemoryRejected, or a bug: both answered as data
                    self._reply_error(it.query, it.key, exc)
                    continue
                pending.append(it)
            if not requests:
                return
            try:
                answers = self.memory.retrieve_many(requests)
            except Exception as exc:  # e.g. the server is closing, or a bug
                for it in pending:
                    self._reply_error(it.query, it.key, exc)
                return
            for it, ans in zip(pending, answers):
                if isinstance(ans, MemoryRejected):
                    self._reply_error(it.query, it.key, ans)
                    continue
                try:
                    body = wire.encode(wire.RetrieveReply(results=[wire.result_wire(r) for r in ans]))
                    self._check_reply(body, "retrieve fewer queries per request")
                except Exception as exc:  # too large for the transport, or a bug: answered as data
                    self._reply_error(it.query, it.key, exc)
                    continue
                it.query.reply(it.key, body, encoding=_MSGPACK)

    def _handle(self, it: _Item) -> None:
        query, key = it.query, it.key
        try:
            if it.op == "stats*":
                self._stats_wildcard(query, key.split("/")[2])
                return
            if it.bank == keys.ADMIN:
                body = getattr(self, f"_admin_{it.op}")(it.msg)
            else:
                body = getattr(self, f"_op_{it.op}")(it.msg, it.bank)
            self._check_reply(body, f"the {it.op} reply cannot be split")
            query.reply(key, body, encoding=_JSON if isinstance(body, str) else _MSGPACK)
        except Exception as exc:  # MemoryRejected, or a bug: both answered as data, and we keep serving
            self._reply_error(query, key, exc)

    def _check_reply(self, body: bytes | str, advice: str) -> None:
        """Refuse (``payload_too_large``) a reply the transport would not carry."""
        n = len(body) if isinstance(body, bytes) else len(body.encode())
        if n > self.max_reply_bytes:
            raise reject(ErrorCode.PAYLOAD_TOO_LARGE, f"reply of {n} bytes exceeds this server's message limit of "
                         f"{self.max_reply_bytes} bytes (zenoh's low-latency transport does not fragment): {advice}")

    def _reply_error(self, query: zenoh.Query, key: str, exc: Exception) -> None:
        """Answer with reply_err: a MemoryRejected as it is, anything else as an INTERNAL error.
        Counted by code; logged at most once per code per log interval."""
        err = exc if isinstance(exc, MemoryRejected) else MemoryRejected(ErrorCode.INTERNAL, f"{type(exc).__name__}: {exc}")
        code = err.code.value
        with self._count_lock:
            self.rejected[code] += 1
        unlogged = self._rejections.admit(code)
        if unlogged is not None:
            more = f" (+{unlogged} more {code} in the last {self._rejections.interval:.0f} s, not logged)" if unlogged else ""
            if isinstance(exc, MemoryRejected):
                log.info("rejected %s: %s%s", key, err, more)
            else:
                log.error("internal error on %s%s", key, more, exc_info=exc)
        # a shard names itself: the client of a fan-out query learns which shard refused
        query.reply_err(wire.encode_error(err, self.shard), encoding=_MSGPACK)

    # ------------------------------------------------------------------ admin
    def _admin_create(self, m):
        out = self.memory.create_bank(wire.schema(m.schema), exist_ok=m.exist_ok)
        log.info("bank %s created: %s", out.name, out)
        return wire.encode(wire.SchemaReply(schema=wire.schema_wire(out)))

    def _admin_banks(self, m):
        return wire.encode(wire.BanksReply(banks=[wire.schema_wire(s) for s in self.memory.list_banks()]))

    def _admin_stats(self, m):
        st = self.memory.stats()
        with self._count_lock:
            rejected = dict(sorted(self.rejected.items()))
            st["server"] = {"id": self.server_id, "shard": self.shard, "handled": self.handled, "batched_retrievals": self.batched,
                            "large": self.large, "inline": self.inline, "serve": self.serve,
                            "cpu_s": self.cpu_s, "cpu_requests": self.cpu_requests, "queued": self._queue.qsize(), "queued_large": self._large.qsize(),
                            "large_lane_bytes": self.lane.held, "large_lane_cap": self.lane.cap,
                            "expired": rejected.get(ErrorCode.EXPIRED.value, 0), "rejected": rejected}
        return json.dumps(st)

    def _stats_wildcard(self, query, pattern: str):
        ke = zenoh.KeyExpr(f"{keys.PREFIX}/{pattern}/stats")
        for b in self.memory.list_banks():
            k = zenoh.KeyExpr(keys.bank_key(b.name, "stats"))
            if ke.intersects(k):
                body = json.dumps(self.memory.stats(b.name))
                self._check_reply(body, "read the bank's stats on its own key")
                query.reply(k, body, encoding=_JSON)

    # ------------------------------------------------------------------ bank ops
    def _op_insert(self, m, bank):
        ids = self.memory.insert(
            bank, wire.ndarray(m.keys, "keys"), wire.ndarray(m.values, "values"), wire.provenance(m.prov), m.feature_space,
            request_id=m.request_id,
        )
        return wire.encode(wire.InsertReply(ids=wire.array(np.asarray(ids, np.int64))))

    def _op_usage(self, m, bank):
        """A sharded client's report of what made its merged top-N (LocalMemory.record_usage)."""
        found = self.memory.record_usage(bank, m.used, m.failed, m.retrievals, m.reliable, m.similarity_sum)
        return wire.encode(wire.FoundReply(found=found))

    def _op_feedback(self, m, bank):
        return wire.encode(wire.FoundReply(found=self.memory.feedback(bank, m.ids, m.success, request_id=m.request_id)))

    def _op_prune(self, m, bank):
        rep = self.memory.prune(bank, wire.criteria(m.criteria), dry_run=m.dry_run)
        if rep.ids and not rep.dry_run:
            log.info("bank %s pruned %d entries (%s)", bank, len(rep.ids), _count(rep.reasons))
        return wire.encode(wire.report_wire(rep))

    def _op_delete(self, m, bank):
        return wire.encode(wire.DeletedReply(deleted=self.memory.delete(bank, m.ids)))

    def _op_stats(self, m, bank):
        return json.dumps(self.memory.stats(bank))

    def _op_entries(self, m, bank):
        es = [wire.entry_wire(e) for e in self.memory.entries(bank, m.offset, m.limit, m.with_arrays)]
        body = wire.encode(wire.EntriesReply(entries=es))
        while len(body) > self.max_reply_bytes and len(es) > 1:  # a shorter page that fits
            keep = min(len(es) - 1, max(1, int(len(es) * self.max_reply_bytes / len(body) * 0.95)))
            es = es[:keep]
            body = wire.encode(wire.EntriesReply(entries=es))
        return body

    def _op_entry(self, m, bank):
        return wire.encode(wire.EntryReply(entry=wire.entry_wire(self.memory.entry(bank, m.id))))


def _count(reasons) -> str:
    c: dict[str, int] = {}
    for r in reasons:
        c[r] = c.get(r, 0) + 1
    return ", ".join(f"{k}={v}" for k, v in sorted(c.items()))


def bank_summary(stats: dict) -> str:
    """One line per bank, as memd logs it on start."""
    s = stats["schema"]
    return (
        f"bank {stats['name']}: {stats['entries']}/{stats['capacity']} entries, d={s['key_dim']} N={s['n_experts']} "
        f"L={s['segment_len']} delta={s['delta']} feature_space={s['feature_space']} robots={len(stats['robots'])}"
    )
