"""The explicit, versioned wire codec: msgpack maps with numpy arrays as an extension type.

Every message is a msgpack map carrying ``"v": SCHEMA_VERSION``.  The requests and the hot-path
replies are also declared as typed Structs in :mod:`~skillmemo.protocol.wire`, which decodes
them straight into their types; this module is the generic reader/writer of the same format.  An ndarray travels as
msgpack extension type ``ARRAY_EXT`` whose data is itself msgpack ``[dtype, shape, raw]``:

* ``dtype`` one of :data:`ALLOWED_DTYPES`, little-endian numpy dtype strings (``"<f4"``);
* ``shape`` a list of non-negative ints (at most 8 dims);
* ``raw``   the C-order bytes, exactly ``prod(shape) * itemsize`` long.

Nothing is pickled, and anything that does not decode exactly is refused with
``ErrorCode.BAD_PAYLOAD``.  Errors travel as ``{"v", "code", "message"}`` in ``reply_err``.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from . import limits
from .errors import ErrorCode, MemoryRejected, reject
from .schema import SCHEMA_VERSION

ARRAY_EXT = 1
MAX_NDIM = 8
ALLOWED_DTYPES = frozenset({"<f4", "<f8", "<i8", "<i4", "<u8", "|u1", "|b1", "<f2"})


def _default(obj: Any):
    if isinstance(obj, np.ndarray):
        dt = obj.dtype.newbyteorder("<") if obj.dtype.byteorder == ">" else obj.dtype
        if dt.str not in ALLOWED_DTYPES:
            raise TypeError(f"cannot encode array of dtype {obj.dtype}")
        arr = obj.astype(dt, order="C", copy=False)  # (ascontiguousarray would make 0-d arrays 1-d)
        return msgpack.ExtType(ARRAY_EXT, msgpack.packb([dt.str, list(arr.shape), arr.tobytes()], use_bin_type=True))
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _ext_hook(code: int, data: bytes):
    if code != ARRAY_EXT:
        raise ValueError(f"unknown msgpack extension type {code}")
    dtype, shape, raw = msgpack.unpackb(data, raw=False, strict_map_key=True)
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise ValueError(f"array dtype {dtype!r} not allowed")
    if (
        not isinstance(shape, list)
        or len(shape) > MAX_NDIM
        or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)
    ):
        raise ValueError(f"bad array shape {shape!r}")
    if not isinstance(raw, bytes):
        raise ValueError("array data must be bytes")
    dt = np.dtype(dtype)
    if math.prod(shape) * dt.itemsize != len(raw):
        raise ValueError(f"array of shape {shape} and dtype {dtype} needs {math.prod(shape) * dt.itemsize} bytes, got {len(raw)}")
    return np.frombuffer(raw, dtype=dt).reshape(shape)


def encode(msg: dict) -> bytes:
    """Encode one message map (the version field is added)."""
    if "v" in msg:
        raise ValueError("'v' is the reserved version field of every message")
    body = dict(msg)
    body["v"] = SCHEMA_VERSION
    return msgpack.packb(body, default=_default, use_bin_type=True)


def encode_list(msg: dict, field: str, items: list) -> bytes:
    """Encode ``{**msg, field: items}`` as :func:`encode` does, one item at a time, so a big
    reply (a large retrieval's results) never holds the GIL in one long pack: other threads run
    between items."""
    if "v" in msg or field in msg or field == "v":
        raise ValueError(f"'v' and {field!r} are set by encode_list")
    pk = msgpack.Packer(default=_default, use_bin_type=True)
    parts = [pk.pack_map_header(len(msg) + 2)]
    for k, v in {**msg, "v": SCHEMA_VERSION}.items():
        parts += (pk.pack(k), pk.pack(v))
    parts += (pk.pack(field), pk.pack_array_header(len(items)))
    parts += [pk.pack(it) for it in items]
    return b"".join(parts)


def decode(data: bytes | bytearray | memoryview | None) -> dict:
    """Decode one message, refusing anything that is not exactly a message map of this version."""
    if data is None:
        raise reject(ErrorCode.BAD_PAYLOAD, "empty payload")
    n = len(data)
    if n == 0:
        raise reject(ErrorCode.BAD_PAYLOAD, "empty payload")
    if n > limits.MAX_PAYLOAD_BYTES:
        raise reject(ErrorCode.TOO_LARGE, f"payload of {n} bytes exceeds the limit of {limits.MAX_PAYLOAD_BYTES}")
    try:
        msg = msgpack.unpackb(
            bytes(data),
            raw=False,
            ext_hook=_ext_hook,
            strict_map_key=True,
        )
    except (ValueError, TypeError, OverflowError, msgpack.UnpackException) as exc:
        raise reject(ErrorCode.BAD_PAYLOAD, f"payload does not decode: {type(exc).__name__}: {exc}") from None
    if not isinstance(msg, dict):
        raise reject(ErrorCode.BAD_PAYLOAD, f"payload must be a map, got {type(msg).__name__}")
    v = msg.pop("v", None)
    if v != SCHEMA_VERSION:
        raise reject(ErrorCode.BAD_VERSION, f"schema version {v!r} not supported: this side speaks v{SCHEMA_VERSION} "
                     "(upgrade the client or server so both speak the same version)")
    return msg


def encode_error(err: MemoryRejected) -> bytes:
    return encode(err.to_wire())


def decode_error(data: bytes) -> MemoryRejected:
    """Turn a ``reply_err`` payload back into a MemoryRejected (a garbled one becomes INTERNAL)."""
    try:
        return MemoryRejected.from_wire(decode(data))
    except MemoryRejected:
        # Not one of ours: Zenoh itself answers some failures with a plain-text error.
        text = bytes(data[:300]).decode("utf-8", errors="replace")
        return MemoryRejected(ErrorCode.INTERNAL, f"error reply not from skillmemo-memd: {text!r}")
