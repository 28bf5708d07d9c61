"""Request and reply schemas shared by server and client.

The dataclasses below are the records every side works with, each with its range checks
(``__post_init__``).  On the network every message is a msgspec Struct of
:mod:`skillmemo.protocol.wire` (a msgpack map with ``"v": SCHEMA_VERSION``), and each record
crosses it through one converter pair there (``wire.schema_wire`` / ``wire.schema`` and so on).
``BankSchema.to_wire``/``from_wire`` is the schema's plain-map form for JSON (the store's
schema column, stats, export headers) and ``EntryInfo.to_wire`` an entry's map for the CLI's
JSON view; neither is used on the network.  Arrays travel as explicit (dtype, shape, bytes) triples, never pickled.

Shapes, for a bank with key dim d, N experts and segment length L:

* key            (d,)        float32    mean of h_t over the segment
* value          (L, N)      float32    gate g(h_t) for each step of the segment
* insert keys    (B, d)      values (B, L, N)
* queries        (Q, d)
* result values  (n, L, N)   only when ``reliable``
"""

from __future__ import annotations

import re
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from . import defaults, limits
from .config import is_int, is_number
from .errors import ErrorCode, reject
from .keys import check_name

# 2: typed messages (protocol/wire.py); same map layout, arrays as before, strict field types.
# Every request and reply is now a declared Struct (issue 20) with the same field names and map
# layout as the v2 maps before, so peers of either side still understand each other: no bump.
SCHEMA_VERSION = 2

# Every timestamp on the wire (Unix seconds) lies in [0, MAX_TIMESTAMP]: 9999-12-31 23:59:59 UTC,
# a fixed bound (not "now + slack"), so validation never depends on a clock and every accepted
# value converts to a calendar date and to MCAP's uint64 nanoseconds after clamping.
MAX_TIMESTAMP = 253402300799.0

INDEX_KINDS = ("auto", "exact", "ivf")  # BankSchema.index


def _req(d: dict, name: str, types: type | tuple[type, ...], what: str) -> Any:
    if not isinstance(d, dict):
        raise reject(ErrorCode.BAD_REQUEST, f"{what} must be a map, got {type(d).__name__}")
    if name not in d:
        raise reject(ErrorCode.BAD_REQUEST, f"{what}: missing field {name!r}")
    val = d[name]
    if isinstance(val, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
        raise reject(ErrorCode.BAD_REQUEST, f"{what}.{name} must be {types}, got bool")
    if not isinstance(val, types):
        raise reject(ErrorCode.BAD_REQUEST, f"{what}.{name} must be {types}, got {type(val).__name__}")
    return val


def _opt(d: dict, name: str, types, what: str, default=None):
    if d.get(name) is None:
        return default
    return _req(d, name, types, what)


# ---------------------------------------------------------------------------- request envelope
# Two fields any request map may carry besides its own:
#
# * ``request_id`` (insert): a client-chosen id, 1 to MAX_REQUEST_ID_LEN of [A-Za-z0-9_.:-].
#   memd stores it with the entries in the same transaction; the same id again (a retry, or the
#   client re-sending after a lost reply) is answered with the original ids and stores nothing;
#   the same id with different content is refused with ``request_id_reused``.
# * ``deadline_ms``: how many milliseconds the client waits for the answer, counted from when it
#   sent the request, and ``sent_at``: the client's clock (Unix seconds) when it sent it.  memd
#   drops a request (answering ``expired``) that is still queued ``deadline_ms`` after it arrived
#   (its own clock: no agreement needed), or whose ``sent_at + deadline_ms`` has passed on memd's
#   clock by more than memd's clock tolerance (catches requests that waited before memd read
#   them, e.g. in a socket while memd was stopped; needs clocks that agree within it).
#   Both are declared, with their ranges, on every typed request (protocol/wire.py, Request).
_REQUEST_ID_RE = re.compile(f"[A-Za-z0-9_.:-]{{1,{limits.MAX_REQUEST_ID_LEN}}}")


def check_request_id(request_id: Any) -> str:
    """An insert's request id: a string of 1 to MAX_REQUEST_ID_LEN characters [A-Za-z0-9_.:-]."""
    if not isinstance(request_id, str) or _REQUEST_ID_RE.fullmatch(request_id) is None:
        raise reject(ErrorCode.BAD_REQUEST, f"request_id={request_id!r} must be a string of 1 to "
                     f"{limits.MAX_REQUEST_ID_LEN} characters [A-Za-z0-9_.:-]")
    return request_id


def check_ids(ids: Any) -> list[int]:
    """An id list argument (feedback, delete): a list, tuple or array of at most MAX_INSERT_BATCH
    integers (not bools).  In-process and sharded memories check it alike, with the same messages."""
    if isinstance(ids, np.ndarray):
        ids = ids.tolist()
    if not isinstance(ids, (list, tuple)):
        raise reject(ErrorCode.BAD_REQUEST, f"ids must be a list of integers, got {type(ids).__name__}")
    if len(ids) > limits.MAX_INSERT_BATCH:
        raise reject(ErrorCode.TOO_LARGE, f"{len(ids)} ids exceed the limit {limits.MAX_INSERT_BATCH}")
    for i in ids:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise reject(ErrorCode.BAD_REQUEST, f"ids must be integers, got {i!r}")
    return [int(i) for i in ids]


def check_int_arg(v: Any, what: str, lo: int | None = None, hi: int | None = None) -> int:
    """An integer argument (not a bool) within [lo, hi]: below ``lo`` or not an integer is
    ``bad_request``, beyond ``hi`` is ``too_large``."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or (lo is not None and v < lo):
        bound = f" >= {lo}" if lo is not None else ""
        raise reject(ErrorCode.BAD_REQUEST, f"{what}={v!r} must be an integer{bound}" + (f" and <= {hi}" if hi is not None else ""))
    if hi is not None and v > hi:
        raise reject(ErrorCode.TOO_LARGE, f"{what}={v!r} must be an integer >= {lo} and <= {hi}")
    return int(v)


def _tag(value: Any, name: str) -> str:
    if not isinstance(value, str):
        raise reject(ErrorCode.BAD_REQUEST, f"provenance.{name} must be a string, got {type(value).__name__}")
    if len(value) > limits.MAX_TAG_LEN:
        raise reject(ErrorCode.TOO_LARGE, f"provenance.{name} longer than {limits.MAX_TAG_LEN} chars")
    return value


GATE_SUM_TOL = 1e-3  # each value row must be a distribution over experts, up to this


def as_float_array(x, what: str) -> np.ndarray:
    """An array argument as float32 (no copy when it is already); refuses what is not numeric."""
    try:
        arr = np.asarray(x)
    except (ValueError, TypeError) as exc:
        raise reject(ErrorCode.BAD_REQUEST, f"{what} is not an array: {exc}") from None
    if arr.dtype.kind not in "fiu" or arr.dtype.kind == "b":
        raise reject(ErrorCode.BAD_REQUEST, f"{what} must be numeric, got dtype {arr.dtype}")
    return arr.astype(np.float32, copy=False)


@dataclass(frozen=True)
class BankSchema:
    """The fixed shape of a bank. Everything inserted or queried must fit it."""

    name: str
    key_dim: int  # d
    n_experts: int  # N
    segment_len: int  # L
    feature_space: str  # fingerprint of the encoder that produced the keys
    capacity: int = defaults.CAPACITY  # M_max
    delta: float = defaults.DELTA  # reliability threshold on the mean top-N cosine similarity
    # search index: "exact" (a scan), "ivf" (inverted file, approximate) or "auto" (exact below
    # the measured crossover, IVF above); a map without it means "auto"
    index: str = "auto"

    def __post_init__(self):
        check_name(self.name, "bank")
        check_name(self.feature_space, "feature_space")
        for fname, hi in (
            ("key_dim", limits.MAX_KEY_DIM),
            ("n_experts", limits.MAX_EXPERTS),
            ("segment_len", limits.MAX_SEGMENT_LEN),
            ("capacity", limits.MAX_CAPACITY),
        ):
            v = getattr(self, fname)
            if not is_int(v) or not 1 <= int(v) <= hi:
                raise reject(ErrorCode.BAD_REQUEST, f"schema.{fname}={v!r} must be an integer in [1, {hi}]")
            object.__setattr__(self, fname, int(v))
        d = self.delta
        if not is_number(d) or not -1.0 <= d <= 1.0:
            raise reject(ErrorCode.BAD_REQUEST, f"schema.delta={d!r} must be a finite number in [-1, 1]")
        object.__setattr__(self, "delta", float(d))
        if not isinstance(self.index, str) or self.index not in INDEX_KINDS:
            raise reject(ErrorCode.BAD_REQUEST, f"schema.index={self.index!r} must be one of {list(INDEX_KINDS)}")

    # ------------------------------------------------------------------ what fits the bank
    # The bank's checks (memory_server/bank.py calls these), here so that a client that must
    # split a batch over several messages (client/transport.py) refuses it whole, with the
    # bank's own error, before it sends any piece.
    def check_space(self, feature_space: str) -> None:
        if not isinstance(feature_space, str):
            raise reject(ErrorCode.BAD_REQUEST, f"feature_space={feature_space!r} must be a string (a feature-space id)")
        if feature_space != self.feature_space:
            raise reject(
                ErrorCode.FEATURE_SPACE_MISMATCH,
                f"bank {self.name!r} holds keys of feature space {self.feature_space!r}, request is in {feature_space!r}",
            )

    def check_insert(self, keys, values, provenance, feature_space: str):
        """Check an insert against this schema; returns (keys (B,d), values (B,L,N), [Provenance])."""
        self.check_space(feature_space)
        k = as_float_array(keys, "keys")
        v = as_float_array(values, "values")
        if k.ndim == 1:
            k = k[None]
        if v.ndim == 2:
            v = v[None]
        if k.ndim != 2 or k.shape[1] != self.key_dim:
            raise reject(ErrorCode.DIM_MISMATCH, f"keys of shape {tuple(np.shape(keys))} do not fit bank {self.name!r}: need (B, {self.key_dim})")
        B = k.shape[0]
        if v.shape != (B, self.segment_len, self.n_experts):
            raise reject(
                ErrorCode.DIM_MISMATCH,
                f"values of shape {tuple(np.shape(values))} do not fit bank {self.name!r}: need ({B}, {self.segment_len}, {self.n_experts})",
            )
        if B == 0:
            raise reject(ErrorCode.BAD_REQUEST, "insert of zero entries")
        if B > limits.MAX_INSERT_BATCH:
            raise reject(ErrorCode.TOO_LARGE, f"insert batch of {B} exceeds {limits.MAX_INSERT_BATCH}")
        if B > self.capacity:
            raise reject(ErrorCode.TOO_LARGE, f"insert batch of {B} exceeds bank capacity {self.capacity}")
        if not np.isfinite(k).all():
            raise reject(ErrorCode.NOT_FINITE, "keys contain NaN or Inf")
        if not np.isfinite(v).all():
            raise reject(ErrorCode.NOT_FINITE, "values contain NaN or Inf")
        norms = np.linalg.norm(k, axis=1)
        if (norms <= 1e-12).any() or not np.isfinite(norms).all():
            raise reject(ErrorCode.BAD_REQUEST, f"key {int(np.argmin(norms))} has zero (or overflowing) norm; cosine similarity is undefined")
        if (v < 0).any() or np.abs(v.sum(axis=2) - 1.0).max() > GATE_SUM_TOL:
            raise reject(ErrorCode.BAD_REQUEST, "values must be gate distributions: non-negative, each step summing to 1 over experts")
        if isinstance(provenance, Provenance):
            provs = [provenance] * B
        else:
            provs = list(provenance)
            if len(provs) != B:
                raise reject(ErrorCode.BAD_REQUEST, f"{len(provs)} provenance records for {B} entries")
            if not all(isinstance(p, Provenance) for p in provs):
                raise reject(ErrorCode.BAD_REQUEST, "provenance must be Provenance records")
        return k, v, provs

    def check_queries(self, queries, top_n, feature_space: str, delta):
        """Check a retrieval against this schema; returns (unit queries (Q, d), top_n, delta).

        One pass gives the squared norms; finiteness is checked on them (a NaN or Inf in a query
        makes its norm non-finite), so a good query costs one reduction and one division."""
        self.check_space(feature_space)
        q = queries if type(queries) is np.ndarray and queries.dtype == np.float32 else as_float_array(queries, "queries")
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != self.key_dim:
            raise reject(
                ErrorCode.DIM_MISMATCH,
                f"queries of shape {tuple(np.shape(queries))} do not fit bank {self.name!r}: need (Q, {self.key_dim})",
            )
        if q.shape[0] == 0:
            raise reject(ErrorCode.BAD_REQUEST, "retrieve with zero queries")
        if q.shape[0] > limits.MAX_QUERY_BATCH:
            raise reject(ErrorCode.TOO_LARGE, f"{q.shape[0]} queries exceed the batch limit {limits.MAX_QUERY_BATCH}")
        ss = np.einsum("ij,ij->i", q, q)  # (Q,) squared norms, row by row (the same for a row alone or in a batch)
        if not np.isfinite(ss).all():
            if not np.isfinite(q).all():
                raise reject(ErrorCode.NOT_FINITE, "queries contain NaN or Inf")
            raise reject(ErrorCode.BAD_REQUEST, "a query has zero (or overflowing) norm; cosine similarity is undefined")
        if (ss <= 1e-24).any():
            raise reject(ErrorCode.BAD_REQUEST, "a query has zero (or overflowing) norm; cosine similarity is undefined")
        if not is_int(top_n) or not 1 <= top_n <= limits.MAX_TOP_N:
            raise reject(ErrorCode.BAD_REQUEST if not is_int(top_n) or top_n < 1 else ErrorCode.TOO_LARGE,
                         f"top_n={top_n!r} must be an integer in [1, {limits.MAX_TOP_N}]")
        if delta is None:
            delta = self.delta
        elif not is_number(delta) or not -1 <= delta <= 1:
            raise reject(ErrorCode.BAD_REQUEST, f"delta={delta!r} must be a finite number in [-1, 1]")
        return q / np.sqrt(ss)[:, None], int(top_n), float(delta)  # (Q, d) float32

    def to_wire(self) -> dict:
        """The plain map of the store's schema column, stats and exports (JSON); the network's
        form is ``wire.SchemaWire`` (``wire.schema_wire`` / ``wire.schema``)."""
        return asdict(self)

    @classmethod
    def from_wire(cls, d: dict) -> "BankSchema":
        w = "schema"
        return cls(
            name=_req(d, "name", str, w),
            key_dim=_req(d, "key_dim", int, w),
            n_experts=_req(d, "n_experts", int, w),
            segment_len=_req(d, "segment_len", int, w),
            feature_space=_req(d, "feature_space", str, w),
            capacity=_opt(d, "capacity", int, w, defaults.CAPACITY),
            delta=_opt(d, "delta", (int, float), w, defaults.DELTA),
            index=_opt(d, "index", str, w, "auto"),
        )


@dataclass(frozen=True)
class Provenance:
    """Where an entry came from. ``created`` is Unix seconds; 0 means "stamp on insert"."""

    robot_id: str = ""
    task: str = ""
    episode: str = ""
    created: float = 0.0

    def __post_init__(self):
        for n in ("robot_id", "task", "episode"):
            _tag(getattr(self, n), n)
        c = self.created
        if not is_number(c) or not 0 <= c <= MAX_TIMESTAMP:
            raise reject(ErrorCode.BAD_REQUEST,
                         f"provenance.created={c!r} must be Unix seconds in [0, {MAX_TIMESTAMP:.0f}] (year 9999)")
        object.__setattr__(self, "created", float(c))

    @classmethod
    def stored(cls, robot_id: str, task: str, episode: str, created: float) -> "Provenance":
        """Provenance as a store or a server reply holds it, unchecked: for showing what is
        there (a value written before the bounds existed must still list), never for inserts."""
        p = object.__new__(cls)
        for n, v in (("robot_id", robot_id), ("task", task), ("episode", episode), ("created", float(created))):
            object.__setattr__(p, n, v)
        return p

    def stamped(self, now: float | None = None) -> "Provenance":
        if self.created > 0:
            return self
        return Provenance(self.robot_id, self.task, self.episode, time.time() if now is None else now)



@dataclass
class RetrievalResult:
    """The answer for one query.

    ``ids`` (n,) int64 and ``similarities`` (n,) float32 are sorted by similarity, descending
    (ties broken by the lower id); n = min(top_n, entries in the bank).  ``values`` (n, L, N)
    float32 is present only when ``reliable`` is true.
    """

    ids: np.ndarray
    similarities: np.ndarray
    mean_similarity: float
    reliable: bool
    delta: float
    values: np.ndarray | None = None


def gate(sims: np.ndarray, delta: float) -> tuple[float, bool]:
    """The reliability check of one retrieval, the one copy every memory applies (the bank, and
    the sharded client on its merged top-N): ``sims`` (k,) float32, the top-k similarities ->
    (their mean, summed in float32, and whether it reaches ``delta``).  No entries: (0.0, False)."""
    k = sims.shape[0]
    if k == 0:
        return 0.0, False
    mean = float(sims.sum() / k)  # what np.mean computes (float32), without its Python wrapper
    return mean, mean >= delta


def gate_many(sims: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gate` for a batch: ``sims`` (Q, k), k >= 1 -> mean (Q,) float32 and reliable (Q,)
    bool (the mean compared in float64, as :func:`gate` compares its float)."""
    mean = sims.mean(axis=1)  # (Q,)
    return mean, mean.astype(np.float64) >= delta


@dataclass(frozen=True)
class PruneCriteria:
    """Explicit prune. An entry is removed if it matches ANY of the given criteria.

    * ``older_than_s``: created more than this many seconds ago;
    * ``unused_for_s``: not used (reliably retrieved) for this long — entries never used count
      from their creation;
    * ``min_failure_ratio``: failures / (uses + failures) >= this, among entries with at least
      ``min_lookups`` lookups;
    * ``keep``: after the above, keep at most this many entries, removing the lowest utility
      first (see ``utility`` in the memory server's bank module).
    """

    older_than_s: float | None = None
    unused_for_s: float | None = None
    min_failure_ratio: float | None = None
    min_lookups: int = 1
    keep: int | None = None

    def __post_init__(self):
        for n in ("older_than_s", "unused_for_s", "min_failure_ratio"):
            v = getattr(self, n)
            if v is None:
                continue
            if not is_number(v) or v < 0:
                raise reject(ErrorCode.BAD_REQUEST, f"prune.{n}={v!r} must be a finite number >= 0")
            object.__setattr__(self, n, float(v))
        if self.min_failure_ratio is not None and self.min_failure_ratio > 1:
            raise reject(ErrorCode.BAD_REQUEST, f"prune.min_failure_ratio={self.min_failure_ratio} must be <= 1")
        for n in ("min_lookups", "keep"):
            v = getattr(self, n)
            if v is None:
                continue
            if not is_int(v) or v < 0:
                raise reject(ErrorCode.BAD_REQUEST, f"prune.{n}={v!r} must be an integer >= 0")
            object.__setattr__(self, n, int(v))

    def is_empty(self) -> bool:
        return all(getattr(self, n) is None for n in ("older_than_s", "unused_for_s", "min_failure_ratio", "keep"))


@dataclass
class PruneReport:
    """What a prune removed (or, for a dry run, would remove): ids and reason per id."""

    dry_run: bool
    ids: list[int] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)  # "age" | "unused" | "failure" | "keep"


@dataclass
class EntryInfo:
    """One entry's metadata and usage, optionally with its arrays."""

    id: int
    provenance: Provenance
    uses: int
    failures: int
    last_used: float  # 0 = never used
    successes: int  # outcomes reported back through feedback
    outcome_failures: int
    key: np.ndarray | None = None  # (d,)
    value: np.ndarray | None = None  # (L, N)

    def to_wire(self) -> dict:
        """The entry as a plain map (the CLI's JSON view); the wire's and export files' form is
        ``wire.EntryWire`` / ``wire.EntryRecord`` (``wire.entry_wire`` / ``wire.entry``)."""
        return {
            "id": int(self.id),
            "prov": asdict(self.provenance),
            "uses": int(self.uses),
            "failures": int(self.failures),
            "last_used": float(self.last_used),
            "successes": int(self.successes),
            "outcome_failures": int(self.outcome_failures),
            "key": self.key,
            "value": self.value,
        }
