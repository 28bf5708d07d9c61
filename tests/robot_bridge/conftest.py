"""Fixtures of the robot tests: the pybullet UR5e with its scene published on a real Zenoh
session on loopback, and a UR5eEnv reading it from a second session."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from skillmemo.memory_server.process import free_port
from skillmemo.client.session import ZenohArgs

sys.path.insert(0, str(Path(__file__).parent))  # test_gripper imports test_ur_rtde's test doubles

# Generous timing for tests that hold at any load: the command watchdog and the staleness limit
# trip only where a test means them to (a frozen policy, a paused publisher).
CALM = dict(hold_after_s=2.0, stop_after_s=20.0, staleness_s=10.0, perception_wait_s=30.0)


class Rig:
    """A PybulletArm, its ScenePublisher on session A (listening), and env factories on session B."""

    def __init__(self, publish_hz: float = 30.0, **arm_kw):
        from skillmemo.sim_bridge.arm import PybulletArm

        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.session = ZenohArgs(mode="peer", listen=[self.endpoint]).open()
        self.arm = PybulletArm(servo_hz=120.0, **arm_kw)
        self.publisher = self.arm.publish_perception(self.session, "tabletop", publish_hz)
        self.envs = []

    def env(self, **kw):
        from skillmemo.robot_bridge.env import UR5eEnv

        env = UR5eEnv(backend=self.arm, connect=(self.endpoint,), **{**CALM, **kw})
        self.envs.append(env)
        return env

    def close(self):
        self.publisher.close()
        for env in self.envs:
            env.close()
        self.arm.close()
        self.session.close()


@pytest.fixture
def rig():
    pytest.importorskip("pybullet")
    pytest.importorskip("airo_models")
    r = Rig()
    try:
        yield r
    finally:
        r.close()
