"""Error codes carried on the wire and the typed client-side exception hierarchy.

The server answers a bad request with ``reply_err`` whose payload is ``{"v", "code", "message"}``
(:class:`skillmemo.protocol.wire.ErrorReply`, converted by ``wire.error_wire`` / ``wire.error``).  The client maps it back to :class:`MemoryRejected`;
no answer by the deadline, or no server at all, is :class:`MemoryUnavailable`.
"""

from __future__ import annotations

import enum


class ErrorCode(str, enum.Enum):
    """Stable, machine-readable reasons a request was refused."""

    BAD_PAYLOAD = "bad_payload"  # not decodable: garbage, truncated, not a map
    BAD_VERSION = "bad_version"  # a message of another schema version (an old or foreign client)
    BAD_REQUEST = "bad_request"  # decodable but a field is missing or of the wrong type/range
    TOO_LARGE = "too_large"  # payload, batch or top_n beyond the limits in limits.py
    # a message bigger than the transport carries (zenoh's low-latency transport does not
    # fragment: see session.message_limit); nothing was sent, or the reply was not: split it
    PAYLOAD_TOO_LARGE = "payload_too_large"
    UNKNOWN_BANK = "unknown_bank"
    BANK_EXISTS = "bank_exists"  # create with a different schema than the existing bank
    DIM_MISMATCH = "dim_mismatch"  # key/value shape does not fit the bank schema
    NOT_FINITE = "not_finite"  # NaN or Inf in a key, query or value
    FEATURE_SPACE_MISMATCH = "feature_space_mismatch"
    NOT_FOUND = "not_found"  # an entry id that is not in the bank
    CLOSED = "closed"  # the server or store is shutting down
    STORAGE_FULL = "storage_full"  # the disk is full: nothing was written; retry once there is room
    REQUEST_ID_REUSED = "request_id_reused"  # an insert's request id came back with different content
    EXPIRED = "expired"  # the request's deadline passed while it waited in memd's queue: not done
    # memd's large-request lane holds its byte cap already (memd --large-lane-mb): refused before
    # any work, nothing changed; retry later (client side: MemoryBusy)
    BUSY = "busy"
    INTERNAL = "internal"  # a bug on the server; the message says what


class SkillMemoError(Exception):
    """Base of every error this package raises about the memory."""


class MemoryUnavailable(SkillMemoError):
    """No server answered by the deadline, or no server is reachable."""


class MemoryRejected(SkillMemoError):
    """The memory refused the request; nothing was changed.

    ``code`` is an :class:`ErrorCode`, ``message`` names what was wrong.
    """

    def __init__(self, code: ErrorCode | str, message: str):
        self.code = ErrorCode(code)
        self.message = message
        super().__init__(f"[{self.code.value}] {message}")

    def __reduce__(self):
        # pickled as (code, message), not as its one text: an error a worker process raises must
        # unpickle in its parent (a multiprocessing pool whose result does not unpickle hangs)
        return type(self), (self.code, self.message)


class MemoryBusy(MemoryRejected):
    """memd refused the request for now (``busy``: its large-request lane is full); nothing was
    changed and the same request may be sent again later (an insert with the same request id)."""


def reject(code: ErrorCode, message: str) -> MemoryRejected:
    """Shorthand used by the bank and the server: ``raise reject(ErrorCode.X, "...")``."""
    return MemoryRejected(code, message)
