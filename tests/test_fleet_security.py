"""The fleet's Zenoh configs, for real: memd as a router with mutual TLS, user/password auth and
access control (docker/zenoh/memd.json5), robots as clients (docker/zenoh/robot-*.json5).

The files are used as shipped; only endpoints and file paths are pointed at a temp dir and a
free loopback port."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from skillmemo.memory_server.process import MemdProcess, free_port  # noqa: E402
from skillmemo.protocol.client import MemoryClient  # noqa: E402
from skillmemo.protocol.errors import MemoryUnavailable  # noqa: E402
from skillmemo.protocol.schema import BankSchema, Provenance  # noqa: E402
from skillmemo.protocol.session import ZenohArgs  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
ZDIR = ROOT / "docker" / "zenoh"


def _retarget(conf_text: str, mapping: dict[str, str]) -> str:
    for a, b in mapping.items():
        conf_text = conf_text.replace(a, b)
    return conf_text


@pytest.fixture
def fleet(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(ROOT / "docker" / "make-certs.sh"), str(certs), "localhost", "127.0.0.1"], check=True,
                   capture_output=True)
    users = (ZDIR / "users.example.txt").read_text()
    (tmp_path / "users.txt").write_text(users)
    port = free_port()
    paths = {"/run/skillmemo/certs": str(certs), "/run/skillmemo/users.txt": str(tmp_path / "users.txt"),
             "tls/0.0.0.0:7447": f"tls/127.0.0.1:{port}", "tls/memd:7447": f"tls/localhost:{port}"}
    cfgs = {}
    for name in ("memd", "robot-1", "robot-2", "operator"):
        p = tmp_path / f"{name}.json5"
        p.write_text(_retarget((ZDIR / f"{name}.json5").read_text(), paths))
        cfgs[name] = p
    memd = MemdProcess(tmp_path / "data", port=port, extra_args=("--config", str(cfgs["memd"])))
    memd.command = lambda: [sys.executable, "-m", "skillmemo.memory_server.daemon", "--data", str(tmp_path / "data"),
                            "--config", str(cfgs["memd"])]
    memd.endpoint = f"tls/localhost:{port}"
    clients = []

    def client(name, timeout=3.0):
        c = MemoryClient(zenoh_args=ZenohArgs(mode=None, config=str(cfgs[name])), timeout=timeout)
        clients.append(c)
        return c

    # memd with its config alone: start it and wait until the operator can reach it
    memd.proc = subprocess.Popen(memd.command(), stdout=open(tmp_path / "memd.log", "wb"), stderr=subprocess.STDOUT)
    memd.log = open(tmp_path / "memd.log", "ab")
    try:
        client("operator", timeout=20).list_banks()
        yield memd, client, tmp_path
    finally:  # always stop the server, even when it never became reachable
        for c in clients:
            c.close()
        memd.stop()


def test_robots_use_operators_administer_strangers_are_refused(fleet):
    memd, client, tmp = fleet
    op = client("operator")
    op.create_bank(BankSchema("skills", 4, 2, 3, "fs"))
    r1, r2 = client("robot-1"), client("robot-2")
    ids = r1.insert("skills", np.ones(4), np.full((3, 2), 0.5), Provenance("robot-1"), "fs")
    [res] = r2.retrieve("skills", np.ones(4), 1, "fs")
    assert res.reliable and res.ids.tolist() == ids
    assert r2.feedback("skills", ids, True) == 1
    assert r1.stats("skills")["entries"] == 1
    # robots may not administer: the access-control rules drop the query (no route, no answer)
    for call in (lambda: r1.delete("skills", ids), lambda: r1.entries("skills"),
                 lambda: r1.create_bank(BankSchema("mine", 4, 2, 3, "fs"))):
        with pytest.raises(MemoryUnavailable):
            call()
    assert op.stats("skills")["entries"] == 1 and [b.name for b in op.list_banks()] == ["skills"]
    assert op.delete("skills", ids) == 1  # the operator may


def test_wrong_password_and_plain_tcp_are_refused(fleet):
    memd, client, tmp = fleet
    bad = tmp / "bad.json5"
    bad.write_text((tmp / "robot-1.json5").read_text().replace('password: "', 'password: "x'))
    c = MemoryClient(zenoh_args=ZenohArgs(mode=None, config=str(bad)), timeout=1.0)
    try:
        with pytest.raises(MemoryUnavailable):
            c.list_banks()
    finally:
        c.close()
    port = memd.endpoint.rsplit(":", 1)[1]
    plain = MemoryClient(f"tcp/127.0.0.1:{port}", mode="client", timeout=1.0)
    try:
        with pytest.raises(MemoryUnavailable):
            plain.list_banks()
    finally:
        plain.close()
