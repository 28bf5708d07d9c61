"""MemoryClient against a real queryable that answers too late: Zenoh's timeout is MemoryUnavailable."""

import time

import pytest

from skillmemo.memory_server.process import free_port
from skillmemo.protocol import keys
from skillmemo.client.client import MemoryClient
from skillmemo.protocol.errors import MemoryUnavailable
from skillmemo.client.session import ZenohArgs


def test_late_server_is_unavailable_not_an_internal_error():
    port = free_port()
    server = ZenohArgs(mode="router", listen=[f"tcp/127.0.0.1:{port}"]).open()
    held = []

    def slow(query):  # take the query and answer only after the client's deadline
        held.append(query)

    qa = server.declare_queryable(f"{keys.PREFIX}/**", slow)
    try:
        c = MemoryClient(f"tcp/127.0.0.1:{port}", mode="peer", timeout=0.3)
        t = time.perf_counter()
        with pytest.raises(MemoryUnavailable, match="within 300 ms"):
            c.list_banks()
        assert time.perf_counter() - t < 2.5  # ended at its 0.3 s deadline (the held query is never answered)
        assert held  # the query did reach the server
        c.close()
    finally:
        for q in held:
            q.drop()
        qa.undeclare()
        server.close()
