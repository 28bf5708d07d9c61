"""The tabletop's pybullet UR5e behind the arm contract (:class:`skillmemo.protocol.arm.Arm`),
and its scene's object poses published as perception frames on Zenoh.

:class:`PybulletArm` owns a :class:`~.env.TabletopEnv` (the same arm, gripper, objects and
240 Hz physics) and servos it in TCP space the way ``servoL`` servos a UR5e: every
``servo(pose, dt)`` solves IK for the pose (seeded with the last solution) and advances physics
by ``dt`` (``dt * physics_hz`` substeps, joints driven by position control).  Time in the
simulation therefore advances only when the servo loop calls it, at the loop's pace.

Like a real controller it has its own safety configuration, independent of the client's:
:class:`ControllerLimits` (a z safety plane and a TCP speed limit).  A servo target that breaks
them puts the arm into a protective stop (safety bit 2): it holds, ignores servo targets, and
reports the stop in :meth:`PybulletArm.state` until :meth:`PybulletArm.unlock_protective_stop`.
:meth:`PybulletArm.trigger_protective_stop` does it on demand (as ur-rtde's
``triggerProtectiveStop``).  An emergency stop is simulated the same way.

:class:`ScenePublisher` is the perception a lab would run: a thread that publishes the scene's
object and receptacle poses (and the task's success predicate, which a simulator can judge) as
:class:`~skillmemo.protocol.arm.PerceptionFrame` on ``perception_key(scene)`` at ``rate_hz``.

Thread safety: pybullet is called under one lock (``arm.lock``) by the servo loop, the
publisher and ``reset``.

Example (runs as is, pybullet DIRECT)::

    import numpy as np
    from skillmemo.sim_bridge.arm import PybulletArm
    arm = PybulletArm(servo_hz=120.0)
    arm.reset(seed=3)
    s = arm.state()
    arm.servo(s.tcp_pose + np.array([0.0, 0.0, 0.002, 0, 0, 0]), 1 / 120)
    arm.close()
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from skillmemo.protocol.arm import (
    BIT_EMERGENCY_STOP,
    BIT_NORMAL,
    BIT_PROTECTIVE_STOP,
    ArmState,
    ObjectPose,
    PerceptionFrame,
    SafetyStatus,
    encode_frame,
    perception_key,
    quat_to_rotvec,
    rotvec_to_quat,
)
from skillmemo.protocol.config import Config, opt, validate

from . import robot as R
from .env import TabletopEnv

log = logging.getLogger(__name__)


@dataclass
class ControllerLimits(Config):
    """The simulated controller's own safety limits (a UR's safety configuration, set on the pendant)."""

    z_plane: float = opt(-0.005, "TCP z safety plane (m, base frame): a target below it is a protective stop")
    max_tcp_speed: float = opt(1.0, "TCP speed limit (m/s): a target that needs more is a protective stop", gt=0.0)

    def __post_init__(self):
        validate(self)


class PybulletArm:
    """The tabletop's UR5e servoed in TCP space; see the module docstring."""

    max_gripper_opening = R.MAX_OPENING

    def __init__(self, servo_hz: float = 120.0, limits: ControllerLimits | None = None, **tabletop: Any):
        """``servo_hz`` must divide the physics rate (240 Hz by default); ``tabletop`` are
        :class:`~.env.TabletopConfig` fields (task, distractors, physics_hz ...)."""
        self.env = TabletopEnv(**tabletop)
        ratio = self.env.config.physics_hz / float(servo_hz)
        if servo_hz <= 0 or abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(f"PybulletArm servo_hz={servo_hz!r} must divide physics_hz={self.env.config.physics_hz}")
        self.control_hz = float(servo_hz)
        self.substeps = int(round(ratio))
        self.limits = limits or ControllerLimits()
        self.lock = threading.RLock()
        self._bits = 1 << BIT_NORMAL
        self._opening_cmd = R.MAX_OPENING
        self._force = 0.5
        self._last_pos: np.ndarray | None = None
        self.servo_calls = 0
        self.stop_calls = 0
        self.kicks = 0
        self.closed = False
        self.stop_reason = ""

    # --------------------------------------------------------------------- scene
    def reset(self, seed: int | None = None, options: Mapping[str, Any] | None = None) -> None:
        """Lay out the tabletop's scene for ``seed`` (and clear a stop, as an operator would)."""
        with self.lock:
            self.env.reset(seed, options)
            self._bits = 1 << BIT_NORMAL
            self.stop_reason = ""
            self._opening_cmd = R.MAX_OPENING
            self._last_pos = None

    def set_task(self, task) -> None:
        self.env.set_task(task)

    # --------------------------------------------------------------------- the arm contract
    def state(self) -> ArmState:
        with self.lock:
            env, p = self.env, self.env._pb
            q = [s[0] for s in p.getJointStates(env.robot, env._arm, physicsClientId=env.client)]
            ls = p.getLinkState(env.robot, env._tcp, computeForwardKinematics=True, physicsClientId=env.client)
            pose = np.concatenate([np.asarray(ls[4]), quat_to_rotvec(ls[5])])
            return ArmState(t=time.monotonic(), q=np.asarray(q), tcp_pose=pose,
                            gripper_opening=env.gripper_opening(), safety=SafetyStatus(self._bits))

    def servo(self, pose: np.ndarray, dt: float) -> None:
        pose = np.asarray(pose, dtype=np.float64).reshape(-1)
        if pose.shape != (6,) or not np.isfinite(pose).all():
            raise ValueError(f"PybulletArm.servo pose must be 6 finite numbers, got {pose.tolist()}")
        with self.lock:
            self.servo_calls += 1
            env = self.env
            if self._bits != 1 << BIT_NORMAL:  # stopped: hold, ignore targets
                env._drive(env._q_cmd, env._q_cmd, self.substeps)
                return
            lim = self.limits
            if pose[2] < lim.z_plane:
                self._protective_stop(f"target z={pose[2]:.4f} below the controller's plane {lim.z_plane}")
                return
            if self._last_pos is not None and dt > 0:
                speed = float(np.linalg.norm(pose[:3] - self._last_pos)) / dt
                if speed > lim.max_tcp_speed:
                    self._protective_stop(f"target needs {speed:.2f} m/s > the controller's {lim.max_tcp_speed}")
                    return
            self._last_pos = pose[:3].copy()
            p, c = env._pb, env.client
            bpos, born = p.getBasePositionAndOrientation(env.robot, physicsClientId=c)
            ipos, iorn = p.invertTransform(bpos, born)
            lpos, lorn = p.multiplyTransforms(ipos, iorn, list(pose[:3]), list(rotvec_to_quat(pose[3:])))
            q = list(p.calculateInverseKinematics(
                env.robot, env._tcp, lpos, lorn, currentPositions=list(env._q_cmd),
                maxNumIterations=env.config.ik_iterations, residualThreshold=1e-5, physicsClientId=c))
            env._closed = self._opening_cmd < R.MAX_OPENING / 2
            env._drive(env._q_cmd, q, self.substeps)
            env._q_cmd = q

    def gripper(self, opening: float, force: float = 0.5) -> None:
        """The sim's gripper is open or closed (force-limited): ``opening`` below half the
        maximum closes it."""
        with self.lock:
            self._opening_cmd = float(np.clip(opening, 0.0, R.MAX_OPENING))
            self._force = float(np.clip(force, 0.0, 1.0))

    def stop(self) -> None:
        with self.lock:
            self.stop_calls += 1
            env = self.env
            q_now = [s[0] for s in env._pb.getJointStates(env.robot, env._movable, physicsClientId=env.client)]
            env._q_cmd = q_now  # hold where the arm is
            self._last_pos = None

    def kick_watchdog(self) -> None:
        self.kicks += 1

    def close(self) -> None:
        with self.lock:
            if self.closed:
                return
            self.closed = True
            self.env.close()

    # --------------------------------------------------------------------- simulated safety
    def _protective_stop(self, why: str) -> None:
        log.warning("simulated controller: protective stop: %s", why)
        self._bits = 1 << BIT_PROTECTIVE_STOP
        self.stop_reason = why
        self._last_pos = None

    def trigger_protective_stop(self, why: str = "triggered") -> None:
        with self.lock:
            self._protective_stop(why)

    def trigger_emergency_stop(self) -> None:
        with self.lock:
            self._bits = 1 << BIT_EMERGENCY_STOP
            self.stop_reason = "emergency stop"

    def unlock_protective_stop(self) -> None:
        with self.lock:
            self._bits = 1 << BIT_NORMAL
            self.stop_reason = ""

    # --------------------------------------------------------------------- perception
    def publish_perception(self, session, scene: str = "tabletop", rate_hz: float = 30.0) -> "ScenePublisher":
        """Start publishing this arm's scene on ``session`` (a :class:`ScenePublisher`; close it when done)."""
        return ScenePublisher(self, session, scene, rate_hz)

    def perception_frame(self, seq: int) -> PerceptionFrame:
        """The scene's poses now, as perception would report them."""
        with self.lock:
            env = self.env
            if env.layout is None:
                return PerceptionFrame(seq=seq, stamp=time.time())
            objs = []
            for name in env.layout.objects:
                pos, q = env.object_pose(name)
                objs.append(ObjectPose(name, [float(v) for v in pos], [float(v) for v in q]))
            recs = [ObjectPose(n, [float(x), float(y), 0.0], [0.0, 0.0, 0.0, 1.0]) for n, (x, y) in env.layout.receptacles.items()]
            ok = bool(env.placement().success)
            return PerceptionFrame(seq=seq, stamp=time.time(), objects=objs, receptacles=recs, success=ok)


class ScenePublisher:
    """Publishes ``arm``'s scene on ``perception_key(scene)`` at ``rate_hz`` from a thread.

    ``session`` is an open zenoh.Session (not closed here).  ``pause()`` / ``resume()`` stop and
    restart publishing (a perception dropout, for tests).
    """

    def __init__(self, arm: PybulletArm, session, scene: str = "tabletop", rate_hz: float = 30.0):
        if not rate_hz > 0:
            raise ValueError(f"ScenePublisher rate_hz={rate_hz!r} must be > 0")
        self.arm, self.rate_hz = arm, float(rate_hz)
        self.key = perception_key(scene)
        self._pub = session.declare_publisher(self.key)
        self._stop = threading.Event()
        self._paused = threading.Event()
        self.published = 0
        self._thread = threading.Thread(target=self._run, name="scene-publisher", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            if not self._paused.is_set() and not self.arm.closed:
                self._pub.put(encode_frame(self.arm.perception_frame(self.published)))
                self.published += 1
            nxt += period
            self._stop.wait(max(0.0, nxt - time.monotonic()))

    def pause(self) -> None:
        self._paused.set()

    def resume(self) -> None:
        self._paused.clear()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._pub.undeclare()
