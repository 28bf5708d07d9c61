"""Ctrl-C in the long commands (issue 18, point 4): a prompt exit with status 130, one line saying
what was kept and how to resume, no traceback from the command or its worker processes.

The command runs in its own session and SIGINT goes to its whole process group, as a terminal's
Ctrl-C does.  Guarded by generous timeouts only: no timing bound.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from running import GUARD_S, Running, script


def test_ctrl_c_in_the_study_keeps_the_finished_steps_and_says_how_to_resume(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("pybullet")
    out = tmp_path / "smoke"
    run = Running([script("skillmemo-study"), "--out", out])
    try:
        run.wait_for("stage train")  # collection finished, training (2 worker processes) under way
        rc, err = run.ctrl_c()
    finally:
        gone = run.group_gone()
        run.kill()
    assert rc == 130, err[-3000:]
    assert "Traceback" not in err, err[-5000:]
    assert f"skillmemo-study: interrupted; the finished steps are kept in {out}" in err
    assert "run the same command again to resume" in err
    assert gone, "a worker or memd outlived the study"
    assert any((out / "demos").rglob("*.mcap"))  # the finished collection is kept


def test_ctrl_c_in_the_robot_says_what_was_kept(memd, tmp_path):
    torch = pytest.importorskip("torch")
    pytest.importorskip("pybullet")
    from skillmemo.policy_client.checkpoint import save_checkpoint
    from skillmemo.policy_client.config import MemoryBuildConfig, ModelConfig
    from skillmemo.policy_client.memory import bank_schema
    from skillmemo.policy_client.model import EGTSPolicy

    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig()).eval()  # untrained: the tabletop's default sizes
    ckpt = tmp_path / "p.pt"
    save_checkpoint(ckpt, pol)
    memd.client(timeout=20).create_bank(bank_schema(pol, MemoryBuildConfig(bank="fleet")))
    log = tmp_path / "r.jsonl"
    run = Running([script("skillmemo-robot"), "--robot-id", "r1", "--ckpt", ckpt, "--bank", "fleet", "--episodes", "50",
                   "--seed-offset", "7", "--log", log, "--mode", "peer", "--connect", memd.endpoint])
    try:
        run.wait_for("r1:   0%")  # the first episode is running (pybullet stepping)
        rc, err = run.ctrl_c()
    finally:
        run.kill()
    assert rc == 130, err[-3000:]
    assert "Traceback" not in err, err[-5000:]
    line = next(ln for ln in err.splitlines() if "interrupted" in ln)
    assert f"r1: interrupted in episode 1 of 50; 0 finished episodes kept in {log}" in line
    assert "--seed-offset 7 --episodes 50" in line and "0 undelivered" in line


def _memd_children(pid: int) -> list[int]:
    """Pids of the skillmemo-memd processes whose parent is ``pid`` (read from /proc)."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (d / "cmdline").read_bytes()
        except (FileNotFoundError, ProcessLookupError, PermissionError, IndexError):
            continue  # the process ended while being read
        if ppid == pid and b"skillmemo.memory_server.daemon" in cmd:
            found.append(int(d.name))
    return found


def _pid_gone(pid: int, within_s: float = 60.0) -> bool:
    t_end = time.monotonic() + within_s
    while time.monotonic() < t_end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        try:  # a zombie (ended, not yet reaped by init) counts as gone
            if (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                return True
        except FileNotFoundError:
            return True
        time.sleep(0.2)
    return False


def test_sigterm_to_the_study_stops_its_memd_and_says_what_was_kept(tmp_path):
    """SIGTERM to the study process alone (as `kill PID` or a job scheduler sends it, not to the
    group): the same clean-up as Ctrl-C, the memd it started included, and status 143."""
    pytest.importorskip("torch")
    pytest.importorskip("pybullet")
    out = tmp_path / "tiny"
    run = Running([script("skillmemo-study"), "--out", out, "--demos-per-task", "1", "--train-steps", "2",
                   "--workers", "1", "--eval-episodes", "1", "--val-episodes", "1", "--precheck-unseen-demos", "0"])
    memd = []
    try:
        run.wait_for("skillmemo-memd up on")
        memd = _memd_children(run.p.pid)
        assert len(memd) == 1, memd
        os.kill(run.p.pid, signal.SIGTERM)
        try:
            rc = run.p.wait(timeout=GUARD_S)
        except subprocess.TimeoutExpired:
            pytest.fail("the study did not exit after SIGTERM")
        run._t.join(timeout=30)
        err = run.err.decode(errors="replace")
        memd_gone = _pid_gone(memd[0])
    finally:
        run.kill()
        for pid in memd:  # never leave a memd behind, even when the test fails
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    assert memd_gone, "the study's memd outlived it"
    assert rc == 143, err[-3000:]
    assert "Traceback" not in err, err[-5000:]
    assert f"skillmemo-study: terminated; the finished steps are kept in {out}" in err
