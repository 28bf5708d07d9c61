"""Repeated SIGTERMs and SIGINTs, 0-10 ms apart, at a UR5eEnv on the real ur-rtde and the UR
controller emulator: the arm is stopped every time (the controller's last commands are
servoStop then stopScript, and no servoL follows the first stop), and the process exits with
the first signal's status (143 for SIGTERM; SIGINT as Python's own KeyboardInterrupt)."""

from __future__ import annotations

import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

pytest.importorskip("rtde_control")

from test_ur_emulator import start_emulator  # noqa: E402

CHILD = textwrap.dedent("""
    import sys
    import numpy as np
    sys.path[:0] = [sys.argv[1]]
    from test_env_ur_double import Perception
    from skillmemo.protocol.rollout import run_episode
    from skillmemo.robot_bridge.env import UR5eEnv
    perception = Perception()
    class Still:
        def reset(self, task, tokens): pass
        def act(self, obs):
            print("stepping", flush=True)
            return np.zeros(5, np.float32)
    env = UR5eEnv(arm="ur-rtde", arm_args={"host": sys.argv[2], "gripper": False, "data_timeout_s": 0.5}, connect=(perception.endpoint,),
                  max_steps=100000, hold_after_s=5.0, stop_after_s=30.0, staleness_s=30.0, perception_wait_s=60.0,
                  start_timeout_s=60.0)
    try:
        run_episode(env, Still(), 0)
    finally:
        env.close()
        print(f"closed={env.arm.closed} report={env.arm.close_report} servo_running={env.servo.running}", flush=True)
""")


@pytest.fixture(scope="module")
def emu():
    e = start_emulator()
    yield e
    e.close()


@pytest.mark.timeout(300)
@pytest.mark.parametrize("n", [1, 2, 5])
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_repeated_signals_always_stop_the_arm(emu, sig, n):
    rng = random.Random(f"{sig}-{n}")
    start = len(emu.sent)
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(Path(__file__).parent), emu.host],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.monotonic() + 240
        while proc.stdout.readline().strip() != "stepping":
            assert proc.poll() is None and time.monotonic() < t_end, proc.stderr.read()[-3000:]
        gaps = [rng.uniform(0.0, 0.010) for _ in range(n)]
        for gap in gaps:  # 0-10 ms apart
            proc.send_signal(sig)
            time.sleep(gap)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    expected = 128 + signal.SIGTERM if sig == signal.SIGTERM else -signal.SIGINT
    assert proc.returncode == expected, err[-3000:]
    closed = [ln for ln in out.splitlines() if ln.startswith("closed=")]
    assert closed and closed[-1].startswith("closed=True") and "servo_running=False" in closed[-1], out[-2000:]
    sent = emu.sent[start:]
    moves = [c for c in sent if c != "kickWatchdog"]
    assert moves[-2:] == ["servoStop", "stopScript"], moves[-8:]
    first_stop = moves.index("servoStop")
    assert "servoL" not in moves[first_stop:], moves[first_stop:]
    assert "abandoned': []" in closed[-1]
