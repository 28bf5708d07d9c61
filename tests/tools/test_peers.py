"""tools/perf: the peers of memd (tools/perf/peers/) and their runner (tools/perf/run_peers.py).

Every test talks to real server processes on loopback and stops them, pass or fail.  memd always
runs; Chroma and Milvus Lite only where their client libraries are installed (the ``peers``
extra: ``pip install -e '.[peers]'``).  No timing bound anywhere: the runner's figures are only
checked to be there."""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

PERF = Path(__file__).resolve().parents[2] / "tools" / "perf"


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


run_peers = _load("run_peers", PERF / "run_peers.py")  # puts tools/perf on sys.path: the package `peers`
from peers import BankSpec, peer_class  # noqa: E402
from peers.base import ServerProcess, port_open  # noqa: E402
from peers.workload import exact_top, make_bank, make_queries, recall_at_k  # noqa: E402


def _needs(name: str) -> None:
    """Skip unless the client library of peer ``name`` is installed."""
    if name == "chroma":
        pytest.importorskip("chromadb")
    elif name == "milvus":
        pytest.importorskip("pymilvus")
        pytest.importorskip("milvus_lite")


def _ports(address: dict) -> list[int]:
    if "port" in address:
        return [address["port"]]
    return [int(address["endpoint"].rsplit(":", 1)[1])]


@pytest.fixture(params=["memd", "chroma", "milvus"])
def peer(request, tmp_path):
    """A started peer (``.peer``, ``.address``), always stopped afterwards."""
    _needs(request.param)
    p = peer_class(request.param)()
    try:
        address = p.start(tmp_path)
        yield SimpleNamespace(peer=p, address=address, name=request.param)
    finally:
        p.stop()
    assert not p.running


def test_each_peer_inserts_finds_and_returns_the_values(peer):
    keys, values = make_bank(40, 32, 5, 16, clusters=4, seed=3)
    bank = BankSpec("t_bank", 32, 5, 16, capacity=64)
    with peer.peer.connect(peer.address) as c:
        c.create(bank)
        ids = c.insert(bank, np.arange(30), keys[:30], values[:30]) + c.insert(bank, np.arange(30, 40), keys[30:], values[30:])
        c.settle(bank)
        assert len(ids) == 40 and len(set(ids)) == 40
        assert c.count(bank) == 40
        row_of = {i: r for r, i in enumerate(ids)}
        exact = exact_top(keys, keys[:10], 8)
        found = []
        for j in range(10):
            got, vals = c.search(bank, keys[j], 8)
            rows = [row_of[int(i)] for i in got]
            assert rows[0] == j, f"{peer.name}: a stored key's nearest entry is itself"
            np.testing.assert_array_equal(vals, values[rows])  # the same L x N bytes back
            found.append(rows)
        assert recall_at_k(exact, np.asarray(found)) == pytest.approx(1.0)
    # and a client in another process reaches the same server
    code = ("import json, sys; sys.path.insert(0, sys.argv[1]); from peers import peer_class, BankSpec; import numpy as np\n"
            "a = json.loads(sys.argv[2]); b = BankSpec('t_bank', 32, 5, 16, 64)\n"
            "with peer_class(a['peer']).connect(a) as c: print(c.count(b))")
    out = subprocess.run([sys.executable, "-c", code, str(PERF), json.dumps(peer.address)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "40"


@pytest.mark.parametrize("other", [None, "chroma", "milvus"])
def test_the_runner_end_to_end(tmp_path, other):
    """memd (with one other peer where it is installed), M = 200, 2 clients: every field of the
    JSON is there, memd's recall@8 against brute force is 1 (exact below its IVF crossover), and
    every server is stopped when the run ends."""
    names = ["memd"] + ([other] if other else [])
    if other:
        _needs(other)
    out = tmp_path / "peers.json"
    rc = run_peers.main(["--sizes", "200", "--peers", ",".join(names), "--clients", "2", "--queries", "6", "--warmup", "2",
                         "--rounds", "1", "--batch", "64", "--single-inserts", "3", "--distinct-queries", "24",
                         "--workdir", str(tmp_path / "work"), "--out", str(out), "--no-progress"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert len(res["loadavg_start"]) == 3 and len(res["loadavg_end"]) == 3
    assert res["config"]["sizes"] == [200] and res["config"]["clients"] == 2 and res["config"]["metric"] == "cosine"
    assert set(res["peers"]) == set(names)
    for name in names:
        assert res["peers"][name]["versions"] and res["peers"][name]["index"]
        for port in _ports(res["peers"][name]["address"]):
            assert not port_open(port), f"{name} still listens on {port} after the run"
    size = res["sizes"]["200"]
    for name in names:
        r = size["peers"][name]
        assert r["insert"]["entries"] == 200 and r["insert"]["entries_per_s"] > 0
        assert r["settle_s"] >= 0
        assert r["recall"]["queries"] == 24 and 0 <= r["recall"]["recall_at_8"] <= 1
        assert r["recall"]["values_match"], f"{name} returned other values than it was given"
        assert r["single_client"]["n"] == 6
        for k in ("p50_us", "p99_us", "qps"):
            assert r["single_client"][k] > 0
        c = r["concurrent"]
        assert c["clients"] == 2 and len(c["rounds"]) == 1 and c["rounds"][0]["n"] == 2 * 6
        for k in ("qps", "p50_us", "p99_us"):
            assert c[k] > 0
        assert r["single_insert"]["n"] == 3 and r["single_insert"]["p50_us"] > 0
        ratios = size["ratios_to_memd"][name]
        assert set(ratios) == {label for label, _, _ in run_peers.RATIO_FIELDS}
        assert all(v is not None and v > 0 for v in ratios.values())
    assert all(v == pytest.approx(1.0) for v in size["ratios_to_memd"]["memd"].values())
    assert size["peers"]["memd"]["recall"]["recall_at_8"] == pytest.approx(1.0)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_a_killed_runner_leaves_no_server_behind(tmp_path, sig):
    """`kill PID` unwinds the runner (every server stopped on the way out); SIGKILL, which no
    handler sees, still takes the servers with it (they die with their parent)."""
    cmd = [sys.executable, str(PERF / "run_peers.py"), "--sizes", "200", "--peers", "memd", "--clients", "1",
           "--queries", "100000000", "--warmup", "1", "--workdir", str(tmp_path / "work"), "--out", str(tmp_path / "o.json"),
           "--no-progress"]
    runner = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        said = []
        for line in runner.stdout:  # the runner is in its timed phase once memd is started and filled
            said.append(line)
            if line.strip().startswith("started memd:"):
                break
        match = re.search(r"tcp/127\.0\.0\.1:(\d+)", "".join(said))
        assert match, f"the runner never started memd: {''.join(said)[-2000:]}"
        port = int(match.group(1))
        assert port_open(port)
        runner.send_signal(sig)
        runner.wait(120)
    finally:
        if runner.poll() is None:
            runner.kill()
            runner.wait()
        runner.stdout.close()
    assert runner.returncode == (128 + sig if sig == signal.SIGTERM else -sig)
    for _ in range(600):  # the kernel signals the orphan asynchronously: give it up to a minute to exit
        if not port_open(port):
            break
        time.sleep(0.1)
    if port_open(port):  # say what memd is doing (SIGUSR1: every thread's stack to its log), then end it
        def logs():
            return "".join(f.read_text(errors="replace")[-8000:] for f in (tmp_path / "work").rglob("*.log"))
        pids = [int(p) for p in re.findall(r"ready: .* pid=(\d+)", logs())]
        for how in (signal.SIGUSR1, signal.SIGKILL):
            for pid in pids:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, how)
            time.sleep(1.0)  # let the stacks reach the log
        text = logs()
        pytest.fail(f"memd still listens on {port} after the runner got {sig!r}; its log:\n{text}")


def test_milvus_lite_serves_one_process_per_data_dir(tmp_path):
    """Why the Milvus peer runs Milvus Lite's standalone server: while it holds its data dir, a
    second process that opens the same one (as ``MilvusClient("x.db")`` does) is refused."""
    _needs("milvus")
    with peer_class("milvus")() as p:
        p.start(tmp_path)
        code = "import sys; from milvus_lite import MilvusLite; MilvusLite(sys.argv[1])"
        out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "milvus")], capture_output=True, text=True, timeout=120)
    assert out.returncode != 0
    assert "DataDirLockedError" in out.stderr


def test_a_server_that_dies_at_start_says_why(tmp_path):
    proc = ServerProcess("fake", [sys.executable, "-c", "import sys; print('no such option'); sys.exit(3)"], tmp_path / "fake.log")
    with pytest.raises(RuntimeError, match=r"(?s)fake server exited with 3.*no such option"):
        proc.start(lambda: False, wait=60)
    assert not proc.running


def test_the_workload_is_seeded_and_brute_force_is_exact():
    k1, v1 = make_bank(100, 16, 5, 4, clusters=3, seed=7)
    k2, v2 = make_bank(100, 16, 5, 4, clusters=3, seed=7)
    np.testing.assert_array_equal(k1, k2)
    np.testing.assert_array_equal(v1, v2)
    np.testing.assert_allclose(np.linalg.norm(k1, axis=1), 1.0, rtol=1e-5)
    assert v1.shape == (100, 4, 5) and np.allclose(v1.sum(-1), 1.0, atol=1e-5)
    q = make_queries(k1, 20, seed=8)
    top = exact_top(k1, q, 8, chunk=7)  # across chunk edges
    ref = np.argsort(-(q @ k1.T), axis=1, kind="stable")[:, :8]
    np.testing.assert_array_equal(top, ref)


def test_bad_arguments_are_refused():
    with pytest.raises(SystemExit):
        run_peers.parse_args(["--peers", "memd,faiss"])
    with pytest.raises(SystemExit):
        run_peers.parse_args(["--sizes", "4"])
