"""Ctrl-C in the long commands (issue 18, point 4): a prompt exit with status 130, one line saying
what was kept and how to resume, no traceback from the command or its worker processes.

The command runs in its own session and SIGINT goes to its whole process group, as a terminal's
Ctrl-C does.  Guarded by generous timeouts only: no timing bound.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections import Counter
from pathlib import Path

import pytest

from running import GUARD_S, Running, script


def test_ctrl_c_in_the_study_keeps_the_finished_steps_and_says_how_to_resume(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("pybullet")
    out = tmp_path / "smoke"
    run = Running([script("skillmemo-study"), "--preset", "smoke", "--out", out])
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
    run = Running([script("skillmemo-study"), "--preset", "smoke", "--out", out, "--demos-per-task", "1", "--train-steps", "2",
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


def _robot(memd, tmp_path, *flags):
    """A real skillmemo-robot on an untrained checkpoint and a fresh bank, short episodes."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("pybullet")
    from skillmemo.policy_client.checkpoint import save_checkpoint
    from skillmemo.policy_client.config import MemoryBuildConfig, ModelConfig
    from skillmemo.policy_client.memory import bank_schema
    from skillmemo.policy_client.model import EGTSPolicy

    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig()).eval()
    ckpt = tmp_path / "p.pt"
    save_checkpoint(ckpt, pol)
    memd.client(timeout=20).create_bank(bank_schema(pol, MemoryBuildConfig(bank="fleet")), exist_ok=True)
    return [script("skillmemo-robot"), "--robot-id", "r1", "--ckpt", ckpt, "--bank", "fleet", "--env-arg", "max_steps=16",
            "--mode", "peer", "--connect", memd.endpoint, "--deadline-s", "2", *flags]


def _summary_of(log: Path) -> str:
    """The summary line the robot must print for the episodes in its log."""
    eps = [json.loads(line) for line in log.read_text().splitlines()]
    status = Counter()
    for e in eps:
        status.update(e["status"])
    got = ", ".join(f"{n} {s}" for s, n in sorted(status.items(), key=lambda kv: (-kv[1], kv[0]))) or "none"
    return f"r1: {len(eps)} episodes ({sum(e['success'] for e in eps)} successful) in {log}; retrievals: {got}; writes: "


def test_sigterm_to_a_fleet_robot_prints_the_summary_of_a_normal_end(memd, tmp_path):
    """SIGTERM to the robot alone (as the study stops its fleet): the summary line a normal end
    prints (episodes, successes, retrievals by status, writes) for the episodes in its log, the
    resume line, status 143.  A normal end of the same robot prints the same line."""
    end_log = tmp_path / "end.jsonl"
    done = subprocess.run(_robot(memd, tmp_path, "--episodes", "1", "--log", end_log), capture_output=True, text=True,
                          timeout=GUARD_S)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stderr.strip().splitlines()[-1].startswith(_summary_of(end_log)), done.stderr[-3000:]

    log = tmp_path / "r.jsonl"
    run = Running(_robot(memd, tmp_path, "--episodes", "50", "--seed-offset", "3", "--log", log))
    try:
        run.wait_until(lambda: log.exists() and log.read_text().count("\n") >= 2, "two finished episodes")
        rc, err = run.stop(signal.SIGTERM, group=False)
    finally:
        run.kill()
    assert rc == 143, err[-3000:]
    assert "Traceback" not in err, err[-5000:]
    n = log.read_text().count("\n")  # the episodes it finished, read after it stopped
    want = _summary_of(log)
    assert sum(sum(json.loads(ln)["status"].values()) for ln in log.read_text().splitlines()) > 0  # retrievals were counted
    lines = err.strip().splitlines()
    assert lines[-2].startswith(want) and lines[-2].endswith(" undelivered"), err[-3000:]
    assert lines[-1].startswith(f"r1: terminated in episode {n + 1} of 50; {n} finished episodes kept in {log}"), lines[-1]
    assert f"--seed-offset {3 + n} --episodes {50 - n}" in lines[-1]


def test_a_robot_stopped_mid_episode_summarises_its_log_and_names_the_unfinished_retrievals(memd, tmp_path, monkeypatch):
    """SIGTERM inside an episode whose first chunk was planned (the env pauses there): the summary
    line counts the retrievals of the logged episodes only, so it agrees with the log, and the
    resume line says how many the unfinished episode had.  (Once a 1-in-10 flake: the summary
    counted the policy's running total, the unfinished episode's chunk included.)"""
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(Path(__file__).parent), os.environ.get("PYTHONPATH")])))
    log, marker = tmp_path / "r.jsonl", tmp_path / "paused"
    run = Running(_robot(memd, tmp_path, "--episodes", "5", "--log", log, "--env-factory", "paused_env:make",
                         "--env-arg", "pause_episode=2", "--env-arg", f"marker={json.dumps(str(marker))}"))
    try:
        run.wait_until(marker.exists, "the third episode's first step")
        rc, err = run.stop(signal.SIGTERM, group=False)
    finally:
        run.kill()
    assert rc == 143, err[-3000:]
    assert "Traceback" not in err, err[-5000:]
    assert log.read_text().count("\n") == 2  # the two episodes before the pause
    lines = err.strip().splitlines()
    assert lines[-2].startswith(_summary_of(log)), err[-3000:]
    assert lines[-1].startswith(f"r1: terminated in episode 3 of 5; 2 finished episodes kept in {log} "
                                f"(the unfinished one's 1 retrieval not); "), lines[-1]
