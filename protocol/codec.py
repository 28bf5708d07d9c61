"""The generic msgpack map codec: any message or record as a plain map, for tools, files and tests.

The network messages are the typed Structs of :mod:`~skillmemo.protocol.wire`, which is also
where the one array encoding lives (msgpack extension ``wire.ARRAY_EXT`` holding
``[dtype, shape, raw]``, see :func:`wire.array` and :func:`wire.ndarray`).  This module reads
and writes the same bytes as plain maps, with ndarrays through that same encoding: for what is
not a declared message (a bank export's entry records, :mod:`~skillmemo.memory_server.bank_io`)
and for tools that craft or inspect raw maps (an old client's message, a fuzzer's).

Every map carries ``"v": SCHEMA_VERSION``; nothing is pickled, and anything that does not
decode exactly is refused with ``ErrorCode.BAD_PAYLOAD`` (``bad_version`` for another version).
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from . import limits, wire
from .errors import ErrorCode, MemoryRejected, reject
from .schema import SCHEMA_VERSION


def _default(obj: Any):
    if isinstance(obj, np.ndarray):
        ext = wire.array(obj)
        return msgpack.ExtType(ext.code, ext.data)
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _ext_hook(code: int, data: bytes):
    return wire.ndarray(wire.Ext(code, data), "array")  # MemoryRejected(bad_payload) if it is not ours


def encode(msg: dict) -> bytes:
    """Encode one message map (the version field is added)."""
    if "v" in msg:
        raise ValueError("'v' is the reserved version field of every message")
    body = dict(msg)
    body["v"] = SCHEMA_VERSION
    return msgpack.packb(body, default=_default, use_bin_type=True)


def encode_raw(msg: dict) -> bytes:
    """Encode a map exactly as given (its own ``v``, or none): for tools that craft foreign or
    old-version messages (the chaos fuzzer, tests of ``bad_version``)."""
    return msgpack.packb(msg, default=_default, use_bin_type=True)


def decode(data: bytes | bytearray | memoryview | None) -> dict:
    """Decode one message, refusing anything that is not exactly a message map of this version."""
    if data is None:
        raise reject(ErrorCode.BAD_PAYLOAD, "empty payload")
    n = len(data)
    if n == 0:
        raise reject(ErrorCode.BAD_PAYLOAD, "empty payload")
    wire.check_size(n)
    try:
        msg = msgpack.unpackb(bytes(data), raw=False, ext_hook=_ext_hook, strict_map_key=True)
    except (ValueError, TypeError, OverflowError, msgpack.UnpackException) as exc:
        raise reject(ErrorCode.BAD_PAYLOAD, f"payload does not decode: {type(exc).__name__}: {exc}") from None
    if not isinstance(msg, dict):
        raise reject(ErrorCode.BAD_PAYLOAD, f"payload must be a map, got {type(msg).__name__}")
    v = msg.pop("v", None)
    if v != SCHEMA_VERSION or isinstance(v, bool):
        raise wire.bad_version(v)
    return msg
