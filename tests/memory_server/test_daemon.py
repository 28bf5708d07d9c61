"""skillmemo-memd as a process: clean stop, the data-dir lock, liveliness, persistence."""

import signal
import subprocess
import sys
import time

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


_STOP = """
import sys, threading, time
from skillmemo.memory_server.daemon import stop_within

def wedged_step():  # a stop step that never returns, as a wedged Zenoh close would
    threading.Event().wait()

done = []
stop_within(float(sys.argv[2]), lambda: done.append(1), *([wedged_step] if sys.argv[1] == "wedged" else []))
time.sleep(3 * float(sys.argv[2]))  # past the deadline: a watchdog left armed would end the process here
print("returned", len(done))
"""


def test_a_stop_that_overruns_its_timeout_dumps_every_stack_and_exits_1():
    """memd's stop runs under --stop-timeout: past it every thread's stack goes to the log
    (stderr) and the process ends with status 1, so a wedged stop cannot keep the port; a stop
    within the timeout returns and disarms the watchdog."""
    wedged = subprocess.run([sys.executable, "-c", _STOP, "wedged", "0.5"], capture_output=True, text=True, timeout=120)
    assert wedged.returncode == 1, wedged.stderr
    assert "Timeout" in wedged.stderr and "wedged_step" in wedged.stderr  # the stack names the step that hung
    assert "returned" not in wedged.stdout
    fine = subprocess.run([sys.executable, "-c", _STOP, "fine", "0.5"], capture_output=True, text=True, timeout=120)
    assert fine.returncode == 0 and fine.stdout.strip() == "returned 1", fine.stderr


def test_sigusr1_writes_every_stack_to_the_log_and_memd_serves_on(tmp_path):
    m = MemdProcess(tmp_path / "d").start()
    try:
        c = m.client()
        c.create_bank(BankSchema("b", 4, 2, 3, "fs"))
        m.proc.send_signal(signal.SIGUSR1)
        for _ in range(600):  # the dump is written by a C handler as the signal lands, thread by thread: poll the log
            if "most recent call first" in (log := m.read_log()) and "daemon.py" in log:
                break
            time.sleep(0.1)
        log = m.read_log()
        assert "most recent call first" in log and "daemon.py" in log  # the main thread, waiting in run()
        assert [b.name for b in c.list_banks()] == ["b"]  # still serving
        assert m.stop(signal.SIGTERM) == 0 and "stopped cleanly" in m.read_log()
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


def test_a_memd_behind_a_router_listens_on_nothing_by_default():
    """``--mode client --connect ROUTER`` (a memd or shard joining a fleet's router): no default
    listen endpoint, which would take the router's usual port and stop a second such memd."""
    from skillmemo.memory_server.daemon import parse_args

    cfg = parse_args(["--data", "/tmp/x", "--mode", "client", "--connect", "tcp/127.0.0.1:7000"])
    assert cfg.zenoh.mode == "client" and cfg.zenoh.connect == ["tcp/127.0.0.1:7000"] and cfg.zenoh.listen == []
    assert parse_args(["--data", "/tmp/x", "--mode", "client", "--listen", "tcp/127.0.0.1:7001"]).zenoh.listen == ["tcp/127.0.0.1:7001"]


def test_flags_are_derived_from_memd_config():
    from dataclasses import fields

    from skillmemo.memory_server.daemon import MemdConfig, build_parser, parse_args
    from skillmemo.protocol import defaults

    cfg = parse_args(["--data", "/tmp/x", "--workers", "2", "--flush-interval", "0.25", "--half-life", "3600",
                      "--blas-threads", "2", "--log-level", "debug", "--mode", "peer", "--connect", "tcp/127.0.0.1:7000",
                      "--stop-timeout", "5"])
    assert (cfg.data, cfg.workers, cfg.flush_interval_s, cfg.half_life_s, cfg.blas_threads, cfg.log_level, cfg.stop_timeout_s) == (
        "/tmp/x", 2, 0.25, 3600.0, 2, "DEBUG", 5.0)
    assert cfg.zenoh.mode == "peer" and cfg.zenoh.connect == ["tcp/127.0.0.1:7000"]
    d = parse_args(["--data", "/tmp/x"])
    assert (d.flush_interval_s, d.half_life_s, d.workers) == (defaults.FLUSH_INTERVAL_S, defaults.HALF_LIFE_S, defaults.MEMD_WORKERS)
    assert d == MemdConfig(data="/tmp/x")
    helptext = build_parser().format_help()
    for f in fields(MemdConfig):
        if f.name != "zenoh":
            assert f.metadata["help"].split(",")[0] in " ".join(helptext.split()), f.name
    for flag in ("--data", "--workers", "--flush-interval", "--half-life", "--blas-threads", "--log-level", "--stop-timeout",
                 "--mode", "--connect", "--listen", "--config"):
        assert flag + " " in helptext
