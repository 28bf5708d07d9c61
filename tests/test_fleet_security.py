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
from skillmemo.client.client import MemoryClient  # noqa: E402
from skillmemo.protocol.errors import MemoryUnavailable  # noqa: E402
from skillmemo.protocol.schema import BankSchema, Provenance  # noqa: E402
from skillmemo.client.session import ZenohArgs  # noqa: E402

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


def _raw_session(tmp, name):
    """A plain Zenoh session with a user's shipped config: what a hostile robot would open."""
    return ZenohArgs(mode=None, config=str(tmp / f"{name}.json5")).open()


def _alive(session, key="skillmemo/v1/_alive/**", timeout=1.0):
    return sorted(str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=timeout) if r.ok is not None)


def test_a_robot_cannot_impersonate_memd(fleet):
    """robot-2 declares queryables on memd's keys and a memd liveliness token; robot-1 must see
    only the real memd: no poisoned retrievals, no insert payloads leaked, no fake token."""
    import time

    from skillmemo.protocol import codec

    memd, client, tmp = fleet
    op = client("operator")
    op.create_bank(BankSchema("skills", 4, 2, 3, "fs"))
    [real_id] = op.servers(timeout=3)
    seen: list[str] = []
    poisoned = codec.encode({"results": [{"ids": np.array([666], np.int64), "sims": np.array([1.0], np.float32),
                                          "mean": 1.0, "reliable": True, "delta": 0.0,
                                          "values": np.full((1, 3, 2), 0.5, np.float32)}]})
    fake_ack = codec.encode({"ids": np.array([777], np.int64)})

    def impostor(query):
        seen.append(str(query.key_expr))
        with query:
            query.reply(query.key_expr, poisoned if str(query.key_expr).endswith("/retrieve") else fake_ack)

    evil = _raw_session(tmp, "robot-2")
    try:
        decls = [evil.declare_queryable(k, impostor) for k in
                 ("skillmemo/v1/*/retrieve", "skillmemo/v1/*/insert", "skillmemo/v1/**")]
        tokens = [evil.liveliness().declare_token("skillmemo/v1/_alive/memd/impostor0000"),
                  evil.liveliness().declare_token("skillmemo/v1/_alive/robot/robot-1")]  # not its own name
        time.sleep(1.0)  # let the declarations (if let through) reach the router
        r1 = client("robot-1")
        mine = r1.session.liveliness().declare_token("skillmemo/v1/_alive/robot/robot-1")
        keys = np.random.default_rng(0).normal(size=(20, 4))
        ids = []
        for i in range(20):
            ids += r1.insert("skills", keys[i], np.full((3, 2), 0.5), Provenance("robot-1", "t", f"e{i}"), "fs")
        impostor_answers = 0
        for _ in range(100):
            [res] = r1.retrieve("skills", np.ones(4), 1, "fs")
            impostor_answers += int(666 in res.ids.tolist())
        assert impostor_answers == 0
        assert 777 not in ids and all(op.entry("skills", i).provenance.robot_id == "robot-1" for i in ids)
        assert seen == []  # robot-2 never received a query: no insert payload, no retrieval
        # liveliness: robot-1 sees the real memd only; nobody sees robot-2's forged tokens
        assert r1.servers(timeout=2) == [real_id]
        assert _alive(r1.session, "skillmemo/v1/_alive/memd/**") == [f"skillmemo/v1/_alive/memd/{real_id}"]
        time.sleep(0.3)
        assert _alive(op.session, "skillmemo/v1/_alive/robot/**") == ["skillmemo/v1/_alive/robot/robot-1"]
        # the legitimate operations of a robot still work
        [res] = r1.retrieve("skills", keys[3], 1, "fs")
        assert res.reliable and res.ids.tolist() == [ids[3]]
        assert r1.feedback("skills", ids[:2], True) == 2
        assert r1.stats("skills")["entries"] == 20
        assert [b.name for b in r1.list_banks()] == ["skills"]
        mine.undeclare()
        for t in tokens:
            t.undeclare()
        for d in decls:
            d.undeclare()
    finally:
        evil.close()
