"""The UR5e env: an arm backend + the safety layer + the real-time servo loop + an observation
source, behind the env contract (``skillmemo.protocol.contracts.ManipulationEnv``).

The action and observation are the tabletop's (``sim_bridge/env.py``), so a policy trained in
simulation runs unchanged::

    action (5,) in [-1, 1]: dx, dy, dz (times max_dpos m), dyaw (times max_dyaw rad), grip (> 0 closes)
    obs (70,): TCP, gripper, object and receptacle slots from perception, goal features (observation.py)

Timeline of one episode at ``control_hz`` (10 Hz), with the servo loop at the arm's rate beside it::

    reset(seed):  stop the servo loop; sim arm: lay out the scene for seed; real arm: servo to
                  start_pose (capped speed) and check the controller is in normal mode;
                  wait for a perception frame newer than the reset; start the servo loop
    step(a) k:    target += a * (max_dpos, max_dyaw)   (pulled to within max_lead_m of the measured TCP)
                  servo.set_target(target, gripper)    the loop interpolates toward it, through the safety filter
                  sleep until t_k = t_1 + (k-1) / control_hz   (t_1: the first step's call)
                  obs from the loop's latest arm state + the newest perception frame
                  done when: success held success_hold_steps steps | the servo loop stopped the
                  arm (info["safety"]: protective_stop, emergency_stop, fault, command_timeout,
                  limit_check, exception: ...) | perception older than staleness_s (info["stale"]) | max_steps

A protective or emergency stop therefore ends the episode with ``info["safety"]``, never with an
exception in the loop.  A NaN/Inf action changes nothing (the target holds; ``info["rejected"]``).
``close()`` stops the loop and the arm and disconnects; SIGTERM raises ``SystemExit`` in the main
thread while an env is open (so ``finally: env.close()`` runs, as for Ctrl-C), and an ``atexit``
hook closes envs left open.

Example (the pybullet UR5e, with its scene published on a loopback Zenoh session)::

    skillmemo-robot --env-factory ur5e --env-arg 'arm_args={"servo_hz": 120}' --env-arg sim_perception=true \\
        --ckpt egts.pt --bank fleet --robot-id ur5e-1 --episodes 5 --log ur5e.jsonl
"""

from __future__ import annotations

import atexit
import logging
import signal
import threading
import time
import weakref
from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np

from skillmemo.protocol.arm import Arm, topdown_rotvec, yaw_tilt
from skillmemo.protocol.config import Config, config_error, opt, validate
from skillmemo.protocol.contracts import StepResult, load_factory

from .observation import (
    DEFAULT_IN_RECEPTACLES,
    DEFAULT_OBJECTS,
    DEFAULT_RECEPTACLES,
    DEFAULT_YAW_OBJECTS,
    PerceptionSubscriber,
    TabletopObservation,
)
from .safety import SafetyLimits
from .servo import ServoLoop

log = logging.getLogger(__name__)

ARM_GROUP = "skillmemo.arms"
ACTION_NAMES = ("dx", "dy", "dz", "dyaw", "grip")


@dataclass
class UR5eEnvConfig(Config):
    """Settings of :class:`UR5eEnv` (errors name ``UR5eEnvConfig.field=value``)."""

    arm: str = opt("pybullet", "arm backend: 'pybullet', 'ur-rtde', a 'module:factory' or an entry point of skillmemo.arms")
    arm_args: dict = opt({}, "keyword arguments of the arm factory (ur-rtde: host=...; pybullet: servo_hz=..., task=...)", kind="dict")
    task: str = opt("strawberry->bowl", "instruction: 'OBJ->RECEPTACLE' or 'put OBJ in/on RECEPTACLE'")
    control_hz: float = opt(10.0, "policy / env rate (Hz)", min=1.0, max=60.0)
    max_steps: int = opt(120, "control steps before an episode times out", min=1)
    max_dpos: float = opt(0.04, "TCP translation per step at |action|=1 (m)", gt=0.0, max=0.1)
    max_dyaw: float = opt(0.3, "yaw change per step at |action|=1 (rad)", gt=0.0, max=1.0)
    closed_opening: float = opt(0.0, "gripper opening commanded when grip > 0 (m)", min=0.0)
    success_hold_steps: int = opt(3, "steps the success predicate must hold to end the episode", min=1)
    scene: str = opt("tabletop", "perception scene name: frames arrive on skillmemo/v1/_perception/<scene>", kind="name")
    staleness_s: float = opt(0.5, "perception older than this stops the episode (s)", gt=0.0)
    perception_wait_s: float = opt(5.0, "how long reset waits for a fresh perception frame (s)", gt=0.0)
    sim_perception: bool = opt(False, "the arm publishes its own scene on Zenoh (pybullet backend only)")
    sim_perception_hz: float = opt(30.0, "rate of sim_perception frames (Hz)", gt=0.0, max=1000.0)
    hold_after_s: float = opt(0.25, "command watchdog: no fresh target for this long -> hold (s)", gt=0.0)
    stop_after_s: float = opt(1.0, "command watchdog: no fresh target for this long -> stop, episode over (s)", gt=0.0)
    start_pose: tuple = opt((0.45, 0.0, 0.25, 0.0), "real arm: x, y, z (m), yaw (rad) the TCP servos to at reset", of="float")
    start_tol_m: float = opt(0.005, "real arm: reset is done when the TCP is this close to start_pose (m)", gt=0.0)
    start_timeout_s: float = opt(30.0, "real arm: longest move to start_pose (s)", gt=0.0)
    rt_priority: int = opt(0, "servo thread SCHED_FIFO priority (1-99; 0 = normal scheduling; needs CAP_SYS_NICE)", min=0, max=99)
    speed_scale: float = opt(1.0, "multiplies every speed and acceleration cap (0.25 for a first run)", gt=0.0, max=1.0)
    safety: dict = opt({}, "SafetyLimits fields (workspace_lo, workspace_hi, z_floor, max_speed, ...)", kind="dict")
    objects: tuple = opt(DEFAULT_OBJECTS, "object slots of the observation, in order", of="name")
    receptacles: tuple = opt(DEFAULT_RECEPTACLES, "receptacle slots of the observation, in order", of="name")
    yaw_objects: tuple = opt(DEFAULT_YAW_OBJECTS, "objects whose long axis the grasp aligns with", of="name")
    in_receptacles: tuple = opt(DEFAULT_IN_RECEPTACLES, "receptacles one puts things in (the others: on)", of="name")
    connect: tuple = opt((), "zenoh endpoints to connect to for perception (e.g. tcp/127.0.0.1:7447)", of="str")
    listen: tuple = opt((), "zenoh endpoints to listen on for perception", of="str")
    zenoh_mode: str = opt("peer", "zenoh mode of the perception session", choices=("peer", "client", "router"))

    def __post_init__(self):
        validate(self)
        if self.hold_after_s >= self.stop_after_s:
            raise config_error(self, "hold_after_s", f"must be < stop_after_s={self.stop_after_s}")
        if len(self.start_pose) != 4:
            raise config_error(self, "start_pose", "must be x,y,z,yaw")
        known = {f.name for f in fields(SafetyLimits)}
        bad = sorted(set(self.safety) - known)
        if bad:
            raise config_error(self, "safety", f"has unknown SafetyLimits fields {bad}; known: {sorted(known)}")
        if "speed_scale" in self.safety:
            raise config_error(self, "safety", "give speed_scale as UR5eEnvConfig.speed_scale")
        self.limits()  # validates the SafetyLimits now

    def limits(self) -> SafetyLimits:
        return SafetyLimits(**{**self.safety, "speed_scale": self.speed_scale})


_ARM_ALIASES = {"pybullet": "skillmemo.sim_bridge.arm:PybulletArm", "ur-rtde": "skillmemo.robot_bridge.ur_rtde:URRtdeArm"}
_OPEN: "weakref.WeakSet[UR5eEnv]" = weakref.WeakSet()


def _close_open_envs() -> None:
    for env in list(_OPEN):
        env.close()


atexit.register(_close_open_envs)


def _sigterm(signum, frame):
    raise SystemExit(128 + signum)


class UR5eEnv:
    """A UR5e (real or pybullet) as a ManipulationEnv; see the module docstring."""

    action_dim = 5
    action_names = ACTION_NAMES

    def __init__(self, config: UR5eEnvConfig | None = None, *, backend: Arm | None = None, session=None, **overrides: Any):
        """``backend``: an arm instance to use instead of building ``config.arm``; ``session``: an open
        zenoh session for perception (not closed here); otherwise one is opened from
        ``connect``/``listen``."""
        if config is None:
            config = UR5eEnvConfig(**overrides)
        elif overrides:
            config = UR5eEnvConfig(**{**config.to_dict(), **overrides})
        self.config = cfg = config
        self.control_hz = float(cfg.control_hz)
        self.max_steps = int(cfg.max_steps)
        self._closed = False
        self._publisher = None
        self._session = None
        self._own_session = session is None
        self._prev_sigterm = None
        self.arm = backend if backend is not None else self._build_arm()
        try:
            self.obs_builder = TabletopObservation(cfg.objects, cfg.receptacles, cfg.yaw_objects, cfg.in_receptacles,
                                                   max_opening=self.arm.max_gripper_opening)
            self.obs_dim = self.obs_builder.obs_dim
            self.obs_names = self.obs_builder.obs_names
            self._task = self.obs_builder.task(cfg.task)
            self.limits = cfg.limits()
            self.servo = ServoLoop(self.arm, self.limits, hold_after_s=cfg.hold_after_s, stop_after_s=cfg.stop_after_s,
                                   interp_s=1.0 / self.control_hz, rt_priority=cfg.rt_priority)
            if session is None:
                from skillmemo.client.session import ZenohArgs

                session = ZenohArgs(mode=cfg.zenoh_mode, connect=list(cfg.connect), listen=list(cfg.listen)).open()
            self._session = session
            if cfg.sim_perception:
                pub = getattr(self.arm, "publish_perception", None)
                if pub is None:
                    raise config_error(cfg, "sim_perception", f"needs an arm that publishes its scene; {type(self.arm).__name__} does not")
                self._publisher = pub(session, cfg.scene, cfg.sim_perception_hz)
            self.perception = PerceptionSubscriber(session, cfg.scene)
        except BaseException:
            self.close()
            raise
        self._steps = 0
        self._hold = 0
        self._next_tick: float | None = None
        self.step_overruns = 0  # steps whose act() + step() took longer than the control period
        self.seed: int | None = None
        self.last_info: dict = {}
        _OPEN.add(self)
        if threading.current_thread() is threading.main_thread():
            self._prev_sigterm = signal.signal(signal.SIGTERM, _sigterm)

    def _build_arm(self) -> Arm:
        spec = _ARM_ALIASES.get(self.config.arm, self.config.arm)
        arm = load_factory(spec, what="arm", group=ARM_GROUP)(**self.config.arm_args)
        if not isinstance(arm, Arm):
            raise TypeError(f"arm {spec!r}: factory returned {type(arm).__name__}, which lacks the protocol.arm.Arm methods")
        return arm

    # ----------------------------------------------------------------- task
    @property
    def task(self) -> str:
        return self._task.text

    @property
    def task_tokens(self) -> np.ndarray:
        return self._task.tokens

    @property
    def task_spec(self):
        return self._task

    def set_task(self, task) -> None:
        """Change the instruction ('lemon->bowl', 'put lemon in bowl' or a tabletop Task); takes effect at reset."""
        self._task = self.obs_builder.task(task)

    # ----------------------------------------------------------------- episode
    def reset(self, seed: int | None = None, options: Mapping[str, Any] | None = None) -> np.ndarray:
        cfg = self.config
        self.servo.close()
        t_reset = time.time()
        if hasattr(self.arm, "reset"):  # a simulated arm lays out its scene
            if hasattr(self.arm, "set_task"):
                self.arm.set_task(self._task.short)
            self.arm.reset(seed, options)
        elif options:
            raise ValueError(f"UR5eEnv.reset options {sorted(options)}: a real arm's scene is laid out by hand")
        self.seed = None if seed is None else int(seed)
        st = self.arm.state()
        if st.safety.stopped:
            raise RuntimeError(f"UR5eEnv.reset: the controller reports {st.safety.reason} (bits {st.safety.bits:#x}); "
                               "clear it on the pendant first")
        self._check_inside(st.tcp_pose)
        self.servo.start()
        if not hasattr(self.arm, "reset"):
            self._move_to_start()
        frame = self.perception.wait_newer(t_reset, cfg.perception_wait_s)
        if frame is None:
            self.servo.close()
            raise RuntimeError(f"UR5eEnv.reset: no perception frame on {self.perception.key} within {cfg.perception_wait_s} s "
                               f"(received {self.perception.received} in all); is the perception publisher running and connected?")
        st = self.servo.latest_state()
        self._target = st.tcp_pose[:3].copy()
        self._yaw = yaw_tilt(st.tcp_pose[3:])[0]
        self._closed_cmd = False
        self._steps = 0
        self._hold = 0
        self._next_tick = None
        self.last_info = {}
        return self.obs_builder.build(st, frame, self._task)

    def _check_inside(self, pose) -> None:
        """Refuse to start from a TCP outside the safety limits: the filter would have to jump."""
        lim, tol = self.limits, 1e-3
        yaw, tilt = yaw_tilt(pose[3:])
        if (pose[:3] < lim.lo - tol).any() or (pose[:3] > lim.hi + tol).any() or tilt > lim.max_tilt or abs(yaw) > lim.yaw_limit:
            raise RuntimeError(f"UR5eEnv.reset: the TCP {np.round(pose, 4).tolist()} (tilt {tilt:.3f} rad) is outside the "
                               f"safety limits (box {lim.lo.tolist()}..{lim.hi.tolist()}, max_tilt {lim.max_tilt}); "
                               "jog it into the workspace first")

    def _move_to_start(self) -> None:
        cfg = self.config
        x, y, z, yaw = cfg.start_pose
        goal = np.r_[x, y, z, topdown_rotvec(yaw)]
        t_end = time.monotonic() + cfg.start_timeout_s
        while True:
            self.servo.set_target(goal, self.arm.max_gripper_opening)
            st = self.servo.latest_state()
            if self.servo.fault:
                raise RuntimeError(f"UR5eEnv.reset: moving to start_pose stopped: {self.servo.fault}")
            if st is not None and np.linalg.norm(st.tcp_pose[:3] - goal[:3]) < cfg.start_tol_m:
                return
            if time.monotonic() > t_end:
                self.servo.close()
                raise RuntimeError(f"UR5eEnv.reset: TCP not within {cfg.start_tol_m} m of start_pose after {cfg.start_timeout_s} s")
            time.sleep(0.02)

    def step(self, action: np.ndarray) -> StepResult:
        cfg = self.config
        if self._next_tick is None and self._steps == 0 and not self.servo.running and not self.servo.fault:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},) = {ACTION_NAMES}, got {np.shape(action)}")
        info: dict[str, Any] = {"step": self._steps + 1, "safety": None, "stale": None, "rejected": False}
        st = self.servo.latest_state()
        if np.isfinite(a).all():
            a = np.clip(a, -1.0, 1.0)
            tgt = self._target + a[:3] * cfg.max_dpos
            d = tgt - st.tcp_pose[:3]  # no wind-up: the target stays near where the arm is
            n = float(np.linalg.norm(d))
            lead = self.limits.max_lead_m
            self._target = st.tcp_pose[:3] + (d * (lead / n) if n > lead else d)
            self._target = np.clip(self._target, self.limits.lo, self.limits.hi)
            self._yaw = float(np.clip(self._yaw + a[3] * cfg.max_dyaw, -self.limits.yaw_limit, self.limits.yaw_limit))
            self._closed_cmd = bool(a[4] > 0.0)
        else:
            info["rejected"] = True  # hold: the previous target stays
        opening = cfg.closed_opening if self._closed_cmd else self.arm.max_gripper_opening
        self.servo.set_target(np.r_[self._target, topdown_rotvec(self._yaw)], opening)

        now = time.monotonic()
        period = 1.0 / self.control_hz
        if self._next_tick is None:
            self._next_tick = now + period
        else:
            self._next_tick += period
            if now > self._next_tick:
                self.step_overruns += 1
                self._next_tick = now + period  # late: restart the schedule from now
        time.sleep(max(0.0, self._next_tick - time.monotonic()))

        self._steps += 1
        st = self.servo.latest_state()
        frame, age = self.perception.latest()
        obs = self.obs_builder.build(st, frame, self._task)
        success = bool(frame is not None and frame.success)
        self._hold = self._hold + 1 if success else 0
        if self.servo.fault:
            info["safety"] = self.servo.fault
        if age > cfg.staleness_s:
            info["stale"] = float(age)
            self.servo.close()  # stale poses: stop the arm
        done = bool(info["safety"] or info["stale"] is not None or self._hold >= cfg.success_hold_steps
                    or self._steps >= self.max_steps)
        if done:
            self.servo.close()
            info["servo"] = self.servo_report()
        info["filter"] = dict(self.servo.filter.counts)
        self.last_info = info
        return StepResult(obs=obs, done=done, success=success, info=info)

    def servo_report(self) -> dict:
        """The servo loop's figures for the last episode (rate, jitter, overruns, limits)."""
        st = self.servo.stats
        p50, p99 = st.jitter_ms(self.servo.dt)
        return {"cycles": st.cycles, "rate_hz": st.rate_hz, "nominal_hz": 1.0 / self.servo.dt, "jitter_ms_p50": p50,
                "jitter_ms_p99": p99, "overruns": st.overruns, "holds": st.holds, "outside_limits": st.outside_limits,
                "sent": st.sent, "fault": self.servo.fault, "step_overruns": self.step_overruns,
                "realtime": self.servo.rt_active}

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if getattr(self, "servo", None) is not None:
                self.servo.close()
        finally:
            try:
                if getattr(self, "perception", None) is not None:
                    self.perception.close()
                if self._publisher is not None:
                    self._publisher.close()
                if self._own_session and self._session is not None:
                    self._session.close()
            finally:
                self.arm.close()
                if self._prev_sigterm is not None and threading.current_thread() is threading.main_thread():
                    signal.signal(signal.SIGTERM, self._prev_sigterm)
                    self._prev_sigterm = None
                _OPEN.discard(self)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def make_env(**kwargs: Any) -> UR5eEnv:
    """``--env-factory ur5e`` (entry point of skillmemo.envs): ``UR5eEnv(**kwargs)`` with UR5eEnvConfig fields."""
    return UR5eEnv(**kwargs)
