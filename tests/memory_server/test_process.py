"""The test and study harness's memd: ports from :func:`free_port` and a first start whose port was
taken meanwhile.  Under load (two suites side by side, each pinned to one core) a port from
``bind(port 0)`` was once taken by another process's connection before memd bound it, and memd
exited with "Address already in use"."""

import socket

import pytest

from skillmemo.memory_server.process import MemdProcess, _ephemeral_range, free_port


def test_free_port_is_outside_the_ephemeral_range_and_bindable():
    lo, hi = _ephemeral_range()
    if lo <= 10000 and hi >= 65535:
        pytest.skip(f"the ephemeral range {lo}-{hi} leaves no port outside it")
    for _ in range(50):
        port = free_port()
        assert not lo <= port <= hi and 10000 <= port <= 65535
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", port))


def _hold(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.bind(("127.0.0.1", port))
    s.listen()
    return s


def test_a_first_start_whose_port_was_taken_meanwhile_moves_to_another(tmp_path):
    m = MemdProcess(tmp_path / "m")
    taken = m.port
    with _hold(taken), m.start():
        assert m.port != taken and m.endpoint == f"tcp/127.0.0.1:{m.port}"
        assert m.client().list_banks() == []
        assert b"Address already in use" in m.log_path.read_bytes()  # the first try was refused, as on the machine
        moved = m.port
        m.restart()  # a restart keeps its endpoint: clients hold it
        assert m.port == moved and m.client().list_banks() == []


def test_a_port_given_by_the_caller_is_not_replaced(tmp_path):
    port = free_port()
    with _hold(port):
        m = MemdProcess(tmp_path / "m", port=port)
        with pytest.raises(RuntimeError, match="Address already in use"):
            m.start()
        assert m.proc is None or m.proc.poll() is not None
        m.close()


def test_a_memd_behind_a_router_joins_it_as_a_client_and_listens_on_nothing(tmp_path):
    from skillmemo.client.session import ZenohArgs

    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = ZenohArgs(mode="router", listen=[router_ep]).open()  # a bare router, as zenohd runs one
    m = MemdProcess(tmp_path / "m", router=router_ep)
    try:
        assert m.endpoint == router_ep and m.port is None
        assert m.command()[-4:] == ["--mode", "client", "--connect", router_ep] and "--listen" not in m.command()
        m.start()
        assert m.client(mode="client").list_banks() == []  # through the router
        assert "listen=[]" in m.read_log()  # it took no port of its own
    finally:
        m.close()
        router.close()
    with pytest.raises(ValueError, match="not both"):
        MemdProcess(tmp_path / "n", port=free_port(), router=router_ep)
