"""The one memory interface, with two implementations:

* ``LocalMemory`` (the memory server's ``local`` module, found by ``open_memory("local")``
  through the ``skillmemo.memory`` entry point) — the bank in this process (with or without a
  durable store);
* :class:`skillmemo.client.client.MemoryClient` — a remote ``skillmemo-memd`` over Zenoh.

Open either with :func:`skillmemo.client.factory.open_memory` (``"local"``, ``"local:/dir"``,
``"zenoh:tcp/127.0.0.1:7447"``, ``"zenoh:/etc/robot.json5"``).

Both take the same parameters under the same names (the memory server's ``test_congruence.py``
checks the signatures and runs the same calls, by keyword, against both).  Every method takes a
keyword-only ``timeout`` in seconds: the remote one waits at most that long (``None``: the
client's default); the local one validates it and otherwise ignores it.  A timeout that is not
``None`` or a finite number > 0 is refused the same way by both.

Both raise :class:`~skillmemo.protocol.errors.MemoryRejected` for a bad request (and change
nothing), and the remote one raises :class:`~skillmemo.protocol.errors.MemoryUnavailable` when
no server answers by the deadline.  :attr:`Memory.remote` says which kind a memory is, so a
caller can decide how to call it (the policy calls an in-process memory inline and a remote
one on a worker thread with a deadline) without isinstance checks on concrete classes.

Array arguments accept anything ``np.asarray`` takes; a single key ``(d,)`` or a batch
``(B, d)``.  Feature-space ids must equal the bank's, or the call is rejected.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from .errors import ErrorCode, MemoryRejected, reject
from .schema import BankSchema, EntryInfo, PruneCriteria, PruneReport, Provenance, RetrievalResult


def check_timeout(timeout: Any) -> float | None:
    """``None`` or a finite number of seconds > 0; anything else is ``MemoryRejected(bad_request)``."""
    if timeout is None:
        return None
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float, np.integer, np.floating)) \
            or not math.isfinite(timeout) or timeout <= 0:
        raise reject(ErrorCode.BAD_REQUEST, f"timeout={timeout!r} must be None or a finite number of seconds > 0")
    return float(timeout)


@dataclass
class RetrievalRequest:
    """One retrieval of a :meth:`Memory.retrieve_many` batch (the arguments of :meth:`Memory.retrieve`)."""

    bank: str
    queries: Any  # (Q, d) or (d,)
    top_n: int
    feature_space: str
    delta: float | None = None


class Memory(abc.ABC):
    #: True when calls cross a network (and may block until their deadline); False for an
    #: in-process memory, whose calls are plain function calls.
    remote: bool = False

    @abc.abstractmethod
    def create_bank(self, schema: BankSchema, exist_ok: bool = False, *, timeout: float | None = None) -> BankSchema:
        """Create a bank. With ``exist_ok``, an existing bank with the same schema is returned
        (a different schema is still rejected with ``bank_exists``)."""

    @abc.abstractmethod
    def list_banks(self, *, timeout: float | None = None) -> list[BankSchema]: ...

    @abc.abstractmethod
    def insert(
        self,
        bank: str,
        keys: np.ndarray,  # (B, d) or (d,)
        values: np.ndarray,  # (B, L, N) or (L, N)
        provenance: Provenance | Sequence[Provenance],
        feature_space: str,
        *,
        request_id: str | None = None,
        timeout: float | None = None,
    ) -> list[int]:
        """Insert entries; returns their ids once they are durable. May prune to capacity.

        Exactly once per ``request_id`` (1 to 64 of ``[A-Za-z0-9_.:-]``; ``None``: a fresh one
        per call): the same id again, with the same content, is answered with the original ids
        and stores nothing, so a caller that retries after ``MemoryUnavailable`` passes the id
        of its first attempt.  The same id with different content is refused
        (``request_id_reused``).  The last ``limits.REQUEST_ID_WINDOW`` ids of a bank are kept.

        A remote memory sends a batch larger than one message (``limits.MAX_PAYLOAD_BYTES``) as
        several consecutive exactly-once inserts under ids derived from ``request_id``
        (:mod:`~skillmemo.client.transport`), after checking the whole batch: a failure part-way
        leaves a prefix committed, and the retry with the same ``request_id`` completes it once."""

    def retrieve(
        self,
        bank: str,
        queries: np.ndarray,  # (Q, d) or (d,)
        top_n: int,
        feature_space: str,
        delta: float | None = None,
        *,
        timeout: float | None = None,
    ) -> list[RetrievalResult]:
        """Top-N cosine retrieval with the reliability gate, one result per query.  By default one
        :meth:`retrieve_many` request whose rejection is raised; a client with a faster single path
        overrides it."""
        [res] = self.retrieve_many([RetrievalRequest(bank, queries, top_n, feature_space, delta)], timeout=timeout)
        if isinstance(res, MemoryRejected):
            raise res
        return res

    @abc.abstractmethod
    def retrieve_many(
        self, requests: Sequence[RetrievalRequest], *, timeout: float | None = None
    ) -> list[list[RetrievalResult] | MemoryRejected]:
        """Several retrievals at once, answered in order: per request the results (as
        :meth:`retrieve` returns them) or the :class:`MemoryRejected` it would raise.  Requests on
        the same (bank, top_n, delta) share one matrix product in the bank."""

    @abc.abstractmethod
    def feedback(self, bank: str, ids: Sequence[int], success: bool, *, request_id: str | None = None,
                 timeout: float | None = None) -> int:
        """Report an episode outcome against the entries it used; returns how many were found.

        Counted once per ``request_id`` (as :meth:`insert`'s; ``None``: a fresh one per call), so a
        caller that retries after ``MemoryUnavailable`` passes the id of its first attempt and
        the outcome is not counted twice; the same id with other ids or outcome is refused
        (``request_id_reused``).  The last ``limits.REQUEST_ID_WINDOW`` ids of a bank are kept,
        in memory only: outcomes are usage counters, flushed in batches, and a memd restart
        forgets the ids with them."""

    @abc.abstractmethod
    def prune(self, bank: str, criteria: PruneCriteria, dry_run: bool = False, *, timeout: float | None = None) -> PruneReport: ...

    @abc.abstractmethod
    def delete(self, bank: str, ids: Sequence[int], *, timeout: float | None = None) -> int:
        """Delete entries by id; returns how many existed."""

    @abc.abstractmethod
    def stats(self, bank: str | None = None, *, timeout: float | None = None) -> dict:
        """Stats of one bank, or ``{"banks": {name: stats}}`` for all."""

    @abc.abstractmethod
    def entries(
        self, bank: str, offset: int = 0, limit: int = 100, with_arrays: bool = False, *, timeout: float | None = None
    ) -> list[EntryInfo]:
        """Entries ordered by id, a page at a time; keys and values only ``with_arrays``."""

    @abc.abstractmethod
    def entry(self, bank: str, entry_id: int, *, timeout: float | None = None) -> EntryInfo:
        """One entry with its key and value."""

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
