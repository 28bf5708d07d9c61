"""Typed wire messages: msgspec Structs that validate as they decode; the one form of every message.

Every request memd accepts, every reply it sends (stats aside: JSON, so any Zenoh tool reads
them) and its error reply is a declared :class:`msgspec.Struct` below, and each record of
:mod:`~skillmemo.protocol.schema` crosses the wire through exactly one pair of converters here
(``schema_wire``/``schema``, ``provenance_wire``/``provenance``, ``criteria_wire``/``criteria``,
``report_wire``/``report``, ``entry_wire``/``entry``, ``result_wire``/``result``,
``error_wire``/``error``).  The records keep their range checks (``__post_init__``), so a
decoded message becomes a record only through them.  A payload is decoded straight into its type by a
prebuilt :class:`msgspec.msgpack.Decoder` (strict types: no bool for an int, no str for a
float; unknown fields refused), so a wrong field is refused with a message naming it
(``Expected `int`, got `str` - at `$.top_n```) before anything runs.

On the wire a message is a msgpack map with ``"v": SCHEMA_VERSION`` (so any msgpack tool, and
the generic map codec :mod:`~skillmemo.protocol.codec`, read it) and an array is msgpack
extension ``ARRAY_EXT`` holding ``[dtype, shape, raw]``: the raw little-endian C-order bytes,
decoded with ``np.frombuffer`` (no copy) after dtype, shape and size are checked.  This module
holds the one array encoding (:func:`array`, :func:`ndarray`); the codec uses it.  Finiteness
and fit to the bank are checked by the bank (``not_finite``, ``dim_mismatch``).

Errors: bytes that are not msgpack -> ``bad_payload``; a map whose ``v`` is not this version
(an old or foreign client) -> ``bad_version``; a field missing or of the wrong type -> ``bad_request``.

Example::

    >>> import numpy as np
    >>> from skillmemo.protocol import wire
    >>> data = wire.encode(wire.RetrieveRequest(v=wire.SCHEMA_VERSION, q=wire.array(np.ones(4, np.float32)), top_n=2,
    ...                                          feature_space="fs"))
    >>> req = wire.decode_request("retrieve", data)
    >>> wire.ndarray(req.q, "q").shape, req.top_n
    ((4,), 2)
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Optional, Union

import msgpack
import msgspec
import numpy as np

from . import limits
from .errors import ErrorCode, MemoryBusy, MemoryRejected, reject
from .schema import (
    MAX_TIMESTAMP,
    SCHEMA_VERSION,
    BankSchema,
    EntryInfo,
    PruneCriteria,
    PruneReport,
    Provenance,
    RetrievalResult,
)

ARRAY_EXT = 1
MAX_NDIM = 8
ALLOWED_DTYPES = frozenset({"<f4", "<f8", "<i8", "<i4", "<u8", "|u1", "|b1", "<f2"})
Ext = msgspec.msgpack.Ext


class ArrayExt:
    """An array field as decoded: the msgpack extension's code and a view of its bytes in the
    payload (``memoryview``), not a copy.  msgspec's own :class:`Ext` copies its data, and a copy
    of an 8 MB array held the GIL for 11-18 ms; every decoder here turns extensions into this
    (``ext_hook``), and :func:`ndarray` reads it, or an :class:`Ext` (a message built to be sent
    carries Ext objects in these fields: they encode as the same extension)."""

    __slots__ = ("code", "data")

    def __init__(self, code: int, data: memoryview):
        self.code = code
        self.data = data


def _ext_view(code: int, data: memoryview) -> ArrayExt:
    return ArrayExt(code, data)

_DeadlineMs = Annotated[float, msgspec.Meta(gt=0, le=limits.MAX_DEADLINE_MS)]
_SentAt = Annotated[float, msgspec.Meta(ge=0, le=MAX_TIMESTAMP)]


class _Array(msgspec.Struct, array_like=True, forbid_unknown_fields=True):
    """The body of an ARRAY_EXT extension: ``[dtype, shape, raw]``.  ``raw`` is decoded as a
    view of the extension's bytes (as the extension is a view of the payload's), not a copy."""

    dtype: str
    shape: Annotated[list[Annotated[int, msgspec.Meta(ge=0)]], msgspec.Meta(max_length=MAX_NDIM)]
    raw: memoryview


# ---------------------------------------------------------------------------- requests
class Request(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """The envelope every request carries: the version, and the optional deadline fields
    (see :mod:`~skillmemo.protocol.schema`: ``deadline_ms`` in (0, MAX_DEADLINE_MS], ``sent_at``
    Unix seconds in [0, MAX_TIMESTAMP])."""

    v: int
    deadline_ms: Optional[_DeadlineMs] = None
    sent_at: Optional[_SentAt] = None


class RetrieveRequest(Request, kw_only=True):
    q: ArrayExt  # (d,) or (Q, d) float32
    top_n: int
    feature_space: str
    delta: Optional[float] = None
    # True: a sharded client asks one shard for its own top-N to merge (client/sharded.py):
    # every result carries its values whatever its mean, and the shard counts no use or failure
    # (the client gates the merged set and reports what it used with a UsageRequest).
    # Absent or False: the one-memd retrieval, gated and counted by the server.
    ungated: Optional[bool] = None


class UsageRequest(Request, kw_only=True):
    """What a sharded client used of one shard's entries after merging: each id in ``used``
    counts a use (a reliable merged retrieval), each in ``failed`` a reliability failure; an id
    listed n times counts n times, as n single-memd retrievals would."""

    used: list[int] = []
    failed: list[int] = []
    # the gate counters of the merged retrievals this report stands for (each merged retrieval is
    # reported to exactly one shard, so the shards' bank counters sum to the fleet's)
    retrievals: int = 0
    reliable: int = 0
    similarity_sum: float = 0.0


class ProvenanceWire(msgspec.Struct, forbid_unknown_fields=True):
    """A Provenance; lengths and the timestamp range are checked by Provenance itself."""

    robot_id: str = ""
    task: str = ""
    episode: str = ""
    created: float = 0.0


class InsertRequest(Request, kw_only=True):
    keys: ArrayExt  # (B, d)
    values: ArrayExt  # (B, L, N)
    prov: Union[ProvenanceWire, list[ProvenanceWire]]
    feature_space: str
    request_id: Optional[str] = None


class FeedbackRequest(Request, kw_only=True):
    ids: list[int]
    success: bool
    request_id: Optional[str] = None  # a retry with the same id is counted once (Memory.feedback)


class DeleteRequest(Request, kw_only=True):
    ids: list[int]


class CriteriaWire(msgspec.Struct, forbid_unknown_fields=True):
    """A PruneCriteria; ranges are checked by PruneCriteria itself."""

    older_than_s: Optional[float] = None
    unused_for_s: Optional[float] = None
    min_failure_ratio: Optional[float] = None
    min_lookups: int = 1
    keep: Optional[int] = None


class PruneRequest(Request, kw_only=True):
    criteria: CriteriaWire
    dry_run: bool = False


class EntriesRequest(Request, kw_only=True):
    offset: int = 0
    limit: int = 100
    with_arrays: bool = False


class EntryRequest(Request, kw_only=True):
    id: int


class SchemaWire(msgspec.Struct, forbid_unknown_fields=True):
    """A BankSchema map; ranges are checked by BankSchema itself."""

    name: str
    key_dim: int
    n_experts: int
    segment_len: int
    feature_space: str
    capacity: Optional[int] = None
    delta: Optional[float] = None
    index: Optional[str] = None


class CreateRequest(Request, kw_only=True):
    schema: SchemaWire
    exist_ok: bool = False


class EmptyRequest(Request, kw_only=True):
    """banks, stats: nothing but the envelope."""



REQUESTS: dict[str, type[Request]] = {
    "retrieve": RetrieveRequest, "usage": UsageRequest, "insert": InsertRequest, "feedback": FeedbackRequest, "delete": DeleteRequest,
    "prune": PruneRequest, "entries": EntriesRequest, "entry": EntryRequest, "create": CreateRequest,
    "banks": EmptyRequest, "stats": EmptyRequest, "stats*": EmptyRequest,
}
_DECODERS = {op: msgspec.msgpack.Decoder(t, ext_hook=_ext_view) for op, t in REQUESTS.items()}


# ---------------------------------------------------------------------------- replies
class ResultWire(msgspec.Struct, forbid_unknown_fields=True):
    ids: ArrayExt  # (n,) int64
    sims: ArrayExt  # (n,) float32
    mean: float
    reliable: bool
    delta: float
    values: Optional[ArrayExt] = None  # (n, L, N) float32, only when reliable


class Reply(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """The envelope every msgpack reply carries: the version (checked on decode)."""

    v: int = SCHEMA_VERSION


class RetrieveReply(Reply, kw_only=True):
    results: list[ResultWire]


class InsertReply(Reply, kw_only=True):
    ids: ArrayExt  # (B,) int64


class SchemaReply(Reply, kw_only=True):
    """create"""

    schema: SchemaWire


class BanksReply(Reply, kw_only=True):
    banks: list[SchemaWire]


class FoundReply(Reply, kw_only=True):
    """feedback, usage: how many of the ids were found"""

    found: int


class DeletedReply(Reply, kw_only=True):
    deleted: int


class PruneReply(Reply, kw_only=True):
    dry_run: bool
    ids: list[int]
    reasons: list[str]  # "age" | "unused" | "failure" | "keep", one per id


class EntryWire(msgspec.Struct, forbid_unknown_fields=True):
    id: int
    prov: ProvenanceWire
    uses: int
    failures: int
    last_used: float
    successes: int
    outcome_failures: int
    key: Optional[ArrayExt] = None  # (d,) float32
    value: Optional[ArrayExt] = None  # (L, N) float32


class EntryRecord(EntryWire, kw_only=True):
    """One entry of a bank export file (memory_server/bank_io.py): the entry with its version,
    the same map the export has always held."""

    v: int = SCHEMA_VERSION


_RECORD_DECODER = msgspec.msgpack.Decoder(EntryRecord, ext_hook=_ext_view)


class EntriesReply(Reply, kw_only=True):
    entries: list[EntryWire]


class EntryReply(Reply, kw_only=True):
    entry: EntryWire


class ErrorReply(Reply, kw_only=True):
    """The payload of every ``reply_err``; a shard names itself in ``shard``."""

    code: str
    message: str
    shard: Optional[str] = None


class Stats(msgspec.Struct):
    """Marker type of a stats reply: JSON (``application/json``), decoded as a plain map, so a
    generic Zenoh tool reads it too (``z_get -s 'skillmemo/v1/_admin/stats'``)."""


_REPLY_DECODERS = {t: msgspec.msgpack.Decoder(t, ext_hook=_ext_view)
                   for t in (RetrieveReply, InsertReply, SchemaReply, BanksReply, FoundReply, DeletedReply, PruneReply,
                             EntriesReply, EntryReply)}
_JSON_DECODER = msgspec.json.Decoder(dict[str, Any])
_ERROR_DECODER = msgspec.msgpack.Decoder(ErrorReply)
_ARRAY_DECODER = msgspec.msgpack.Decoder(_Array)


def _enc_hook(obj):
    if isinstance(obj, np.generic):  # a numpy scalar (np.str_, np.float32, ...) as its Python value
        return obj.item()
    if isinstance(obj, ArrayExt):  # a decoded array sent on again: the same extension
        return Ext(obj.code, bytes(obj.data))
    raise TypeError(f"Encoding objects of type {type(obj).__name__} is unsupported")


_encoder = msgspec.msgpack.Encoder(enc_hook=_enc_hook)


# ---------------------------------------------------------------------------- arrays
def array(a: np.ndarray) -> Ext:
    """An ndarray as an ARRAY_EXT extension (little-endian, C order; one copy only when the
    array is not already so)."""
    dt = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
    if dt.str not in ALLOWED_DTYPES:
        raise TypeError(f"cannot encode array of dtype {a.dtype}")
    a = a.astype(dt, order="C", copy=False)  # (ascontiguousarray would make 0-d arrays 1-d)
    return Ext(ARRAY_EXT, _encoder.encode((dt.str, a.shape, a.data if a.ndim else a.tobytes())))


def ndarray(ext: ArrayExt | Ext, field: str) -> np.ndarray:
    """An ARRAY_EXT extension back as a read-only ndarray viewing the payload (no copy).
    Refuses another extension code, a dtype not in ALLOWED_DTYPES, or a size that does not match."""
    if ext.code != ARRAY_EXT:
        raise reject(ErrorCode.BAD_PAYLOAD, f"field {field!r}: unknown msgpack extension type {ext.code}")
    try:
        a = _ARRAY_DECODER.decode(ext.data)
    except msgspec.DecodeError as exc:
        raise reject(ErrorCode.BAD_PAYLOAD, f"field {field!r}: array does not decode: {exc}") from None
    if a.dtype not in ALLOWED_DTYPES:
        raise reject(ErrorCode.BAD_PAYLOAD, f"field {field!r}: array dtype {a.dtype!r} not allowed")
    dt = np.dtype(a.dtype)
    need = math.prod(a.shape) * dt.itemsize
    if need != len(a.raw):
        raise reject(ErrorCode.BAD_PAYLOAD, f"field {field!r}: array of shape {a.shape} and dtype {a.dtype} "
                     f"needs {need} bytes, got {len(a.raw)}")
    return np.frombuffer(a.raw, dtype=dt).reshape(a.shape)


# ---------------------------------------------------------------------------- encode / decode
def encode(msg: msgspec.Struct) -> bytes:
    """One typed message as bytes (a msgpack map with its ``v``)."""
    return _encoder.encode(msg)


def decode_as(kind: type, data):
    """``data`` decoded as the Struct ``kind`` (any message or part of one, such as a
    :class:`ResultWire`), its arrays as :class:`ArrayExt` views, as every decoder here reads them."""
    return msgspec.msgpack.decode(data, type=kind, ext_hook=_ext_view)


def check_size(n: int) -> None:
    """Refuse (``too_large``) a payload of ``n`` bytes above ``limits.MAX_PAYLOAD_BYTES``: memd asks
    this of the size Zenoh reports before it copies the payload out."""
    if n > limits.MAX_PAYLOAD_BYTES:
        raise reject(ErrorCode.TOO_LARGE, f"payload of {n} bytes exceeds the limit of {limits.MAX_PAYLOAD_BYTES}")


def _check_size(data) -> None:
    if data is None or len(data) == 0:
        raise reject(ErrorCode.BAD_PAYLOAD, "empty payload")
    check_size(len(data))


def _why(data, what: str, exc: msgspec.ValidationError) -> MemoryRejected:
    """The error for a payload that decoded as msgpack but not as ``what``: bad_version when its
    ``v`` is not ours (checked first: an old client's map may differ in every field), bad_payload
    when it is not a map, else bad_request naming the field."""
    try:
        body = msgpack.unpackb(bytes(data), raw=False, strict_map_key=False, ext_hook=lambda c, d: None)
    except (ValueError, TypeError, OverflowError, msgpack.UnpackException) as e2:
        return reject(ErrorCode.BAD_PAYLOAD, f"payload does not decode: {type(e2).__name__}: {e2}")
    if not isinstance(body, dict):
        return reject(ErrorCode.BAD_PAYLOAD, f"payload must be a map, got {type(body).__name__}")
    if body.get("v") != SCHEMA_VERSION or isinstance(body.get("v"), bool):
        return bad_version(body.get("v"))
    return reject(ErrorCode.BAD_REQUEST, f"{what}: {exc}")


def bad_version(v) -> MemoryRejected:
    return reject(ErrorCode.BAD_VERSION, f"schema version {v!r} not supported: this side speaks v{SCHEMA_VERSION} "
                  "(upgrade the client or server so both speak the same version)")


def decode_request(op: str, data) -> Request:
    """Decode and type-check one request of operation ``op`` (a key in :data:`REQUESTS`)."""
    _check_size(data)
    try:
        msg = _DECODERS[op].decode(data)
    except msgspec.ValidationError as exc:
        raise _why(data, f"{op} request", exc) from None
    except msgspec.DecodeError as exc:
        raise reject(ErrorCode.BAD_PAYLOAD, f"payload does not decode: {exc}") from None
    if msg.v != SCHEMA_VERSION:
        raise bad_version(msg.v)
    return msg


def decode_reply(kind: type, data):
    """Decode a typed reply (a :class:`Reply` type, or :class:`Stats` for a JSON map); a reply
    that does not fit is INTERNAL (a server bug or a foreign server), one of another version
    ``bad_version``."""
    if kind is Stats:
        try:
            return _JSON_DECODER.decode(data)
        except msgspec.DecodeError as exc:
            raise reject(ErrorCode.INTERNAL, f"server stats reply is not a JSON map: {exc}") from None
    try:
        msg = _REPLY_DECODERS[kind].decode(data)
    except msgspec.DecodeError as exc:
        if isinstance(exc, msgspec.ValidationError):
            why = _why(data, kind.__name__, exc)
            if why.code is ErrorCode.BAD_VERSION:
                raise why from None
        raise reject(ErrorCode.INTERNAL, f"server reply does not decode as {kind.__name__}: {exc}") from None
    if msg.v != SCHEMA_VERSION:
        raise bad_version(msg.v)
    return msg


# ---------------------------------------------------------------------------- errors
def error_wire(err: MemoryRejected, shard: str | None = None) -> ErrorReply:
    return ErrorReply(code=err.code.value, message=err.message, shard=shard)


def error(w: ErrorReply) -> MemoryRejected:
    try:
        code = ErrorCode(w.code)
    except ValueError:  # a code this side does not know (a newer server)
        return MemoryRejected(ErrorCode.INTERNAL, f"[{w.code}] {w.message}")
    if code is ErrorCode.BUSY:  # nothing was done: the caller may send it again later
        return MemoryBusy(code, w.message)
    return MemoryRejected(code, w.message)


def encode_error(err: MemoryRejected, shard: str | None = None) -> bytes:
    return _encoder.encode(error_wire(err, shard))


def decode_error(data) -> MemoryRejected:
    """The refusal a ``reply_err`` payload carries (see :func:`error_of`)."""
    return error_of(data)[1]


def error_of(data) -> tuple[str | None, MemoryRejected]:
    """(the shard named in it, the refusal) of a ``reply_err`` payload; one that is not ours
    (Zenoh itself answers some failures with plain text) is INTERNAL, quoting it."""
    try:
        w = _ERROR_DECODER.decode(data)
    except msgspec.DecodeError:
        text = bytes(data[:300]).decode("utf-8", errors="replace")
        return None, MemoryRejected(ErrorCode.INTERNAL, f"error reply not from skillmemo-memd: {text!r}")
    if w.v != SCHEMA_VERSION:
        return w.shard, bad_version(w.v)
    return w.shard, error(w)


# ---------------------------------------------------------------------------- records
# One converter pair per record: ``<record>_wire`` builds the Struct, ``<record>`` the record
# (through its own checks).  Nothing else turns a record into a message or back.
def schema_wire(s: BankSchema) -> SchemaWire:
    return SchemaWire(s.name, s.key_dim, s.n_experts, s.segment_len, s.feature_space, s.capacity, s.delta, s.index)


def schema(w: SchemaWire) -> BankSchema:
    """Defaults for the optional fields; ranges checked by BankSchema."""
    opt = {k: v for k, v in (("capacity", w.capacity), ("delta", w.delta), ("index", w.index)) if v is not None}
    return BankSchema(w.name, w.key_dim, w.n_experts, w.segment_len, w.feature_space, **opt)


def provenance_wire(p: Provenance) -> ProvenanceWire:
    return ProvenanceWire(p.robot_id, p.task, p.episode, p.created)


def provenance(w: ProvenanceWire | list[ProvenanceWire]) -> Provenance | list[Provenance]:
    """A new record (an insert's): checked by Provenance."""
    if isinstance(w, list):
        return [Provenance(x.robot_id, x.task, x.episode, x.created) for x in w]
    return Provenance(w.robot_id, w.task, w.episode, w.created)


def criteria_wire(c: PruneCriteria) -> CriteriaWire:
    return CriteriaWire(c.older_than_s, c.unused_for_s, c.min_failure_ratio, c.min_lookups, c.keep)


def criteria(w: CriteriaWire) -> PruneCriteria:
    return PruneCriteria(w.older_than_s, w.unused_for_s, w.min_failure_ratio, w.min_lookups, w.keep)


def report_wire(r: PruneReport) -> PruneReply:
    return PruneReply(dry_run=bool(r.dry_run), ids=[int(i) for i in r.ids], reasons=list(r.reasons))


def report(w: PruneReply) -> PruneReport:
    return PruneReport(dry_run=w.dry_run, ids=list(w.ids), reasons=list(w.reasons))


def entry_wire(e: EntryInfo, kind: type = EntryWire) -> EntryWire:
    """``kind`` EntryWire (a reply's), or EntryRecord (an export file's)."""
    p = e.provenance
    return kind(int(e.id), ProvenanceWire(p.robot_id, p.task, p.episode, float(p.created)), int(e.uses), int(e.failures),
                     float(e.last_used), int(e.successes), int(e.outcome_failures),
                     None if e.key is None else array(e.key), None if e.value is None else array(e.value))


def entry(w: EntryWire) -> EntryInfo:
    p = w.prov  # what the server holds, shown as it is (Provenance.stored: no insert-time checks)
    return EntryInfo(w.id, Provenance.stored(p.robot_id, p.task, p.episode, p.created), w.uses, w.failures, w.last_used,
                     w.successes, w.outcome_failures, None if w.key is None else ndarray(w.key, "key"),
                     None if w.value is None else ndarray(w.value, "value"))


def encode_entry_record(e: EntryInfo) -> bytes:
    """An entry as a bank export's record (see :class:`EntryRecord`)."""
    return _encoder.encode(entry_wire(e, EntryRecord))


def decode_entry_record(data) -> EntryInfo:
    """A bank export's record back as an EntryInfo; bad_payload / bad_version if it is not one."""
    try:
        r = _RECORD_DECODER.decode(data)
    except msgspec.ValidationError as exc:
        raise _why(data, "entry record", exc) from None
    except msgspec.DecodeError as exc:
        raise reject(ErrorCode.BAD_PAYLOAD, f"entry record does not decode: {exc}") from None
    if r.v != SCHEMA_VERSION:
        raise bad_version(r.v)
    return entry(r)


def result_wire(r: RetrievalResult) -> ResultWire:
    return ResultWire(array(r.ids), array(r.similarities), float(r.mean_similarity), bool(r.reliable), float(r.delta),
                      None if r.values is None else array(r.values))


def result(w: ResultWire) -> RetrievalResult:
    return RetrievalResult(ndarray(w.ids, "ids"), ndarray(w.sims, "sims"), w.mean, w.reliable, w.delta,
                           None if w.values is None else ndarray(w.values, "values"))


def results(reply: "RetrieveReply") -> list[RetrievalResult]:
    """Every result of a decoded retrieve reply, in query order."""
    return [result(w) for w in reply.results]


# ---------------------------------------------------------------------------- building requests
# What both clients send, built once.  Arguments travel as given where the server validates them
# (top_n, feature_space, delta, ids: a wrong type is refused by the typed decoder, naming the
# field); arrays go out as float32, what the bank stores.
def f32_array(x, what: str) -> np.ndarray:
    """An array argument as a C-contiguous float32 ndarray (no copy when it is one already);
    refuses what cannot be a numeric array, with the bank's own message."""
    if not (type(x) is np.ndarray and x.dtype == np.float32 and x.flags.c_contiguous):
        try:
            arr = np.asarray(x)
        except (ValueError, TypeError) as exc:
            raise MemoryRejected(ErrorCode.BAD_REQUEST, f"{what} is not an array: {exc}") from None
        if arr.dtype.kind not in "fiu":
            raise MemoryRejected(ErrorCode.BAD_REQUEST, f"{what} must be numeric, got dtype {arr.dtype}")
        x = np.ascontiguousarray(arr, dtype=np.float32)
    return x


def f32(x, what: str) -> Ext:
    """An array argument as a float32 ARRAY_EXT (:func:`f32_array`)."""
    return array(f32_array(x, what))


def plain(x):
    """A numpy scalar as its Python value; anything else as it is (for the server to judge)."""
    return x.item() if isinstance(x, np.generic) else x


def id_list(ids):
    """An id list as a wire list; anything else goes as it is, for the server to refuse."""
    if isinstance(ids, np.ndarray):
        return ids.tolist()
    if isinstance(ids, (list, tuple)):
        return [int(i) if isinstance(i, np.integer) else i for i in ids]
    return ids


def retrieve_request(queries, top_n, feature_space, delta, ungated: bool | None = None) -> RetrieveRequest:
    """A retrieval from the caller's arguments: ``queries`` (Q, d) or (d,) as float32 (no copy
    when they are already), the rest as given, for the server to judge."""
    return RetrieveRequest(v=SCHEMA_VERSION, q=f32(queries, "queries"), top_n=plain(top_n), feature_space=plain(feature_space),
                           delta=plain(delta), ungated=ungated)


def insert_request(keys, values, provenance, feature_space, request_id: str) -> InsertRequest:
    """``provenance`` one Provenance (every row) or one per row; anything else is refused."""
    if isinstance(provenance, Provenance):
        prov = provenance_wire(provenance)
    elif isinstance(provenance, (list, tuple)) and all(isinstance(p, Provenance) for p in provenance):
        prov = [provenance_wire(p) for p in provenance]
    else:
        raise MemoryRejected(ErrorCode.BAD_REQUEST, "provenance must be Provenance records")
    return InsertRequest(v=SCHEMA_VERSION, keys=f32(keys, "keys"), values=f32(values, "values"), prov=prov,
                         feature_space=plain(feature_space), request_id=request_id)


def empty() -> EmptyRequest:
    return EmptyRequest(v=SCHEMA_VERSION)
