"""skillmemo-memd as a process: clean stop, the data-dir lock, liveliness, persistence."""

import signal
import subprocess
import sys

import numpy as np

from skillmemo.protocol.schema import BankSchema, Provenance

from skillmemo.memory_server.process import MemdProcess


def test_sigint_and_sigterm_stop_cleanly_and_keep_data(tmp_path):
    m = MemdProcess(tmp_path / "d").start()
    try:
        c = m.client()
        c.create_bank(BankSchema("b", 4, 2, 3, "fs"))
        c.insert("b", np.ones((3, 4)) + np.eye(3, 4), np.full((3, 3, 2), 0.5), Provenance("r"), "fs")
        [r] = c.retrieve("b", np.ones(4), 2, "fs")
        assert m.stop(signal.SIGINT) == 0
        log = m.read_log()
        assert "stopped cleanly" in log
        m.start()
        assert "bank b: 3/1000 entries" in m.read_log()
        st = m.client().stats("b")
        assert st["entries"] == 3 and st["retrievals"] == 1  # usage flushed on the clean stop
        assert m.stop(signal.SIGTERM) == 0
    finally:
        m.close()


def test_second_memd_on_same_data_dir_fails_clearly(memd):
    other = subprocess.run(
        [sys.executable, "-m", "skillmemo.memory_server.daemon", "--data", str(memd.data_dir), "--listen", "tcp/127.0.0.1:0"],
        capture_output=True, text=True, timeout=60,
    )
    assert other.returncode == 2
    assert "in use by another skillmemo-memd" in other.stderr
    assert memd.client().list_banks() == []  # the first one is unharmed


def test_liveliness_token_announces_the_server(memd):
    c = memd.client()
    ids = c.servers(timeout=2)
    assert len(ids) == 1 and len(ids[0]) == 12
    memd.stop()
    assert c.servers(timeout=0.5) == []


def test_default_listen_is_loopback():
    from skillmemo.memory_server.daemon import parse_args

    cfg = parse_args(["--data", "/tmp/x"])
    assert cfg.zenoh.listen == ["tcp/127.0.0.1:7447"] and cfg.zenoh.mode == "router"
    assert parse_args([]).data.endswith("skillmemo/memd")
