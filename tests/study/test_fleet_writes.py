"""The fleet robot's end-of-episode writes (issue 18, point 6): their own timeout, a retry with the
same request id that memd counts once, and a count of what could not be delivered.

Real memd processes on loopback; an unanswered attempt is a frozen memd (SIGSTOP), not a stub.
"""

from __future__ import annotations

import numpy as np
import pytest

from skillmemo.memory_server.local import LocalMemory
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable
from skillmemo.protocol.schema import BankSchema, Provenance
from skillmemo.study.fleet import RetriedWrites, RobotWrites, build_parser


def _bank(mem, n=4):
    mem.create_bank(BankSchema("b", 4, 2, 3, "fs"), exist_ok=True)
    rng = np.random.default_rng(0)
    return mem.insert("b", rng.normal(size=(n, 4)), rng.dirichlet(np.ones(2), size=(n, 3)), Provenance("r", "t", "e"), "fs")


@pytest.mark.parametrize("where", ["local", "memd"])
def test_feedback_is_counted_once_per_request_id(where, request):
    mem = LocalMemory() if where == "local" else request.getfixturevalue("memd").client(timeout=20)
    ids = _bank(mem)
    assert mem.feedback("b", ids[:2], True, request_id="ep-1") == 2
    assert mem.feedback("b", ids[:2], True, request_id="ep-1") == 2  # the retry: counted already
    assert mem.feedback("b", ids[:2], True) == 2  # no id: a new report
    assert [mem.entry("b", i).successes for i in ids[:2]] == [2, 2]
    with pytest.raises(MemoryRejected) as e:
        mem.feedback("b", ids[:3], False, request_id="ep-1")  # the same id for another report
    assert e.value.code is ErrorCode.REQUEST_ID_REUSED
    assert [mem.entry("b", i).outcome_failures for i in ids] == [0, 0, 0, 0]
    with pytest.raises(MemoryRejected) as e:
        mem.feedback("b", ids, True, request_id="not ok!")
    assert e.value.code is ErrorCode.BAD_REQUEST


def test_a_write_not_answered_is_sent_again_with_its_id_and_stored_once(memd):
    client = memd.client(timeout=20)
    ids = _bank(client)
    thawed = []

    def between_attempts(_seconds):  # memd is frozen for the first attempt only
        if not thawed:
            memd.thaw()
            thawed.append(True)

    mem = RetriedWrites(memd.client(timeout=20), RobotWrites(write_timeout_s=0.3, write_retries=2), sleep=between_attempts)
    memd.freeze()
    assert mem.feedback("b", ids[:2], True) == 2
    assert thawed and mem.retried["feedback"] == 1 and mem.delivered["feedback"] == 1
    assert [client.entry("b", i).successes for i in ids[:2]] == [1, 1]  # the late first attempt is not counted twice

    thawed.clear()
    rng = np.random.default_rng(1)
    memd.freeze()
    new = mem.insert("b", rng.normal(size=(3, 4)), rng.dirichlet(np.ones(2), size=(3, 3)), Provenance("r", "t", "e2"), "fs")
    assert mem.retried["insert"] == 1 and len(new) == 3
    assert client.stats("b")["entries"] == 4 + 3  # stored once
    assert mem.summary() == "writes: 2 delivered (2 after a retry), 0 undelivered"


def test_a_write_never_answered_is_counted_undelivered(memd):
    client = memd.client(timeout=20)
    ids = _bank(client)
    mem = RetriedWrites(memd.client(timeout=20), RobotWrites(write_timeout_s=0.2, write_retries=1), sleep=lambda s: None)
    memd.freeze()
    try:
        with pytest.raises(MemoryUnavailable, match="not delivered after 2 attempts"):
            mem.feedback("b", ids, False)
    finally:
        memd.thaw()
    assert mem.undelivered["feedback"] == 1 and mem.summary() == "writes: 0 delivered (0 after a retry), 1 undelivered"
    with pytest.raises(MemoryRejected):  # a refusal is an answer: not retried, not undelivered
        mem.feedback("nope", ids, False)
    assert mem.undelivered["feedback"] == 1


def test_robot_write_flags():
    from skillmemo.protocol.config import config_from_args

    base = ["--ckpt", "x.pt", "--log", "l.jsonl", "--bank", "b", "--robot-id", "r"]
    ap = build_parser()
    assert config_from_args(RobotWrites, ap.parse_args(base)) == RobotWrites()
    got = config_from_args(RobotWrites, ap.parse_args([*base, "--write-timeout", "5", "--write-retries", "0"]))
    assert got == RobotWrites(write_timeout_s=5.0, write_retries=0)
    for bad in (["--write-timeout", "0"], ["--write-retries", "-1"]):
        with pytest.raises(ValueError, match="RobotWrites"):
            config_from_args(RobotWrites, ap.parse_args([*base, *bad]))


def test_robot_bad_checkpoint_and_log_are_one_line(tmp_path, capsys):
    pytest.importorskip("torch")
    from skillmemo.study.fleet import main

    f = tmp_path / "afile"
    f.write_text("not a checkpoint")
    base = ["--bank", "b", "--robot-id", "r", "--connect", "tcp/127.0.0.1:9"]
    assert main(["--ckpt", str(f), "--log", str(tmp_path / "l.jsonl"), *base]) == 2
    err = capsys.readouterr().err.strip()
    assert "not a skillmemo.policy checkpoint" in err and len(err.splitlines()) == 1
    assert main(["--ckpt", str(tmp_path / "missing.pt"), "--log", str(tmp_path / "l.jsonl"), *base]) == 2
    assert "missing.pt: No such file or directory" in capsys.readouterr().err


def test_study_out_is_a_file(tmp_path, capsys):
    from skillmemo.study.cli import main

    f = tmp_path / "afile"
    f.write_text("x")
    assert main(["--out", str(f)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--out and --results must be directories" in err and len(err.splitlines()) == 1
