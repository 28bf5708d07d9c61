"""SIGINT, SIGTERM and an exception in the policy all end in a stop and a clean disconnect."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("airo_models")

from skillmemo.protocol.rollout import run_episode

CHILD = textwrap.dedent("""
    import sys, numpy as np
    from skillmemo.memory_server.process import free_port
    from skillmemo.protocol.rollout import run_episode
    from skillmemo.robot_bridge.env import UR5eEnv
    class Still:
        def reset(self, task, tokens): pass
        def act(self, obs):
            print("stepping", flush=True)
            return np.zeros(5, np.float32)
    env = UR5eEnv(arm="pybullet", arm_args={"servo_hz": 120.0}, sim_perception=True,
                  listen=(f"tcp/127.0.0.1:{free_port()}",), max_steps=100000, hold_after_s=5.0, stop_after_s=30.0,
                  staleness_s=30.0, perception_wait_s=60.0)
    try:
        run_episode(env, Still(), 0)
    finally:
        env.close()
        print(f"closed={env.arm.closed} stops={env.arm.stop_calls} servo_running={env.servo.running}", flush=True)
""")


@pytest.mark.timeout(300)
@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 128 + signal.SIGTERM), (signal.SIGINT, -signal.SIGINT)])  # an unhandled KeyboardInterrupt exits by SIGINT
def test_signal_ends_in_stop_and_disconnect(sig, code):
    proc = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.monotonic() + 240
        while proc.stdout.readline().strip() != "stepping":
            assert proc.poll() is None and time.monotonic() < t_end, proc.stderr.read()
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err
    last = [ln for ln in out.splitlines() if ln.startswith("closed=")]
    assert last and last[-1].startswith("closed=True") and "servo_running=False" in last[-1]
    assert int(last[-1].split("stops=")[1].split()[0]) >= 1


def test_exception_in_the_policy_ends_in_stop_and_disconnect(rig):
    class Boom:
        def reset(self, task, tokens):
            self.k = 0

        def act(self, obs):
            self.k += 1
            if self.k == 4:
                raise RuntimeError("policy bug")
            return np.zeros(5, np.float32)

    env = rig.env(max_steps=50)
    stops = rig.arm.stop_calls
    with pytest.raises(RuntimeError, match="policy bug"):
        try:
            run_episode(env, Boom(), 0)
        finally:
            env.close()
    assert rig.arm.closed and rig.arm.stop_calls > stops and not env.servo.running
