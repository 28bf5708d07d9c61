"""Peers of memd for tools/perf/run_peers.py: one interface (:mod:`.base`), one module per peer.

    from peers import peer_class
    with peer_class("milvus")() as peer: ...

A peer's module (and its client library: chromadb, pymilvus) is imported only when it is asked
for, so memd alone needs nothing beyond the core.
"""

from __future__ import annotations

import importlib

from .base import BankSpec, Peer, PeerClient

# name -> (module, class)
PEERS = {"memd": ("memd", "MemdPeer"), "chroma": ("chroma", "ChromaPeer"), "milvus": ("milvus", "MilvusPeer")}

__all__ = ["PEERS", "BankSpec", "Peer", "PeerClient", "peer_class"]


def peer_class(name: str) -> type[Peer]:
    """The Peer class called ``name`` (one of :data:`PEERS`); ImportError if its library is missing."""
    if name not in PEERS:
        raise ValueError(f"unknown peer {name!r}: one of {', '.join(PEERS)}")
    module, cls = PEERS[name]
    return getattr(importlib.import_module(f".{module}", __name__), cls)
