"""ShardedMemory: one bank served by several ``skillmemo-memd --shard NAME`` processes.

A lifelong memory shared by a fleet can outgrow one memd (entries, or retrievals per second).
Each shard is one memd, the only writer of its own data directory, serving the same banks under
``skillmemo/v1/_shard/<shard>/...`` (:mod:`~skillmemo.protocol.keys`).  This client knows the
expected shard set (``shards=("a", "b", "c")``) and implements the same
:class:`~skillmemo.protocol.interface.Memory` interface as :class:`~.client.MemoryClient`, so the
policy runtime and ``open_memory("zenoh-shards:tcp/127.0.0.1:7447#a,b,c")`` use it unchanged.

* **Retrieval** is ONE Zenoh query on ``skillmemo/v1/_shard/*/<bank>/retrieve`` marked
  ``ungated``: every shard answers, on its own key, its top-N with similarities and values and
  counts nothing.  The client merges to the global top-N (by similarity, ties by the lower id,
  as a bank does), takes the mean and applies delta (the bank's, as the shards report it) on the
  merged set, so the result equals one memd holding every entry.  Each result is a
  :class:`ShardedResult`: ``partial`` is true when a shard did not answer by the deadline (its
  entries are simply absent) or answered something that does not decode, and ``shards`` /
  ``missing`` say which.  No shard at all by the deadline is :class:`MemoryUnavailable`; a
  refusal of the request itself (a wrong dim, an unknown bank) is :class:`MemoryRejected`
  naming the shard.  The deadline holds: the call returns once every expected shard answered,
  or at the deadline, whichever comes first.
* **Usage accounting**: a shard must not count as used the entries that did not make the merged
  top-N, so shards count nothing on a sharded retrieval; after merging the client reports, to
  each owning shard, the ids that made a merged top-N (a use when the merged set passed delta,
  a failure when it did not), batched by a background thread every ``report_interval_s``
  (``skillmemo/v1/_shard/<shard>/<bank>/usage``, fire and forget).  The gate counters of each
  merged retrieval (``retrievals``, ``reliable``, ``similarity_sum``) go to exactly one shard
  (the owner of its top-1 entry, or the first that answered), so the shards' counters sum to
  the fleet's.  Bias: a report is lost when its shard is down, or when the client dies within
  one interval; uses are then undercounted, never overcounted (pruning errs towards keeping).
* **Inserts** go to exactly one shard per entry, chosen per entry with rendezvous hashing on a
  digest of its provenance and key (:func:`owners_of_entries`: stable, the same for a retry, and
  adding a shard moves only the entries it wins).  Routing by robot id put each robot's entries
  on one shard: 30 robots spread 30,000 entries 7,000 / 11,000 / 12,000 over 3 shards; per entry
  the spread is that of a fair 3-sided die (``bench/chaos/routing.py``).
  A batch spanning several shards is split, one exactly-once insert per shard (the request id
  itself when the batch goes to one shard, else a digest of (request id, shard)), each acked
  after that shard's commit; a retry with the same ``request_id`` gets the original ids.  A
  shard's part too large for one message goes as several, as :class:`~.client.MemoryClient`
  sends it (:meth:`~.transport.Transport.insert_requests`).
* **Message size**: no request or reply is larger than the transport's ``max_message_bytes``;
  a retrieval of several queries that would not fit is split into consecutive fan-out queries
  (:meth:`~.transport.Transport.retrieve_requests`), each merged, joined in query order.
* **Entry ids** never collide across shards: shard ``s`` allocates ids in its own id space
  ``[tag(s) << 48, (tag(s) + 1) << 48)`` (:func:`id_space`; the tag is a stable 15-bit hash of the
  name, checked distinct for the configured set), so ``feedback``, ``delete`` and ``entry`` route
  an id to its owner (:meth:`ShardedMemory.owner_of_id`).
* **Admin**: ``create_bank`` goes to every shard (all must answer), ``prune`` and ``stats`` to
  every shard (stats sum the counters, with each shard's own stats under ``shards``).

Example (three shards behind the router on the default endpoint)::

    from skillmemo.client.sharded import ShardedMemory
    with ShardedMemory(["a", "b", "c"], connect="tcp/127.0.0.1:7447", timeout=0.05) as mem:
        print(mem.shards_alive())
"""

from __future__ import annotations

import functools
import hashlib
import logging
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import zenoh

from skillmemo.protocol import limits, wire
from skillmemo.protocol import keys as _keys
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable, reject
from skillmemo.protocol.interface import Memory, RetrievalRequest
from skillmemo.protocol.schema import (
    BankSchema,
    EntryInfo,
    PruneCriteria,
    PruneReport,
    Provenance,
    RetrievalResult,
    check_ids,
    check_int_arg,
    check_request_id,
    gate,
)
from .session import ZenohArgs
from .transport import RETRY_PAUSE_S, OverTransport, Transport

log = logging.getLogger("skillmemo.sharded")

ID_SHIFT = 48  # a shard's local ids live below 2**48; its tag sits above
TAG_BITS = 15  # tags 1 .. 2**15 - 1 (0 is the unsharded id space), so ids stay below 2**63
REPORT_INTERVAL_S = 0.05  # how often usage reports are sent


# ---------------------------------------------------------------------------- id spaces and routing
def shard_tag(shard: str) -> int:
    """The stable tag of a shard name, in [1, 2**TAG_BITS - 1]: the high bits of its entry ids."""
    _keys.check_name(shard, "shard")
    h = int.from_bytes(hashlib.blake2b(shard.encode(), digest_size=8).digest(), "big")
    return 1 + h % ((1 << TAG_BITS) - 1)


def id_space(shard: str) -> tuple[int, int]:
    """``(base, end)``: the entry ids shard ``shard`` allocates (``skillmemo-memd --shard``)."""
    t = shard_tag(shard)
    return t << ID_SHIFT, (t + 1) << ID_SHIFT


def tag_of_id(entry_id: int) -> int:
    return int(entry_id) >> ID_SHIFT


def _mix64(x: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser, elementwise on uint64: a well-spread 64-bit score."""
    with np.errstate(over="ignore"):
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return x ^ (x >> np.uint64(31))


def owners_of_entries(keys, provenance: Sequence[Provenance], shards: Sequence[str]) -> list[str]:
    """The shard each entry goes to: rendezvous hashing per entry, the highest score of (shard,
    entry) where the entry is a digest of its provenance (robot, task, episode, created) and its
    key's float32 bytes.  ``keys`` (B, d), ``provenance`` B records.  Independent of the order of
    ``shards``, the same for the same entry (a retry routes as the first try), and adding a shard
    moves only the entries it wins."""
    k = np.asarray(keys, np.float32).reshape(len(provenance), -1)  # (B, d)
    if k.shape[1] % 2:
        k = np.concatenate([k, np.zeros((k.shape[0], 1), np.float32)], axis=1)  # (B, d + 1): whole 64-bit words
    words = np.ascontiguousarray(k).view(np.uint64)  # (B, ceil(d / 2))
    seen: dict[int, int] = {}  # id(record) -> digest of its fields: one per record object (a batch often repeats one)
    for p in provenance:
        if id(p) not in seen:
            seen[id(p)] = int.from_bytes(hashlib.blake2b(f"{p.robot_id}\0{p.task}\0{p.episode}\0{p.created!r}".encode(),
                                                         digest_size=8).digest(), "big")
    h = np.fromiter((seen[id(p)] for p in provenance), np.uint64, len(provenance))  # (B,)
    odd = _mix64(np.arange(1, words.shape[1] + 1, dtype=np.uint64)) | np.uint64(1)  # (W,) fixed odd multipliers
    with np.errstate(over="ignore"):
        key_h = (words * odd[None, :]).sum(axis=1, dtype=np.uint64)  # (B,) a multilinear hash of the key's words
    h = _mix64(h ^ _mix64(key_h))
    names = sorted(shards)
    salts = np.array([int.from_bytes(hashlib.blake2b(s.encode(), digest_size=8).digest(), "big") for s in names], np.uint64)
    scores = _mix64(h[:, None] ^ salts[None, :])  # (B, S)
    return [names[j] for j in np.argmax(scores, axis=1)]


def check_shards(shards) -> tuple[str, ...]:
    """A validated shard set: names matching NAME_PATTERN, distinct, with distinct tags (ValueError)."""
    if isinstance(shards, str):
        shards = [s.strip() for s in shards.split(",")]
    if not isinstance(shards, (list, tuple)) or not shards:
        raise ValueError(f"shards={shards!r} must be a non-empty list of shard names")
    out = tuple(shards)
    for s in out:
        if not _keys.is_name(s):
            raise ValueError(f"shard name {s!r} must match {_keys.NAME_PATTERN}")
    if len(set(out)) != len(out):
        raise ValueError(f"shards={list(out)} names a shard twice")
    tags: dict[int, str] = {}
    for s in out:
        t = shard_tag(s)
        if t in tags:
            raise ValueError(f"shard names {tags[t]!r} and {s!r} hash to the same id space (tag {t}); rename one")
        tags[t] = s
    return out


@dataclass
class ShardedResult(RetrievalResult):
    """A merged retrieval: a :class:`RetrievalResult` plus which shards it covers.

    ``partial``: some expected shard is missing (no answer by the deadline, or an answer that
    does not decode); ``shards``: those that answered, ``missing``: the others (sorted)."""

    partial: bool = False
    shards: tuple[str, ...] = ()
    missing: tuple[str, ...] = ()
    errors: tuple[tuple[str, str], ...] = ()  # (shard, why its answer was not used), for missing shards that did answer


class _Fanout:
    """The replies to one fan-out query, by shard."""

    def __init__(self):
        self.ok: dict[str, object] = {}  # shard -> decoded reply
        self.bad: dict[str, str] = {}  # shard -> why its answer was not used (garbage, expired)
        self.rejected: MemoryRejected | None = None  # the first refusal of the request itself
        self.replies = 0  # replies of any kind, foreign ones included


class ShardedMemory(OverTransport, Memory):
    remote = True

    def __init__(
        self,
        shards: Sequence[str] | str,
        connect: str | Sequence[str] | None = None,
        *,
        mode: str = "client",
        zenoh_args: ZenohArgs | None = None,
        timeout: float = 1.0,
        session: zenoh.Session | None = None,
        report_interval_s: float = REPORT_INTERVAL_S,
    ):
        """``shards``: the expected shard names (a list, or ``"a,b,c"``); the rest as :class:`MemoryClient`."""
        self.shards = check_shards(shards)
        if not (isinstance(report_interval_s, (int, float)) and report_interval_s > 0):
            raise ValueError(f"report_interval_s={report_interval_s!r} must be a positive number of seconds")
        self._by_tag = {shard_tag(s): s for s in self.shards}
        self.transport = Transport(connect, mode=mode, zenoh_args=zenoh_args, timeout=timeout, session=session,
                                   name="skillmemo-memd shard")
        self._schemas: dict[str, BankSchema] = {}  # bank -> its schema, fetched when a batch must be split
        self.report_interval_s = float(report_interval_s)
        self._lock = threading.Lock()
        self._reports: dict[tuple[str, str], list] = {}  # (shard, bank) -> [used, failed, retrievals, reliable, sim_sum]
        self._report_wake = threading.Event()
        self._closed = False
        self.reports_sent = 0  # usage reports sent (one per shard and bank per interval)
        self.reports_dropped = 0  # reports that could not be sent (no session yet, or a send error)
        self._reporter = threading.Thread(target=self._report_loop, name="skillmemo-sharded-usage", daemon=True)
        self._reporter.start()

    # ------------------------------------------------------------------ routing
    def owner_of_id(self, entry_id: int) -> str | None:
        """The configured shard whose id space holds ``entry_id`` (None: none of them)."""
        return self._by_tag.get(tag_of_id(entry_id))

    def owners_of_entries(self, keys, provenance: Sequence[Provenance]) -> list[str]:
        return owners_of_entries(keys, provenance, self.shards)

    def _t(self, timeout) -> float:
        return self.transport.timeout_of(timeout)

    def _call(self, shard: str, key: str, msg: wire.Request, reply_type: type, t: float):
        """One request to one shard; the refusal names the shard."""
        try:
            return self.transport.call(key, msg, reply_type, t)
        except MemoryRejected as exc:
            raise MemoryRejected(exc.code, f"shard {shard!r}: {exc.message}") from None
        except MemoryUnavailable as exc:
            raise MemoryUnavailable(f"shard {shard!r}: {exc}") from None

    def _schema_of(self, bank: str, deadline: float):
        """``schema_of`` for the transport's splitting: the bank's schema, as the shards report it
        in their stats (fetched once per bank within ``deadline``)."""
        def get() -> BankSchema:
            if bank not in self._schemas:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise MemoryUnavailable(f"no shard answered {bank!r}'s schema in time (needed to split the batch)")
                schema = BankSchema.from_wire(self.stats(bank, timeout=remaining)["schema"])
                if len(self._schemas) < 1024:
                    self._schemas[bank] = schema
                return schema
            return self._schemas[bank]
        return get

    def _each(self, op: str, msg_of, reply_type: type, t: float, bank: str | None = None) -> dict[str, object]:
        """The same request to every shard in parallel (``msg_of()`` builds one message each);
        every shard must answer: a refusal is raised, a missing shard is MemoryUnavailable naming it."""
        def one(shard):
            key = _keys.shard_admin_key(shard, op) if bank is None else _keys.shard_bank_key(shard, bank, op)
            return self._call(shard, key, msg_of(), reply_type, t)

        out, errors = {}, {}
        with ThreadPoolExecutor(len(self.shards), thread_name_prefix="skillmemo-sharded-each") as pool:
            futs = {s: pool.submit(one, s) for s in self.shards}
            for s, f in futs.items():
                try:
                    out[s] = f.result()
                except (MemoryRejected, MemoryUnavailable) as exc:
                    errors[s] = exc
        for exc in errors.values():
            if isinstance(exc, MemoryRejected):
                raise exc
        if errors:
            raise MemoryUnavailable(f"shards {sorted(errors)} did not answer {op} within {t * 1e3:.0f} ms "
                                    f"({'; '.join(str(e) for e in errors.values())})")
        return out

    # ------------------------------------------------------------------ fan-out queries
    def _collect(self, replies, reply_type: type, done: _Fanout) -> None:
        """Read the replies of one fan-out query until every expected shard answered or the
        query ended (its deadline)."""
        expected = set(self.shards)
        for reply in replies:
            done.replies += 1
            if reply.ok is not None:
                key = str(reply.ok.key_expr)
                try:
                    shard = _keys.parse_shard_key(key)[0]
                except MemoryRejected:
                    shard = None
                if shard not in expected:
                    log.warning("ignoring a reply on %s: not from an expected shard of %s", key, list(self.shards))
                    continue
                try:
                    done.ok[shard] = wire.decode_reply(reply_type, reply.ok.payload.to_bytes())
                    done.bad.pop(shard, None)
                except MemoryRejected as exc:
                    done.bad[shard] = f"answer does not decode: {exc.message}"
                    log.warning("shard %r answered %s with garbage: %s", shard, key, exc.message)
            else:
                data = reply.err.payload.to_bytes()
                if data.strip() == b"Timeout":
                    break  # Zenoh's own end of the query: the deadline passed
                shard, err = wire.error_of(data)
                if shard not in expected:
                    log.warning("ignoring an error reply not from an expected shard of %s: %s", list(self.shards), err)
                    continue
                if err.code in (ErrorCode.EXPIRED, ErrorCode.CLOSED):
                    done.bad[shard] = f"{err.code.value}: {err.message}"
                elif done.rejected is None:
                    done.rejected = MemoryRejected(err.code, f"shard {shard!r}: {err.message}")
            if expected <= set(done.ok) | set(done.bad) or done.rejected is not None:
                return

    def _fanout(self, key: str | list[str], msgs: list[wire.Request], t: float, reply_type: type) -> list[_Fanout]:
        """Send every message on ``key`` at once (each one query to all shards) and collect;
        a query nobody answered at all (no route yet) is sent again until the deadline."""
        tr = self.transport
        deadline = time.monotonic() + t
        for m in msgs:
            tr.encode(m)  # refuse what does not encode before waiting for a connection
        tr.ready(t, deadline)
        out = [_Fanout() for _ in msgs]
        todo = list(range(len(msgs)))
        while todo:
            if deadline - time.monotonic() <= 0:
                break
            handles = {i: tr.send(key[i] if isinstance(key, list) else key, tr.encode(msgs[i], deadline - time.monotonic()),
                                  deadline, t, fanout=True) for i in todo}
            for i, h in handles.items():
                if h is not None:
                    self._collect(h, reply_type, out[i])
            todo = [i for i in todo if out[i].replies == 0]
            if todo:
                time.sleep(min(RETRY_PAUSE_S, max(deadline - time.monotonic(), 0.0)))
        return out

    # ------------------------------------------------------------------ Memory: retrieval
    def retrieve_many(self, requests, *, timeout: float | None = None) -> list[list[RetrievalResult] | MemoryRejected]:
        """Every request as one fan-out query, all in flight at once; merged per request.  A
        request no shard answered raises MemoryUnavailable (as MemoryClient does)."""
        t = self._t(timeout)
        if not isinstance(requests, (list, tuple)) or not all(isinstance(r, RetrievalRequest) for r in requests):
            raise MemoryRejected(ErrorCode.BAD_REQUEST, "retrieve_many needs a list of RetrievalRequest")
        deadline = time.monotonic() + t
        out: list = [None] * len(requests)
        keys, msgs, idx = [], [], []  # one fan-out query per piece; idx: the request each belongs to
        for i, r in enumerate(requests):
            try:
                key = _keys.shard_fanout_key(r.bank, "retrieve")
                pieces = self.transport.retrieve_requests(r.queries, r.top_n, r.feature_space, r.delta, True,
                                                          self._schema_of(r.bank, deadline))
            except MemoryRejected as exc:
                out[i] = exc
                continue
            out[i] = []
            for m in pieces:
                keys.append(key)
                msgs.append(m)
                idx.append(i)
        remaining = max(deadline - time.monotonic(), 1e-3)
        for n, (i, f) in enumerate(zip(idx, self._fanout(keys, msgs, remaining, wire.RetrieveReply) if msgs else [])):
            if isinstance(out[i], MemoryRejected):
                continue  # an earlier piece of this request was refused
            if f.rejected is not None:
                out[i] = f.rejected
                continue
            if not f.ok:
                if f.bad:
                    out[i] = MemoryRejected(ErrorCode.INTERNAL, "no shard gave a usable answer: "
                                            + "; ".join(f"{s}: {w}" for s, w in sorted(f.bad.items())))
                    continue
                raise MemoryUnavailable(f"no shard of {list(self.shards)} answered {keys[n]} within {t * 1e3:.0f} ms")
            try:
                out[i] += self._merge(requests[i], f)
            except MemoryRejected as exc:
                out[i] = exc
        return out

    def _merge(self, req: RetrievalRequest, f: _Fanout) -> list[ShardedResult]:
        """The global top-N of each query over the shards that answered, gated by delta."""
        answered = sorted(f.ok)
        per_shard: dict[str, list[RetrievalResult]] = {}
        for s in answered:
            try:
                per_shard[s] = wire.results(f.ok[s])
            except MemoryRejected as exc:
                f.bad[s] = f"answer does not decode: {exc.message}"
        answered = [s for s in answered if s in per_shard]
        lengths = {len(v) for v in per_shard.values()}
        if len(lengths) > 1:
            raise reject(ErrorCode.INTERNAL, f"shards answered different numbers of results: "
                         f"{ {s: len(v) for s, v in per_shard.items()} }")
        if not answered:
            raise reject(ErrorCode.INTERNAL, "no shard gave a usable answer: " + "; ".join(f"{s}: {w}" for s, w in sorted(f.bad.items())))
        missing = tuple(s for s in self.shards if s not in per_shard)
        top_n = int(req.top_n)
        out: list[ShardedResult] = []
        for qi in range(lengths.pop()):
            rs = [per_shard[s][qi] for s in answered]
            for s, r in zip(answered, rs):
                if r.values is None or r.values.shape[:1] != r.ids.shape or r.similarities.shape != r.ids.shape:
                    raise reject(ErrorCode.INTERNAL, f"shard {s!r} answered a result without values for each id "
                                 "(is it an older memd that does not know ungated retrievals?)")
            ids = np.concatenate([r.ids for r in rs]).astype(np.int64, copy=False)  # (S*k,)
            sims = np.concatenate([r.similarities for r in rs]).astype(np.float32, copy=False)  # (S*k,)
            src = np.concatenate([np.full(len(r.ids), j) for j, r in enumerate(rs)])  # (S*k,) index into answered
            order = np.lexsort((ids, -sims))[:top_n]  # (k,) highest similarity first, then the lower id
            delta = float(rs[0].delta)
            s_top = sims[order]  # (k,)
            mean, ok = gate(s_top, delta)  # the bank's own gate, on the merged set
            vals = np.concatenate([r.values for r in rs])[order] if ok else None  # (k, L, N)
            out.append(ShardedResult(ids[order], s_top, mean, ok, delta, vals, partial=bool(missing),
                                     shards=tuple(answered), missing=missing, errors=tuple(sorted(f.bad.items()))))
            self._queue_usage(req.bank, [answered[j] for j in src[order]], ids[order], ok, mean, answered)
        return out

    # ------------------------------------------------------------------ usage reports
    def _queue_usage(self, bank: str, owners: list[str], ids: np.ndarray, reliable: bool, mean: float,
                     answered: list[str]) -> None:
        """Queue a merged retrieval's usage: a use or failure per id to its owner; the gate
        counters to the owner of the top-1 entry (or the first shard that answered)."""
        with self._lock:
            for owner, eid in zip(owners, ids.tolist()):
                rep = self._reports.setdefault((owner, bank), [[], [], 0, 0, 0.0])
                rep[0 if reliable else 1].append(eid)
            head = owners[0] if owners else answered[0]
            rep = self._reports.setdefault((head, bank), [[], [], 0, 0, 0.0])
            rep[2] += 1
            rep[3] += int(reliable)
            rep[4] += float(mean) if owners else 0.0

    def _report_loop(self) -> None:
        while not self._closed:
            self._report_wake.wait(self.report_interval_s)
            self._report_wake.clear()
            self.flush_usage()

    def flush_usage(self) -> int:
        """Send the queued usage reports now (fire and forget); returns how many were sent."""
        with self._lock:
            reports, self._reports = self._reports, {}
        sent = 0
        for (shard, bank), (used, failed, n, rel, ssum) in reports.items():
            for a in range(0, max(len(used), len(failed), 1), limits.MAX_INSERT_BATCH):
                first = a == 0
                msg = wire.UsageRequest(v=wire.SCHEMA_VERSION, used=used[a:a + limits.MAX_INSERT_BATCH],
                                        failed=failed[a:a + limits.MAX_INSERT_BATCH], retrievals=n if first else 0,
                                        reliable=rel if first else 0, similarity_sum=ssum if first else 0.0)
                try:
                    self.transport.fire(_keys.shard_bank_key(shard, bank, "usage"), msg, 5.0)
                    sent += 1
                except (MemoryUnavailable, MemoryRejected) as exc:
                    self.reports_dropped += 1
                    log.warning("usage report to shard %r not sent: %s", shard, exc)
        self.reports_sent += sent
        return sent

    # ------------------------------------------------------------------ Memory: admin
    def create_bank(self, schema: BankSchema, exist_ok: bool = False, *, timeout: float | None = None) -> BankSchema:
        """Create the bank on every shard (all must answer; retry with ``exist_ok`` after a partial one)."""
        t = self._t(timeout)
        if not isinstance(schema, BankSchema):
            raise MemoryRejected(ErrorCode.BAD_REQUEST, f"create_bank needs a BankSchema, got {type(schema).__name__}")
        out = self._each("create", lambda: wire.CreateRequest(v=wire.SCHEMA_VERSION, schema=wire.schema_wire(schema),
                                                              exist_ok=bool(exist_ok)), wire.SchemaReply, t)
        return wire.schema(out[self.shards[0]].schema)

    def list_banks(self, *, timeout: float | None = None) -> list[BankSchema]:
        """The banks of every shard that answers (one fan-out query), by name."""
        t = self._t(timeout)
        [f] = self._fanout(_keys.shard_fanout_key(_keys.ADMIN, "banks"), [wire.empty()], t, wire.BanksReply)
        if f.rejected is not None:
            raise f.rejected
        if not f.ok:
            raise MemoryUnavailable(f"no shard of {list(self.shards)} answered within {t * 1e3:.0f} ms")
        banks: dict[str, BankSchema] = {}
        for s in sorted(f.ok):
            for w in f.ok[s].banks:
                banks.setdefault(w.name, wire.schema(w))
        return [banks[n] for n in sorted(banks)]

    def insert(self, bank, keys, values, provenance, feature_space, *, request_id: str | None = None,
               timeout: float | None = None) -> list[int]:
        """Each entry to its shard (:func:`owners_of_entries`), acked after that shard's commit.
        A batch for several shards is first checked whole against the bank's schema (fetched
        once per bank), so a bad row is refused before any shard stores anything."""
        t = self._t(timeout)
        deadline = time.monotonic() + t
        rid = uuid.uuid4().hex if request_id is None else check_request_id(request_id)
        _keys.check_name(bank)
        single = isinstance(provenance, Provenance)
        if single or (isinstance(provenance, (list, tuple)) and provenance and all(isinstance(p, Provenance) for p in provenance)):
            k_arr, v_arr = np.asarray(keys), np.asarray(values)
            rows = (k_arr.shape[0] if k_arr.ndim == 2 else 1) if single else len(provenance)
            provs = [provenance] * rows if single else list(provenance)
            shaped = (k_arr.ndim == 2 and v_arr.ndim == 3 and k_arr.shape[0] == rows and v_arr.shape[0] == rows
                      and k_arr.dtype.kind in "fiu")
            if shaped or (rows == 1 and k_arr.ndim == 1 and k_arr.dtype.kind in "fiu"):
                owners = self.owners_of_entries(k_arr.reshape(rows, -1), provs)
            else:  # a shape its memd refuses with the bank's own message: any one shard will do
                owners = self.owners_of_entries(np.zeros((1, 1)), provs[:1])
            if len(set(owners)) == 1 or not shaped:
                groups = {owners[0]: None}  # one shard, or a shape its memd refuses with the bank's own message
            else:
                groups = {}
                for i, o in enumerate(owners):
                    groups.setdefault(o, []).append(i)
        else:
            raise MemoryRejected(ErrorCode.BAD_REQUEST, "provenance must be Provenance records")
        schema_of = self._schema_of(bank, deadline)
        if len(groups) > 1:  # several commits: the whole batch is checked first, so one bad row stores nothing anywhere
            schema_of().check_insert(k_arr, v_arr, provs, feature_space)
        out: dict[int, int] = {}
        whole: list[int] | None = None
        for shard, rows_of in groups.items():
            key = _keys.shard_bank_key(shard, bank, "insert")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise MemoryUnavailable(f"shard {shard!r}: no answer to the insert within {t * 1e3:.0f} ms "
                                        f"(retry with request_id={rid!r}: stored parts are not stored twice)")
            call = functools.partial(self._call, shard)  # (key, msg, reply_type, remaining): refusals name the shard
            if rows_of is None:
                msgs = self.transport.insert_requests(keys, values, provenance, feature_space, rid, schema_of)
                whole = self.transport.insert_pieces(key, msgs, t, deadline, call)
                continue
            sub = hashlib.blake2b(f"{rid}\0{shard}".encode(), digest_size=16).hexdigest()
            msgs = self.transport.insert_requests(k_arr[rows_of], v_arr[rows_of], [provs[i] for i in rows_of], feature_space,
                                                  sub, schema_of)
            out.update(zip(rows_of, self.transport.insert_pieces(key, msgs, t, deadline, call, retry_id=rid)))
        return whole if whole is not None else [out[i] for i in range(len(out))]

    def _by_owner(self, ids) -> dict[str, list[int]]:
        ids = check_ids(ids)
        groups: dict[str, list[int]] = {}
        for i in ids:
            s = self.owner_of_id(i)
            if s is not None:  # an id of no configured shard is in no bank: skipped, as unknown ids are
                groups.setdefault(s, []).append(i)
        return groups

    def feedback(self, bank, ids, success, *, request_id: str | None = None, timeout: float | None = None) -> int:
        t = self._t(timeout)
        _keys.check_name(bank)
        if not isinstance(success, bool):
            raise MemoryRejected(ErrorCode.BAD_REQUEST, f"success={success!r} must be a bool")
        rid = uuid.uuid4().hex if request_id is None else check_request_id(request_id)  # one id: each shard keeps its own
        return sum(self._call(s, _keys.shard_bank_key(s, bank, "feedback"),
                              wire.FeedbackRequest(v=wire.SCHEMA_VERSION, ids=g, success=success, request_id=rid), wire.FoundReply, t).found
                   for s, g in self._by_owner(ids).items())

    def delete(self, bank, ids, *, timeout: float | None = None) -> int:
        t = self._t(timeout)
        _keys.check_name(bank)
        return sum(self._call(s, _keys.shard_bank_key(s, bank, "delete"), wire.DeleteRequest(v=wire.SCHEMA_VERSION, ids=g),
                              wire.DeletedReply, t).deleted
                   for s, g in self._by_owner(ids).items())

    def prune(self, bank, criteria, dry_run=False, *, timeout: float | None = None) -> PruneReport:
        """Every shard prunes its own entries by the criteria; the reports are joined (by shard
        order).  ``keep`` would keep that many per shard, so it is refused here."""
        t = self._t(timeout)
        _keys.check_name(bank)
        if not isinstance(criteria, PruneCriteria):
            raise MemoryRejected(ErrorCode.BAD_REQUEST, f"prune needs PruneCriteria, got {type(criteria).__name__}")
        if criteria.keep is not None:
            raise MemoryRejected(ErrorCode.BAD_REQUEST, f"prune keep={criteria.keep} is per bank and a sharded bank has one "
                                 "per shard: prune by age, usage or failure ratio instead")
        out = self._each("prune", lambda: wire.PruneRequest(v=wire.SCHEMA_VERSION, criteria=wire.criteria_wire(criteria),
                                                            dry_run=bool(dry_run)), wire.PruneReply, t, bank=bank)
        reps = [wire.report(out[s]) for s in self.shards]
        return PruneReport(dry_run=bool(dry_run), ids=[i for r in reps for i in r.ids], reasons=[w for r in reps for w in r.reasons])

    def stats(self, bank=None, *, timeout: float | None = None) -> dict:
        """Totals over the shards that answer: one bank's (``bank``), or ``{"banks": {...}}``;
        each with ``shards`` (each shard's own stats, None when it did not answer), ``missing``
        and ``partial``.  A bank total sums entries, capacity, inserts, retrievals (the merged
        ones, reported back), reliable, feedback, prunes and robots; latency is the slowest shard's."""
        t = self._t(timeout)
        if bank is not None:
            [f] = self._fanout(_keys.shard_fanout_key(bank, "stats"), [wire.empty()], t, wire.Stats)
        else:
            [f] = self._fanout(_keys.shard_fanout_key(_keys.ADMIN, "stats"), [wire.empty()], t, wire.Stats)
        if f.rejected is not None:
            raise f.rejected
        if not f.ok:
            raise MemoryUnavailable(f"no shard of {list(self.shards)} answered stats within {t * 1e3:.0f} ms")
        missing = sorted(s for s in self.shards if s not in f.ok)
        if bank is not None:
            return _total_bank({s: f.ok.get(s) for s in self.shards}, missing)
        names = sorted({n for st in f.ok.values() for n in st.get("banks", {})})
        banks = {n: _total_bank({s: (f.ok[s]["banks"].get(n) if s in f.ok else None) for s in self.shards}, missing)
                 for n in names}
        servers = {s: (f.ok[s].get("server") if s in f.ok else None) for s in self.shards}
        return {"banks": banks, "shards": servers, "missing": missing, "partial": bool(missing)}

    def entries(self, bank, offset=0, limit=100, with_arrays=False, *, timeout: float | None = None) -> list[EntryInfo]:
        """Entries ordered by id across the shards (a shard's ids all sort by its tag), a page at a
        time; every shard must answer (their sizes place the page)."""
        t = self._t(timeout)
        _keys.check_name(bank)
        offset, limit = check_int_arg(offset, "offset", 0), check_int_arg(limit, "limit", 0, limits.MAX_LIST_LIMIT)
        sizes = self._each("stats", wire.empty, wire.Stats, t, bank=bank)
        out: list[EntryInfo] = []
        start = 0
        for s in sorted(self.shards, key=shard_tag):
            n = int(sizes[s]["entries"])
            lo, hi = max(offset - start, 0), min(offset + limit - start, n)
            if lo < hi:
                r = self._call(s, _keys.shard_bank_key(s, bank, "entries"), wire.EntriesRequest(
                    v=wire.SCHEMA_VERSION, offset=lo, limit=hi - lo, with_arrays=bool(with_arrays)), wire.EntriesReply, t)
                out += [wire.entry(e) for e in r.entries]
            start += n
        return out

    def entry(self, bank, entry_id, *, timeout: float | None = None) -> EntryInfo:
        t = self._t(timeout)
        _keys.check_name(bank)
        eid = check_int_arg(entry_id, "entry id")
        s = self.owner_of_id(eid)
        if s is None:
            raise MemoryRejected(ErrorCode.NOT_FOUND, f"entry id {eid} belongs to no shard of {list(self.shards)} "
                                 f"(its id space tag is {tag_of_id(eid)})")
        return wire.entry(self._call(s, _keys.shard_bank_key(s, bank, "entry"), wire.EntryRequest(v=wire.SCHEMA_VERSION, id=eid),
                                     wire.EntryReply, t).entry)

    def shards_alive(self, timeout: float | None = None) -> dict[str, list[str]]:
        """Per expected shard, the ids of the memd servers whose shard liveliness token is
        visible now (an empty list: that shard is down); a token of an unexpected shard is listed
        under its own name too."""
        t = self._t(timeout)
        out: dict[str, list[str]] = {s: [] for s in self.shards}
        if self.session is None:
            return out
        for reply in self.session.liveliness().get(_keys.shard_liveliness_wildcard(), timeout=t):
            if reply.ok is not None:
                try:
                    shard, server = _keys.parse_shard_liveliness(str(reply.ok.key_expr))
                except MemoryRejected:
                    continue
                out.setdefault(shard, []).append(server)
        return {s: sorted(v) for s, v in out.items()}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._report_wake.set()
        self._reporter.join()
        self.flush_usage()  # what is queued goes out before the session closes
        self.transport.close()


_SUMMED = ("entries", "capacity", "inserts", "retrievals", "reliable", "feedback", "shard_searches")


def _total_bank(per_shard: dict[str, dict | None], missing: list[str]) -> dict:
    """One bank's stats summed over its shards (see :meth:`ShardedMemory.stats`)."""
    got = [st for st in per_shard.values() if st is not None]
    first = got[0]
    tot = {"name": first["name"], "schema": first["schema"]}
    for k in _SUMMED:
        tot[k] = sum(int(st.get(k, 0)) for st in got)
    sim_sum = sum((st["mean_similarity"] or 0.0) * st["retrievals"] for st in got)
    tot["reliable_fraction"] = tot["reliable"] / tot["retrievals"] if tot["retrievals"] else None
    tot["mean_similarity"] = sim_sum / tot["retrievals"] if tot["retrievals"] else None
    tot["prunes"] = {r: sum(st["prunes"][r] for st in got) for r in first["prunes"]}
    robots: dict[str, int] = {}
    for st in got:
        for r, c in st["robots"].items():
            robots[r] = robots.get(r, 0) + c
    tot["robots"] = dict(sorted(robots.items()))
    p50 = [st["latency_us"]["p50"] for st in got if st["latency_us"]["p50"] is not None]
    p99 = [st["latency_us"]["p99"] for st in got if st["latency_us"]["p99"] is not None]
    tot["latency_us"] = {"p50": max(p50) if p50 else None, "p99": max(p99) if p99 else None,
                         "window": sum(st["latency_us"]["window"] for st in got)}
    tot["shards"] = per_shard
    tot["missing"] = list(missing)
    tot["partial"] = bool(missing)
    return tot
