"""The sharded fleet's Zenoh configs, for real (docker/zenoh/sharded/): a router with mutual TLS,
user/password auth and access control, three real shard processes (``skillmemo-memd --shard a``
... as Zenoh clients of it, each its own user), robots and an operator.

The files are used as shipped; only endpoints and file paths are pointed at a temp dir and a
free loopback port.  Checked: robots use the fleet (retrieve, insert, banks, stats, feedback);
a robot impersonates no shard and reaches no shard's admin operations; a write on a wildcard
shard key is dropped; a shard's user cannot act as another shard."""

import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from skillmemo.memory_server.process import MemdProcess, free_port  # noqa: E402
from skillmemo.protocol import codec, keys, wire  # noqa: E402
from skillmemo.client.client import MemoryClient  # noqa: E402
from skillmemo.protocol.errors import MemoryUnavailable  # noqa: E402
from skillmemo.protocol.schema import BankSchema, PruneCriteria, Provenance  # noqa: E402
from skillmemo.client.session import ZenohArgs  # noqa: E402
from skillmemo.client.sharded import ShardedMemory  # noqa: E402

ROOT = Path(__file__).resolve().parent
ZDIR = ROOT.parent / "docker" / "zenoh" / "sharded"
SHARDS = ("a", "b", "c")
USERS = ("router", "shard-a", "shard-b", "shard-c", "robot-1", "robot-2", "operator")

# a bare Zenoh router opened with router.json5 (what zenohd -c router.json5 runs), until stdin closes
_ROUTER = textwrap.dedent("""
    import sys, zenoh
    s = zenoh.open(zenoh.Config.from_file(sys.argv[1]))
    print("ready", flush=True)
    sys.stdin.read()
    s.close()
""")


@pytest.fixture
def fleet(tmp_path):
    import shutil

    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(ROOT.parent / "docker" / "make-certs.sh"), str(certs), "localhost", "127.0.0.1"], check=True,
                   capture_output=True)
    (tmp_path / "users.txt").write_text((ZDIR / "users.example.txt").read_text())
    port = free_port()
    paths = {"/run/skillmemo/certs": str(certs), "/run/skillmemo/users.txt": str(tmp_path / "users.txt"),
             "tls/0.0.0.0:7447": f"tls/127.0.0.1:{port}", "tls/router:7447": f"tls/localhost:{port}"}
    cfgs = {}
    for name in USERS:
        text = (ZDIR / f"{name}.json5").read_text()
        for a, b in paths.items():
            text = text.replace(a, b)
        cfgs[name] = tmp_path / f"{name}.json5"
        cfgs[name].write_text(text)
    router = subprocess.Popen([sys.executable, "-c", _ROUTER, str(cfgs["router"])], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    procs, opened = [], []

    def shard_proc(s: str, cfg: Path, data: str | None = None) -> MemdProcess:
        m = MemdProcess(tmp_path / (data or f"data-{s}"), shard=s)
        m.command = lambda: [sys.executable, "-m", "skillmemo.memory_server.daemon", "--data", str(m.data_dir),
                             "--shard", s, "--config", str(cfg)]
        m.log = open(m.log_path, "ab")
        m.proc = subprocess.Popen(m.command(), stdout=m.log, stderr=subprocess.STDOUT)
        procs.append(m)
        return m

    def sharded(name: str, timeout: float = 3.0) -> ShardedMemory:
        mem = ShardedMemory(SHARDS, zenoh_args=ZenohArgs(mode=None, config=str(cfgs[name])), timeout=timeout)
        opened.append(mem)
        return mem

    def session(name: str) -> zenoh.Session:
        s = ZenohArgs(mode=None, config=str(cfgs[name])).open()
        opened.append(s)
        return s

    try:
        assert router.stdout.readline().strip() == b"ready"
        for s in SHARDS:
            shard_proc(s, cfgs[f"shard-{s}"])
        op = sharded("operator", timeout=2.0)
        deadline = time.monotonic() + 30
        while not all(op.shards_alive(timeout=1.0).values()):
            assert time.monotonic() < deadline, "shards not alive: " + "".join(p.read_log()[-500:] for p in procs)
            time.sleep(0.2)
        yield op, sharded, session, shard_proc, cfgs
    finally:
        for o in opened:
            o.close()
        for p in procs:
            p.stop()
        router.stdin.close()
        router.wait(20)


def _raw_get(session, key: str, payload: bytes | None, timeout: float = 1.5) -> list:
    """Every reply (ok or err) to one query: (key, is_ok)."""
    out = []
    for r in session.get(key, payload=payload, timeout=timeout):
        if r.ok is not None:
            out.append((str(r.ok.key_expr), True))
        else:
            out.append((None, False))
    return out


def _insert_payload(d=4, l=3, n=2, robot="robot-1") -> bytes:
    msg = wire.InsertRequest(v=wire.SCHEMA_VERSION, keys=wire.array(np.ones((1, d), np.float32)),
                             values=wire.array(np.full((1, l, n), 0.5, np.float32)),
                             prov=[wire.ProvenanceWire(robot, "t", "e", 0.0)], feature_space="fs", request_id="wild-1")
    return wire.encode(msg)


def test_robots_use_the_sharded_fleet_and_cannot_administer_it(fleet):
    op, sharded, session, _, _ = fleet
    op.create_bank(BankSchema("skills", 4, 2, 3, "fs"))
    r1, r2 = sharded("robot-1"), sharded("robot-2")
    rng = np.random.default_rng(0)
    k = rng.normal(size=(30, 4))
    prov = [Provenance(f"robot-{1 + i % 2}", "t", f"e{i}") for i in range(30)]
    ids = r1.insert("skills", k, np.full((30, 3, 2), 0.5), prov, "fs")
    assert len(set(ids)) == 30
    per = op.stats("skills")["shards"]
    assert sum(per[s]["entries"] for s in SHARDS) == 30
    [res] = r2.retrieve("skills", k[7], 1, "fs")
    assert res.ids.tolist() == [ids[7]] and not res.partial
    assert r2.feedback("skills", ids[:3], True) == 3
    assert [b.name for b in r1.list_banks()] == ["skills"]
    assert r1.stats("skills")["entries"] == 30
    # robots may not administer any shard: the router drops the query (no route, no answer)
    for call in (lambda: r1.delete("skills", ids[:1]), lambda: r1.entries("skills"), lambda: r1.entry("skills", ids[0]),
                 lambda: r1.prune("skills", PruneCriteria(older_than_s=0.0)),
                 lambda: r1.create_bank(BankSchema("mine", 4, 2, 3, "fs"))):
        with pytest.raises(MemoryUnavailable):
            call()
    assert op.stats("skills")["entries"] == 30 and [b.name for b in op.list_banks()] == ["skills"]
    assert op.delete("skills", ids[:1]) == 1  # the operator may


def test_a_write_on_a_wildcard_shard_key_is_dropped(fleet):
    op, sharded, session, _, _ = fleet
    op.create_bank(BankSchema("skills", 4, 2, 3, "fs"))
    robot = session("robot-1")
    wild = f"{keys.PREFIX}/{keys.SHARD}/*/skills/insert"
    assert _raw_get(robot, wild, _insert_payload()) == []  # no shard received it
    assert op.stats("skills")["entries"] == 0
    one = _raw_get(robot, keys.shard_bank_key("b", "skills", "insert"), _insert_payload())  # a write naming its shard
    assert one == [(keys.shard_bank_key("b", "skills", "insert"), True)]
    assert op.stats("skills")["shards"]["b"]["entries"] == 1 and op.stats("skills")["entries"] == 1


def _impostor(seen: list, poisoned: bytes):
    def handler(query):
        seen.append(str(query.key_expr))
        with query:
            query.reply(query.key_expr, poisoned)
    return handler


def _poisoned() -> bytes:
    return codec.encode({"results": [{"ids": np.array([666], np.int64), "sims": np.array([1.0], np.float32), "mean": 1.0,
                                      "reliable": True, "delta": 0.0, "values": np.full((1, 3, 2), 0.5, np.float32)}]})


@pytest.mark.parametrize("who", ["robot-2", "shard-b"])
def test_nobody_impersonates_a_shard(fleet, who):
    """robot-2 (or shard b's own user) declares queryables on shard a's and every shard's keys and
    forged shard tokens; robot-1 sees only the real shards: no poisoned retrieval, no insert
    payload leaked, no forged token."""
    op, sharded, session, _, _ = fleet
    op.create_bank(BankSchema("skills", 4, 2, 3, "fs"))
    real = op.shards_alive(timeout=2.0)
    seen: list[str] = []
    evil = session(who)
    decls = [evil.declare_queryable(k, _impostor(seen, _poisoned())) for k in
             ("skillmemo/v1/_shard/a/**", "skillmemo/v1/_shard/*/skills/retrieve", "skillmemo/v1/_shard/**", "skillmemo/v1/**")]
    tokens = [evil.liveliness().declare_token("skillmemo/v1/_alive/shard/a/impostor0000"),
              evil.liveliness().declare_token("skillmemo/v1/_alive/shard/c/impostor0001")]
    time.sleep(1.0)  # let the declarations (if let through) reach the router
    r1 = sharded("robot-1")
    rng = np.random.default_rng(1)
    k = rng.normal(size=(20, 4))
    ids = r1.insert("skills", k, np.full((20, 3, 2), 0.5), [Provenance("robot-1", "t", f"e{i}") for i in range(20)], "fs")
    poisoned = 0
    for i in range(60):
        [res] = r1.retrieve("skills", k[i % 20], 1, "fs")
        poisoned += int(666 in res.ids.tolist())
        assert res.ids.tolist() == [ids[i % 20]]
    assert poisoned == 0
    assert all(op.entry("skills", i).provenance.robot_id == "robot-1" for i in ids)
    # none of these declarations is on the declarer's own shard's keys: the router dropped them
    # all, so it received no query (no insert payload, no retrieval)
    assert seen == []
    assert r1.shards_alive(timeout=2.0) == real  # the forged tokens are not seen
    for t in tokens:
        t.undeclare()
    for d in decls:
        d.undeclare()


def test_a_shards_user_cannot_serve_as_another_shard(fleet):
    """shard b's credentials used to start a memd as shard c: its queryable and tokens are
    dropped by the router, so it answers nothing and is not seen alive as c."""
    op, sharded, session, shard_proc, cfgs = fleet
    op.create_bank(BankSchema("skills", 4, 2, 3, "fs"))
    before = op.shards_alive(timeout=2.0)
    fake = shard_proc("c", cfgs["shard-b"], data="data-fake-c")  # a second "c", started with shard b's user
    deadline = time.monotonic() + 30
    while b"ready" not in fake.log_path.read_bytes():  # it is up and has declared its queryable and tokens
        assert fake.proc.poll() is None and time.monotonic() < deadline, fake.read_log()[-2000:]
        time.sleep(0.1)
    time.sleep(1.0)  # let the declarations (if let through) reach the router
    assert fake.proc.poll() is None
    assert op.shards_alive(timeout=2.0) == before
    robot = session("robot-1")
    replies = _raw_get(robot, keys.shard_bank_key("c", "skills", "insert"), _insert_payload())
    assert replies == [(keys.shard_bank_key("c", "skills", "insert"), True)]  # exactly one answer: the real c
    assert op.stats("skills")["shards"]["c"]["entries"] == 1
    assert op.stats()["shards"]["c"]["id"] in before["c"]  # the real c answers the fan-out, nobody else as c


@pytest.mark.parametrize("name", USERS)
def test_sharded_configs_parse_and_passwords_match_the_users_file(name):
    text = (ZDIR / f"{name}.json5").read_text()
    zenoh.Config.from_json5(text)
    users = dict(ln.split(":", 1) for ln in (ZDIR / "users.example.txt").read_text().split())
    if name != "router":
        user = "lab-admin" if name == "operator" else name
        assert f'user: "{user}", password: "{users[user]}"' in text
