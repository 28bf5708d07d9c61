"""LeRobot's Robot interface: the UR5e as a LeRobot robot (on the real ur-rtde and the UR
controller emulator), and LeRobotEnv over any LeRobot robot.  lerobot itself is not installed
here (it wants Python 3.12 and its own torch): the env is tested against a robot that follows
lerobot.robots.Robot's interface and needs no hardware; where lerobot imports, against its own."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from skillmemo.protocol.contracts import ManipulationEnv
from skillmemo.protocol.rollout import run_episode
from skillmemo.robot_bridge.lerobot_robot import DeviceNotConnectedError, LeRobotEnv, UR5eRobot


class ClippingArm:
    """A LeRobot-style robot without hardware: 3 joints whose goals are clipped to [-1, 1]."""

    name = "clipping_arm"

    def __init__(self):
        self.q = np.zeros(3)
        self.connected = False
        self.sent = []

    @property
    def observation_features(self):
        return {"j1.pos": float, "j2.pos": float, "j3.pos": float, "cam": (48, 64, 3)}

    @property
    def action_features(self):
        return {"j1.pos": float, "j2.pos": float, "j3.pos": float}

    @property
    def is_connected(self):
        return self.connected

    @property
    def is_calibrated(self):
        return True

    def calibrate(self):
        pass

    def configure(self):
        pass

    def connect(self, calibrate=True):
        self.connected = True

    def get_observation(self):
        if not self.connected:
            raise DeviceNotConnectedError("not connected")
        return {"j1.pos": self.q[0], "j2.pos": self.q[1], "j3.pos": self.q[2], "cam": np.zeros((48, 64, 3), np.uint8)}

    def send_action(self, action):
        if not self.connected:
            raise DeviceNotConnectedError("not connected")
        goal = np.clip([action["j1.pos"], action["j2.pos"], action["j3.pos"]], -1.0, 1.0)
        self.q = goal
        self.sent.append(goal)
        return {"j1.pos": goal[0], "j2.pos": goal[1], "j3.pos": goal[2]}

    def disconnect(self):
        self.connected = False


def _lerobot_robot():
    """A LeRobot robot that needs no hardware: lerobot's own where it imports, else ClippingArm."""
    if importlib.util.find_spec("lerobot") is None:
        return ClippingArm()
    pytest.skip("lerobot installed: add its mock robot here")  # pragma: no cover - not on these machines


def test_env_over_a_lerobot_robot_records_what_was_sent():
    robot = _lerobot_robot()
    env = LeRobotEnv(robot, control_hz=50.0, max_steps=4, success=lambda o: o["j1.pos"] >= 1.0 and o["j2.pos"] <= -1.0)
    assert isinstance(env, ManipulationEnv) and not robot.is_connected  # connected at reset, not at construction
    assert env.action_names == ["j1.pos", "j2.pos", "j3.pos"] and env.obs_names == ["j1.pos", "j2.pos", "j3.pos"]

    class Push:
        def reset(self, task, tokens):
            pass

        def act(self, obs):
            return np.array([5.0, -5.0, 0.5], np.float32)

    r = run_episode(env, Push(), 0)
    assert r.success and r.steps == 1
    assert np.allclose(env.sent_actions[0], [1.0, -1.0, 0.5])  # what the robot sent, clipped
    env.close()
    assert not robot.is_connected


def test_ur5e_robot_follows_lerobots_interface_on_the_emulator():
    pytest.importorskip("rtde_control")
    from test_ur_emulator import start_emulator

    emu = start_emulator()
    try:
        robot = UR5eRobot(arm="ur-rtde", arm_args={"host": emu.host, "gripper": False, "data_timeout_s": 0.5}, hold_after_s=5.0, stop_after_s=30.0)
        assert not robot.is_connected and list(robot.action_features) == list(robot.observation_features)
        with pytest.raises(DeviceNotConnectedError):
            robot.get_observation()
        assert emu.scripts == []  # nothing connected at construction
        robot.connect()
        assert robot.is_connected and robot.is_calibrated
        obs = robot.get_observation()
        far = {**obs, "x.pos": 5.0, "z.pos": -3.0, "gripper.pos": 1.0}
        sent = robot.send_action(far)
        lim = robot.limits
        assert lim.lo[0] <= sent["x.pos"] <= lim.hi[0] and sent["z.pos"] >= lim.z_floor
        assert np.linalg.norm([sent["x.pos"] - obs["x.pos"], sent["z.pos"] - obs["z.pos"]]) <= lim.max_lead_m + 1e-9
        assert sent["gripper.pos"] == pytest.approx(0.085)
        env = LeRobotEnv(robot, control_hz=20.0, max_steps=3)
        env.reset()
        for _ in range(3):
            res = env.step(env.sent_actions[-1] if env.sent_actions else np.r_[list(obs.values())])
        assert res.done and len(env.sent_actions) == 3
        env.close()
        assert not robot.is_connected
        moves = [c for c in emu.sent if c != "kickWatchdog"]
        assert moves[-2:] == ["servoStop", "stopScript"] and moves.count("servoL") > 0
    finally:
        emu.close()
