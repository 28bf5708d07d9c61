"""LeRobot's ``Robot`` interface both ways: the UR5e arm as a LeRobot robot, and an env over any
LeRobot robot, so a lab whose arm LeRobot already drives can run a SkillMemo policy on it.

LeRobot's ``lerobot.robots.Robot`` (0.3 and later) is duck-typed here, so neither class needs
lerobot installed (it wants Python 3.12 and its own torch); a lab that has it passes its robot
as it is.  The interface, as LeRobot documents it::

    connect(calibrate=True) / disconnect()   apart from construction; is_connected
    is_calibrated, calibrate(), configure()  (no-ops for a UR5e: the controller is calibrated)
    observation_features / action_features   {name: float | shape tuple}, readable unconnected
    get_observation() -> {name: value}
    send_action(action) -> the action actually sent (clipped by the robot's limits); recorded

:class:`UR5eRobot` is the UR5e (ur-rtde, or the pybullet arm) behind that interface, through the
same safety layer and servo loop as ``UR5eEnv``: ``connect`` builds the arm and starts the loop,
``send_action`` takes an absolute TCP target (``x, y, z`` in m, ``rx, ry, rz`` rotation vector,
``gripper`` opening in m), clips it as the safety filter will (box, z floor, per-step lead,
tilt and yaw), hands it to the loop and returns it; a fault of the loop (a stop, a stopped
program, a silent controller) is :class:`~.faults.ArmFault` at the next call.  Its
``record_sent_action`` is True (LeRobot's record loop then stores what was sent).

:class:`LeRobotEnv` is a ``ManipulationEnv`` over any such robot: the action vector is
``action_features``' float entries in order, the observation the float entries of
``get_observation()`` in ``observation_features``' order (array features such as camera
images are left out: a SkillMemo policy here is low-dimensional), at ``control_hz``; an episode
ends at ``max_steps`` or when ``success(obs_dict)`` holds.  Each step's ``info["sent_action"]``
is what ``send_action`` returned, and ``sent_actions`` keeps the episode's.

Example (the pybullet UR5e as a LeRobot robot, then an env over it)::

    robot = UR5eRobot(arm="pybullet", arm_args={"servo_hz": 120.0})
    env = LeRobotEnv(robot, control_hz=10.0, max_steps=50)
    obs = env.reset()
    res = env.step(obs[:7])          # hold where it is
    env.close()
"""

from __future__ import annotations

import time
from typing import Any, Callable, Mapping

import numpy as np

from skillmemo.protocol.arm import Arm
from skillmemo.protocol.contracts import StepResult, load_factory

from .faults import ArmFault
from .safety import SafetyLimits, limit_orientation
from .servo import ServoLoop

POSE_KEYS = ("x", "y", "z", "rx", "ry", "rz")
_ALIASES = {"pybullet": "skillmemo.sim_bridge.arm:PybulletArm", "ur-rtde": "skillmemo.robot_bridge.ur_rtde:URRtdeArm"}


class DeviceNotConnectedError(ConnectionError):
    """A call that needs a connected robot on one that is not (LeRobot's error of the same name)."""


class UR5eRobot:
    """A UR5e as a LeRobot ``Robot``; see the module docstring."""

    name = "skillmemo_ur5e"
    record_sent_action = True
    supports_position_hold = True

    def __init__(self, arm: str = "ur-rtde", arm_args: Mapping[str, Any] | None = None, *, id: str = "ur5e",
                 limits: SafetyLimits | None = None, hold_after_s: float = 0.25, stop_after_s: float = 1.0,
                 interp_s: float = 0.1, backend: Arm | None = None):
        self.id, self.robot_type = id, self.name
        self.arm_spec = _ALIASES.get(arm, arm)
        self.arm_args = dict(arm_args or {})
        self.limits = limits or SafetyLimits()
        self.hold_after_s, self.stop_after_s, self.interp_s = hold_after_s, stop_after_s, interp_s
        self._backend = backend
        self.arm: Arm | None = None
        self.servo: ServoLoop | None = None

    def __str__(self) -> str:
        return f"{self.id} {type(self).__name__}"

    # ------------------------------------------------------------------ LeRobot's interface
    @property
    def observation_features(self) -> dict:
        return {**{f"{k}.pos": float for k in POSE_KEYS}, "gripper.pos": float}

    @property
    def action_features(self) -> dict:
        return {**{f"{k}.pos": float for k in POSE_KEYS}, "gripper.pos": float}

    @property
    def is_connected(self) -> bool:
        """Connected to the arm (a fault of the loop is raised by the next get_observation / send_action)."""
        return self.arm is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to do: the controller's joints are calibrated at the factory."""

    def configure(self) -> None:
        """Nothing to do: limits and rates are given at construction."""

    def connect(self, calibrate: bool = True) -> None:
        if self.servo is not None and self.servo.running:
            return
        if self.arm is None:
            self.arm = self._backend if self._backend is not None else load_factory(self.arm_spec, what="arm")(**self.arm_args)
        self.servo = ServoLoop(self.arm, self.limits, hold_after_s=self.hold_after_s, stop_after_s=self.stop_after_s,
                               interp_s=self.interp_s)
        self.servo.start()

    def _loop(self) -> ServoLoop:
        if self.servo is None:
            raise DeviceNotConnectedError(f"{self} is not connected: call connect() first")
        if self.servo.fault:
            raise ArmFault(self.servo.fault.split(":", 1)[0], self.servo.fault)
        if not self.servo.running:
            raise DeviceNotConnectedError(f"{self}: the servo loop is not running")
        return self.servo

    def get_observation(self) -> dict[str, float]:
        st = self._loop().latest_state()
        out = {f"{k}.pos": float(v) for k, v in zip(POSE_KEYS, st.tcp_pose)}
        out["gripper.pos"] = float(st.gripper_opening)
        return out

    def send_action(self, action: Mapping[str, Any]) -> dict[str, float]:
        """Aim the TCP at ``action`` (absolute); returns the target actually given to the servo loop."""
        loop = self._loop()
        missing = [k for k in self.action_features if k not in action]
        if missing:
            raise ValueError(f"{self}.send_action: missing {missing} (action_features: {list(self.action_features)})")
        target = np.array([float(action[f"{k}.pos"]) for k in POSE_KEYS])
        prev = loop.filter.prev_pose
        if not np.isfinite(target).all():
            target = prev.copy()  # the filter would hold too
        lim = self.limits
        x = np.clip(target[:3], lim.lo, lim.hi)
        d = x - prev[:3]
        n = float(np.linalg.norm(d))
        x = prev[:3] + (d * (lim.max_lead_m / n) if n > lim.max_lead_m else d)
        rv, _ = limit_orientation(target[3:], lim)
        g = float(np.clip(float(action["gripper.pos"]), 0.0, self.arm.max_gripper_opening))
        loop.set_target(np.r_[x, rv], g)
        sent = {f"{k}.pos": float(v) for k, v in zip(POSE_KEYS, np.r_[x, rv])}
        sent["gripper.pos"] = g
        return sent

    def disconnect(self) -> None:
        """Stop the loop and the arm, then disconnect."""
        try:
            if self.servo is not None:
                self.servo.close()
        finally:
            self.servo = None
            if self.arm is not None:
                arm, self.arm = self.arm, None
                arm.close()

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()


class LeRobotEnv:
    """A ManipulationEnv over any LeRobot ``Robot``; see the module docstring."""

    def __init__(self, robot, *, task: str = "", task_tokens=(0, 0), control_hz: float = 10.0, max_steps: int = 100,
                 success: Callable[[dict], bool] | None = None, disconnect_on_close: bool = True):
        if not control_hz > 0 or max_steps < 1:
            raise ValueError(f"LeRobotEnv control_hz={control_hz!r} must be > 0 and max_steps={max_steps!r} >= 1")
        self.robot = robot
        self.control_hz, self.max_steps = float(control_hz), int(max_steps)
        self._task, self._tokens = str(task), np.asarray(task_tokens, dtype=np.int64)
        self.success_fn = success
        self.disconnect_on_close = disconnect_on_close
        self.action_names = [k for k, v in robot.action_features.items() if v is float]
        self.obs_names = [k for k, v in robot.observation_features.items() if v is float]
        if not self.action_names:
            raise ValueError(f"LeRobotEnv: {type(robot).__name__}.action_features has no float entries")
        self.action_dim, self.obs_dim = len(self.action_names), len(self.obs_names)
        self.sent_actions: list[np.ndarray] = []
        self._steps = 0
        self._next = None

    @property
    def task(self) -> str:
        return self._task

    @property
    def task_tokens(self) -> np.ndarray:
        return self._tokens

    def set_task(self, task: str, tokens=None) -> None:
        self._task = str(task)
        if tokens is not None:
            self._tokens = np.asarray(tokens, dtype=np.int64)

    def _obs(self) -> tuple[np.ndarray, dict]:
        o = self.robot.get_observation()
        return np.array([float(o[k]) for k in self.obs_names], dtype=np.float32), o

    def reset(self, seed: int | None = None, options: Mapping[str, Any] | None = None) -> np.ndarray:
        if options:
            raise ValueError(f"LeRobotEnv.reset options {sorted(options)}: a real robot's scene is laid out by hand")
        if not self.robot.is_connected:
            self.robot.connect()
        self._steps, self._next = 0, None
        self.sent_actions = []
        return self._obs()[0]

    def step(self, action) -> StepResult:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},) = {self.action_names}, got {np.shape(action)}")
        sent = self.robot.send_action({k: float(v) for k, v in zip(self.action_names, a)})
        sent_vec = np.array([float(sent.get(k, np.nan)) for k in self.action_names])
        self.sent_actions.append(sent_vec)
        now = time.monotonic()
        self._next = now + 1.0 / self.control_hz if self._next is None else max(self._next + 1.0 / self.control_hz, now)
        time.sleep(max(0.0, self._next - time.monotonic()))
        self._steps += 1
        obs, raw = self._obs()
        success = bool(self.success_fn(raw)) if self.success_fn is not None else False
        done = success or self._steps >= self.max_steps
        return StepResult(obs=obs, done=done, success=success,
                          info={"step": self._steps, "sent_action": sent_vec.tolist(),
                                "clipped": bool(not np.allclose(sent_vec, a, equal_nan=False))})

    def close(self) -> None:
        if self.disconnect_on_close and self.robot.is_connected:
            self.robot.disconnect()
