"""skillmemo-mem against a live daemon, through the installed console script."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skillmemo.protocol.schema import Provenance


def mem_cli(memd, *args, ok=True):
    exe = shutil.which("skillmemo-mem") or str(Path(sys.executable).with_name("skillmemo-mem"))
    p = subprocess.run([exe, "--mode", "peer", "--connect", memd.endpoint, "--timeout", "10", *args],
                       capture_output=True, text=True, timeout=60)
    if ok:
        assert p.returncode == 0, p.stderr
    return p


def test_cli_end_to_end(memd, tmp_path):
    out = mem_cli(memd, "create", "skills", "--dim", "8", "--experts", "3", "--segment-len", "4",
                  "--feature-space", "enc-1", "--capacity", "50", "--delta", "0.2").stdout
    assert "created skills" in out
    assert "d=8 N=3 L=4 capacity=50 delta=0.2 feature_space=enc-1" in mem_cli(memd, "banks").stdout
    c = memd.client()
    rng = np.random.default_rng(0)
    keys = rng.normal(size=(12, 8))
    ids = c.insert("skills", keys, rng.dirichlet(np.ones(3), size=(12, 4)),
                   [Provenance(f"robot-{i % 2}", "put lemon on plate", f"ep{i}") for i in range(12)], "enc-1")
    c.retrieve("skills", keys[:3], 2, "enc-1")

    table = mem_cli(memd, "stats").stdout
    assert "skills" in table and "12/50" in table and "robot-0:6,robot-1:6" in table
    st = json.loads(mem_cli(memd, "stats", "--json").stdout)["banks"]["skills"]
    assert st["entries"] == 12 and st["retrievals"] == 3 and st["latency_us"]["p50"] > 0

    ls = mem_cli(memd, "ls", "skills", "--limit", "5").stdout.splitlines()
    assert len(ls) == 6 and "put lemon on plate" in ls[1]
    show = mem_cli(memd, "show", "skills", str(ids[0])).stdout
    assert "gating profile (L=4 x N=3)" in show and "robot='robot-0'" in show
    shown = json.loads(mem_cli(memd, "show", "skills", str(ids[0]), "--json").stdout)
    np.testing.assert_allclose(shown["key"], keys[0], rtol=1e-6)

    dry = mem_cli(memd, "prune", "skills", "--keep", "10", "--dry-run").stdout
    assert "would remove 2 entries" in dry
    assert c.stats("skills")["entries"] == 12
    assert "removed 2 entries" in mem_cli(memd, "prune", "skills", "--keep", "10").stdout
    assert "deleted 1 of 2 ids" in mem_cli(memd, "delete", "skills", str(ids[-1]), "999999").stdout

    f = tmp_path / "skills.mcap"
    assert "exported 9 entries" in mem_cli(memd, "export", "skills", str(f)).stdout
    assert "imported 9 entries into skills-copy" in mem_cli(memd, "import", str(f), "--as", "skills-copy").stdout
    a = {(e.provenance, tuple(c.entry("skills", e.id).key)) for e in c.entries("skills")}
    b = {(e.provenance, tuple(c.entry("skills-copy", e.id).key)) for e in c.entries("skills-copy")}
    assert a == b  # keys and provenance (incl. created) survive the move


@pytest.mark.parametrize("args,code,msg", [
    (("stats", "nope"), 1, "unknown_bank"),
    (("show", "nope", "1"), 1, "unknown_bank"),
    (("create", "bad/name", "--dim", "4", "--experts", "2", "--segment-len", "2", "--feature-space", "x"), 1, "bad_request"),
    (("prune", "nope", "--older-than", "3x"), 2, "not a duration"),
])
def test_cli_errors(memd, args, code, msg):
    p = mem_cli(memd, *args, ok=False)
    assert p.returncode == code and msg in p.stderr


def test_cli_without_server_says_so(tmp_path):
    exe = shutil.which("skillmemo-mem") or str(Path(sys.executable).with_name("skillmemo-mem"))
    p = subprocess.run([exe, "--connect", "tcp/127.0.0.1:9", "--timeout", "0.3", "stats"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 3 and "is skillmemo-memd running" in p.stderr


@pytest.mark.parametrize("created,ok", [(0.0, True), (1.7e9, True), (253402300799.0, True),
                                        (253402300800.0, False), (1e300, False), (-1.0, False)])
def test_provenance_created_is_bounded_to_year_9999(created, ok):
    from skillmemo.protocol.errors import MemoryRejected

    if ok:
        assert Provenance(created=created).created == created
    else:
        with pytest.raises(MemoryRejected, match=r"provenance.created=.* must be Unix seconds in \[0, 253402300799\]"):
            Provenance(created=created)


def test_timestamps_render_whatever_is_stored():
    from skillmemo.memory_server.cli import _ts

    assert _ts(0) == "never" and _ts(1e9).startswith("2001-09-")
    for v in (1e300, float("inf"), float("nan"), -5.0, 1e20):
        assert _ts(v) == repr(v)


def test_far_future_insert_refused_and_stored_ones_still_list(memd, tmp_path):
    import sqlite3

    from skillmemo.protocol.errors import ErrorCode, MemoryRejected
    from skillmemo.protocol.schema import BankSchema

    c = memd.client()
    c.create_bank(BankSchema("b", 4, 2, 3, "fs"))
    hostile = Provenance.stored("r", "t", "e", 1e300)  # unchecked, as a hostile client would send it
    with pytest.raises(MemoryRejected) as exc:
        c.insert("b", np.ones(4), np.full((3, 2), 0.5), hostile, "fs")
    assert exc.value.code == ErrorCode.BAD_REQUEST and "provenance.created=1e+300" in exc.value.message
    assert c.stats("b")["entries"] == 0  # nothing changed
    [eid] = c.insert("b", np.ones(4), np.full((3, 2), 0.5), Provenance("r", "t", "e"), "fs")
    # a value stored before the bound existed (or by hand): ls and show print it as a number
    memd.stop()
    db = sqlite3.connect(memd.data_dir / "skillmemo.sqlite")
    db.execute("UPDATE entries SET created=1e300, last_used=1e300, uses=1")
    db.commit()
    db.close()
    memd.start()
    ls = mem_cli(memd, "ls", "b")
    assert "1e+300" in ls.stdout and "Traceback" not in ls.stderr
    show = mem_cli(memd, "show", "b", str(eid))
    assert "created=1e+300" in show.stdout and "last_used=1e+300" in show.stdout
    assert json.loads(mem_cli(memd, "ls", "b", "--json").stdout)[0]["prov"]["created"] == 1e300
    assert "exported 1 entries" in mem_cli(memd, "export", "b", str(tmp_path / "b.mcap")).stdout
