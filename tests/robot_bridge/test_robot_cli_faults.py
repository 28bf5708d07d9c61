"""skillmemo-robot on the real ur-rtde and the UR controller emulator: every fault ends the run
with the summary, one line naming it and its documented exit status (2 bad usage, 3 the arm
unreachable, 4 the arm faulted; 143 SIGTERM), never a traceback; the episode log says why each
episode ended."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import pytest

pytest.importorskip("rtde_control")
torch = pytest.importorskip("torch")

from test_env_ur_double import Perception  # noqa: E402
from test_ur_emulator import start_emulator  # noqa: E402

from skillmemo.robot_bridge.faults import EXIT_ARM_FAULT, EXIT_NO_SERVER, EXIT_USAGE  # noqa: E402


@pytest.fixture
def perception():
    p = Perception()
    yield p
    p.close()


@pytest.fixture
def emu():
    e = start_emulator()
    yield e
    e.close()


def _argv(memd, tmp_path, host, perception, *, episodes=1, max_steps=30, extra_env=()):
    from test_policy_memd import MODEL, _episodes, _ready

    from skillmemo.policy_client.checkpoint import save_checkpoint
    from skillmemo.policy_client.config import MemoryBuildConfig, ModelConfig
    from skillmemo.policy_client.memory import build_memory
    from skillmemo.policy_client.model import EGTSPolicy

    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig(**MODEL)).eval()
    ckpt = tmp_path / "egts.pt"
    save_checkpoint(ckpt, pol)
    client = memd.client(timeout=5.0)
    try:
        _ready(client)
        build_memory(pol, _episodes(), client, MemoryBuildConfig(bank="fleet", segment_len=8, robot_id="demo"))
    finally:
        client.close()
    env_args = ["arm=ur-rtde", json.dumps({"host": host, "gripper": False, "data_timeout_s": 0.5}, separators=(",", ":")).join(["arm_args=", ""]),
                f'connect=["{perception.endpoint}"]', f"max_steps={max_steps}", "hold_after_s=5.0", "stop_after_s=30.0",
                "staleness_s=30.0", "perception_wait_s=60.0", "start_timeout_s=60.0", *extra_env]
    return (["--ckpt", str(ckpt), "--bank", "fleet", "--robot-id", "ur5e-e", "--log", str(tmp_path / "ur5e.jsonl"),
             "--delta", "-1.0", "--deadline-s", "1.0", "--connect", memd.endpoint, "--env-factory", "ur5e",
             "--episodes", str(episodes), "--tasks", "strawberry->bowl"]
            + [x for a in env_args for x in ("--env-arg", a)])


def _main(argv, capsys):
    from skillmemo.study.fleet import main

    code = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return code, err


@pytest.mark.timeout(300)
def test_unknown_env_key_is_one_line_exit_2_with_the_summary(memd, tmp_path, perception, capsys):
    argv = _argv(memd, tmp_path, "127.0.0.1", perception, extra_env=("max_stepz=3",))
    code, err = _main(argv, capsys)
    assert code == EXIT_USAGE
    assert "ur5e-e: 0 episodes (0 successful)" in err and "unknown fields ['max_stepz']" in err


@pytest.mark.timeout(300)
def test_unknown_arm_key_is_one_line_exit_2(memd, tmp_path, perception, capsys):
    argv = _argv(memd, tmp_path, "127.0.0.1", perception)
    argv[argv.index("arm_args=" + json.dumps({"host": "127.0.0.1", "gripper": False, "data_timeout_s": 0.5},
                                            separators=(",", ":")))] = \
        'arm_args={"hots":"127.0.0.1"}'
    code, err = _main(argv, capsys)
    assert code == EXIT_USAGE and "'hots'" in err and "it takes" in err and "0 episodes" in err


@pytest.mark.timeout(300)
def test_unreachable_arm_is_exit_3(memd, tmp_path, perception, capsys):
    from test_ur_rtde import _free_loopback_host_with_port

    argv = _argv(memd, tmp_path, _free_loopback_host_with_port(30004), perception)
    code, err = _main(argv, capsys)
    assert code == EXIT_NO_SERVER and "no connection to the arm" in err and "refused the connection" in err


@pytest.mark.timeout(300)
def test_protective_stop_mid_run_then_reset_is_exit_4_with_the_summary(memd, tmp_path, perception, emu, capsys):
    argv = _argv(memd, tmp_path, emu.host, perception, episodes=3, max_steps=100000)

    def stop_mid_episode():
        emu.wait_for(lambda e: e.counts().get("servoL", 0) > 200, timeout=240)
        emu.protective_stop()

    t = threading.Thread(target=stop_mid_episode, daemon=True)
    t.start()
    code, err = _main(argv, capsys)
    t.join(30)
    assert code == EXIT_ARM_FAULT, err
    assert "ur5e-e: 1 episodes (0 successful)" in err and "arm fault: protective_stop" in err and "exit 4" in err
    (rec,) = [json.loads(ln) for ln in (tmp_path / "ur5e.jsonl").read_text().splitlines()]
    ended = rec["ended"]
    assert ended["why"] == "safety" and ended["safety"].split(":")[0] == "protective_stop"
    assert ended["sent"] > 0 and ended["refused"] == 0 and ended["rate_hz"] > 0 and "jitter_ms_p99" in ended
    moves = [c for c in emu.sent if c != "kickWatchdog"]
    assert "servoL" not in moves[moves.index("servoStop"):]


@pytest.mark.timeout(300)
def test_script_that_never_starts_is_exit_4(memd, tmp_path, perception):
    emu = start_emulator(script_starts=False)
    try:
        argv = _argv(memd, tmp_path, emu.host, perception)
        p = subprocess.run([sys.executable, "-m", "skillmemo.study.fleet", *argv], capture_output=True, text=True,
                           timeout=240)
        scripts, sent = len(emu.scripts), emu.sent
    finally:
        emu.close()
    assert p.returncode == EXIT_ARM_FAULT, p.stderr[-3000:]
    assert "Traceback" not in p.stderr and "script_not_started" in p.stderr and "0 episodes" in p.stderr
    assert scripts >= 1 and "servoL" not in sent  # uploaded, never run, and nothing was servoed


@pytest.mark.timeout(300)
def test_sigterm_mid_run_prints_the_summary_and_stops_the_arm(memd, tmp_path, perception, emu):
    argv = _argv(memd, tmp_path, emu.host, perception, episodes=2, max_steps=100000)
    proc = subprocess.Popen([sys.executable, "-m", "skillmemo.study.fleet", *argv], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert emu.wait_for(lambda e: e.counts().get("servoL", 0) > 100 or proc.poll() is not None, timeout=240)
        for _ in range(2):  # twice, 5 ms apart
            proc.send_signal(signal.SIGTERM)
            time.sleep(0.005)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
    assert "ur5e-e: 0 episodes (0 successful)" in err and "terminated in episode 1 of 2" in err
    moves = [c for c in emu.sent if c != "kickWatchdog"]
    assert moves[-2:] == ["servoStop", "stopScript"] and "servoL" not in moves[moves.index("servoStop"):]
