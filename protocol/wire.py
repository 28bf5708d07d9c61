"""Typed wire messages: msgspec Structs that validate as they decode.

Every request memd accepts, and the two replies on the hot path (retrieve, insert), is a
declared :class:`msgspec.Struct` below.  A payload is decoded straight into its type by a
prebuilt :class:`msgspec.msgpack.Decoder` (strict types: no bool for an int, no str for a
float; unknown fields refused), so a wrong field is refused with a message naming it
(``Expected `int`, got `str` - at `$.top_n```) before anything runs.

On the wire a message is still a msgpack map with ``"v": SCHEMA_VERSION`` (so the generic
:mod:`~skillmemo.protocol.codec` and any msgpack tool read it) and an array is still msgpack
extension ``ARRAY_EXT`` holding ``[dtype, shape, raw]``: the raw little-endian C-order bytes,
decoded with ``np.frombuffer`` (no copy) after dtype, shape and size are checked.  Finiteness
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
from .errors import ErrorCode, MemoryRejected, reject
from .schema import MAX_TIMESTAMP, SCHEMA_VERSION, RetrievalResult

ARRAY_EXT = 1
MAX_NDIM = 8
ALLOWED_DTYPES = frozenset({"<f4", "<f8", "<i8", "<i4", "<u8", "|u1", "|b1", "<f2"})
Ext = msgspec.msgpack.Ext

_DeadlineMs = Annotated[float, msgspec.Meta(gt=0, le=limits.MAX_DEADLINE_MS)]
_SentAt = Annotated[float, msgspec.Meta(ge=0, le=MAX_TIMESTAMP)]


class _Array(msgspec.Struct, array_like=True, forbid_unknown_fields=True):
    """The body of an ARRAY_EXT extension: ``[dtype, shape, raw]``."""

    dtype: str
    shape: Annotated[list[Annotated[int, msgspec.Meta(ge=0)]], msgspec.Meta(max_length=MAX_NDIM)]
    raw: bytes


# ---------------------------------------------------------------------------- requests
class Request(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """The envelope every request carries: the version, and the optional deadline fields
    (see :mod:`~skillmemo.protocol.schema`: ``deadline_ms`` in (0, MAX_DEADLINE_MS], ``sent_at``
    Unix seconds in [0, MAX_TIMESTAMP])."""

    v: int
    deadline_ms: Optional[_DeadlineMs] = None
    sent_at: Optional[_SentAt] = None


class RetrieveRequest(Request, kw_only=True):
    q: Ext  # (d,) or (Q, d) float32
    top_n: int
    feature_space: str
    delta: Optional[float] = None
    # True: a sharded client asks one shard for its own top-N to merge (protocol/sharded.py):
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
    robot_id: str = ""
    task: str = ""
    episode: str = ""
    created: float = 0.0


class InsertRequest(Request, kw_only=True):
    keys: Ext  # (B, d)
    values: Ext  # (B, L, N)
    prov: Union[ProvenanceWire, list[ProvenanceWire]]
    feature_space: str
    request_id: Optional[str] = None


class FeedbackRequest(Request, kw_only=True):
    ids: list[int]
    success: bool
    request_id: Optional[str] = None  # a retry with the same id is counted once (Memory.feedback)


class DeleteRequest(Request, kw_only=True):
    ids: list[int]


class PruneRequest(Request, kw_only=True):
    criteria: dict[str, Any]  # read by PruneCriteria.from_wire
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
_DECODERS = {op: msgspec.msgpack.Decoder(t) for op, t in REQUESTS.items()}


# ---------------------------------------------------------------------------- replies
class ResultWire(msgspec.Struct, forbid_unknown_fields=True):
    ids: Ext  # (n,) int64
    sims: Ext  # (n,) float32
    mean: float
    reliable: bool
    delta: float
    values: Optional[Ext] = None  # (n, L, N) float32, only when reliable


class RetrieveReply(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    results: list[ResultWire]
    v: int = SCHEMA_VERSION


class InsertReply(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    ids: Ext  # (B,) int64
    v: int = SCHEMA_VERSION


_REPLY_DECODERS = {t: msgspec.msgpack.Decoder(t) for t in (RetrieveReply, InsertReply)}
_ARRAY_DECODER = msgspec.msgpack.Decoder(_Array)


def _enc_hook(obj):
    if isinstance(obj, np.generic):  # a numpy scalar (np.str_, np.float32, ...) as its Python value
        return obj.item()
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


def ndarray(ext: Ext, field: str) -> np.ndarray:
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


def _check_size(data) -> None:
    if data is None or len(data) == 0:
        raise reject(ErrorCode.BAD_PAYLOAD, "empty payload")
    if len(data) > limits.MAX_PAYLOAD_BYTES:
        raise reject(ErrorCode.TOO_LARGE, f"payload of {len(data)} bytes exceeds the limit of {limits.MAX_PAYLOAD_BYTES}")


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
    """Decode a typed reply (RetrieveReply, InsertReply); a reply that does not fit is INTERNAL
    (a server bug or a foreign server)."""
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


# ---------------------------------------------------------------------------- results
def result_wire(r: RetrievalResult) -> ResultWire:
    return ResultWire(array(r.ids), array(r.similarities), float(r.mean_similarity), bool(r.reliable), float(r.delta),
                      None if r.values is None else array(r.values))


def result(w: ResultWire) -> RetrievalResult:
    return RetrievalResult(ndarray(w.ids, "ids"), ndarray(w.sims, "sims"), w.mean, w.reliable, w.delta,
                           None if w.values is None else ndarray(w.values, "values"))


def provenance_map(p: ProvenanceWire) -> dict:
    return {"robot_id": p.robot_id, "task": p.task, "episode": p.episode, "created": p.created}
