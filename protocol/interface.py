"""The one memory interface, with two implementations:

* :class:`skillmemo.memory_server.local.LocalMemory` — the bank in this process (with or
  without a durable store);
* :class:`skillmemo.protocol.client.MemoryClient` — a remote ``skillmemo-memd`` over Zenoh.

Both raise :class:`~skillmemo.protocol.errors.MemoryRejected` for a bad request (and change
nothing), and the remote one raises :class:`~skillmemo.protocol.errors.MemoryUnavailable` when
no server answers by the deadline.  ``tests/memory_server/test_congruence.py`` runs the same
calls against both.

Array arguments accept anything ``np.asarray`` takes; a single key ``(d,)`` or a batch
``(B, d)``.  Feature-space ids must equal the bank's, or the call is rejected.
"""

from __future__ import annotations

import abc
from typing import Sequence

import numpy as np

from .schema import BankSchema, EntryInfo, PruneCriteria, PruneReport, Provenance, RetrievalResult


class Memory(abc.ABC):
    @abc.abstractmethod
    def create_bank(self, schema: BankSchema, exist_ok: bool = False) -> BankSchema:
        """Create a bank. With ``exist_ok``, an existing bank with the same schema is returned
        (a different schema is still rejected with ``bank_exists``)."""

    @abc.abstractmethod
    def list_banks(self) -> list[BankSchema]: ...

    @abc.abstractmethod
    def insert(
        self,
        bank: str,
        keys: np.ndarray,  # (B, d) or (d,)
        values: np.ndarray,  # (B, L, N) or (L, N)
        provenance: Provenance | Sequence[Provenance],
        feature_space: str,
    ) -> list[int]:
        """Insert entries; returns their ids once they are durable. May prune to capacity."""

    @abc.abstractmethod
    def retrieve(
        self,
        bank: str,
        queries: np.ndarray,  # (Q, d) or (d,)
        top_n: int,
        feature_space: str,
        delta: float | None = None,
    ) -> list[RetrievalResult]:
        """Top-N cosine retrieval with the reliability gate, one result per query."""

    @abc.abstractmethod
    def feedback(self, bank: str, ids: Sequence[int], success: bool) -> int:
        """Report an episode outcome against the entries it used; returns how many were found."""

    @abc.abstractmethod
    def prune(self, bank: str, criteria: PruneCriteria, dry_run: bool = False) -> PruneReport: ...

    @abc.abstractmethod
    def delete(self, bank: str, ids: Sequence[int]) -> int:
        """Delete entries by id; returns how many existed."""

    @abc.abstractmethod
    def stats(self, bank: str | None = None) -> dict:
        """Stats of one bank, or ``{"banks": {name: stats}}`` for all."""

    @abc.abstractmethod
    def entries(self, bank: str, offset: int = 0, limit: int = 100, with_arrays: bool = False) -> list[EntryInfo]:
        """Entries ordered by id, a page at a time; keys and values only ``with_arrays``."""

    @abc.abstractmethod
    def entry(self, bank: str, entry_id: int) -> EntryInfo:
        """One entry with its key and value."""

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
