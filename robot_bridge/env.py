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

A protective or emergency stop, a stopped program, a silent controller or a servo loop that
ended without saying why therefore ends the episode with ``info["safety"]``, never with an
exception in the loop; ``info["end"]`` says why each episode ended ("success", "safety",
"stale", "max_steps") and ``info["servo"]`` carries the loop's figures (rate, jitter p99,
overruns, commands sent, refused, clipped).  A reset that cannot start an episode raises
:class:`~.faults.EnvFault` naming why (a stop still set, the control script not running, the TCP
outside the limits, no perception frame).  A NaN/Inf action changes nothing (the target holds;
``info["rejected"]``).

``close()`` stops the loop and the arm and disconnects, with signals held off until it is done
(:mod:`.signals`).  While an env is open in the main thread, SIGINT and SIGTERM go to the
process's one :class:`~.signals.StopOnce` (``skillmemo-robot``'s, or one the first env installs:
SIGTERM then raises ``SystemExit(143)`` once, so ``finally: env.close()`` runs as for Ctrl-C);
an ``atexit`` hook closes envs left open.  Unknown ``UR5eEnvConfig`` fields and ``arm_args``
keys are a ValueError naming the known ones.

Example (the pybullet UR5e, with its scene published on a loopback Zenoh session; the checkpoint
and bank of ``skillmemo-study --out runs/smoke``, memd started on its data: docs/robot_guide.md)::

    skillmemo-robot --env-factory ur5e --env-arg sim_perception=true --async-planning \\
        --ckpt runs/smoke/ckpt/comp1/egts-s0.pt --bank comp1-s0 --robot-id ur5e-1 --episodes 5 --log ur5e.jsonl
"""

from __future__ import annotations

import atexit
import inspect
import logging
import time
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
from . import signals as _signals
from .faults import ArmFault, EnvFault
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
_OPEN: "set[UR5eEnv]" = set()  # strong references: an env dropped without close() is still closed at exit


def _close_open_envs() -> None:
    for env in list(_OPEN):
        env.close()


atexit.register(_close_open_envs)


def _config(config, overrides: dict) -> "UR5eEnvConfig":
    if config is None:
        return UR5eEnvConfig.from_dict(overrides) if set(overrides) - _FIELDS else UR5eEnvConfig(**overrides)
    return UR5eEnvConfig.from_dict({**config.to_dict(), **overrides}) if overrides else config


class UR5eEnv:
    """A UR5e (real or pybullet) as a ManipulationEnv; see the module docstring."""

    action_dim = 5
    action_names = ACTION_NAMES

    def __init__(self, config: UR5eEnvConfig | None = None, *, backend: Arm | None = None, session=None, **overrides: Any):
        """``backend``: an arm instance to use instead of building ``config.arm``; ``session``: an open
        zenoh session for perception (not closed here); otherwise one is opened from
        ``connect``/``listen``."""
        self.config = cfg = _config(config, overrides)
        self.control_hz = float(cfg.control_hz)
        self.max_steps = int(cfg.max_steps)
        self._closed = False
        self._publisher = None
        self._session = None
        self._own_session = session is None
        self._stop = _signals.acquire_for_env()  # SIGINT/SIGTERM: the process's one handler (module docstring)
        self.arm = None
        try:
            self.arm = backend if backend is not None else self._build_arm()
        except BaseException:
            _signals.release_for_env()
            self._closed = True
            raise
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

    def _build_arm(self) -> Arm:
        spec = _ARM_ALIASES.get(self.config.arm, self.config.arm)
        factory = load_factory(spec, what="arm", group=ARM_GROUP)
        try:
            inspect.signature(factory).bind(**self.config.arm_args)
        except TypeError as e:
            try:
                known = [n for n, p in inspect.signature(factory).parameters.items()
                         if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and n not in ("interfaces", "gripper_driver")]
            except (TypeError, ValueError):
                known = []
            raise ValueError(f"UR5eEnvConfig.arm_args={self.config.arm_args!r}: {e} for arm {self.config.arm!r}"
                             + (f"; it takes {known}" if known else "")) from None
        except ValueError:  # a callable without an inspectable signature: let the call say
            pass
        arm = factory(**self.config.arm_args)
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
        try:
            st = self.arm.state()
        except ArmFault as f:
            raise EnvFault(f.reason, f"UR5eEnv.reset: {f.detail or f.reason}") from None
        if st.safety.stopped:
            raise EnvFault(st.safety.reason, f"UR5eEnv.reset: the controller reports {st.safety.reason} "
                           f"(bits {st.safety.bits:#x}); clear it on the pendant first")
        self._check_inside(st.tcp_pose)
        try:
            self.servo.start()
        except ArmFault as f:
            raise EnvFault(f.reason, f"UR5eEnv.reset: {f.detail or f.reason}") from None
        if not hasattr(self.arm, "reset"):
            self._move_to_start()
        frame = self.perception.wait_newer(t_reset, cfg.perception_wait_s)
        if frame is None:
            self.servo.close()
            raise EnvFault("perception", f"UR5eEnv.reset: no perception frame on {self.perception.key} within "
                           f"{cfg.perception_wait_s} s (received {self.perception.received} in all); is the perception "
                           "publisher running and connected? (the pybullet arm publishes its own with sim_perception=true)")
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
            raise EnvFault("workspace", f"UR5eEnv.reset: the TCP {np.round(pose, 4).tolist()} (tilt {tilt:.3f} rad) is "
                           f"outside the safety limits (box {lim.lo.tolist()}..{lim.hi.tolist()}, max_tilt {lim.max_tilt}); "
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
                f = self.servo.fault
                raise EnvFault(f.split(":", 1)[0], f"UR5eEnv.reset: moving to start_pose stopped: {f}")
            if st is not None and np.linalg.norm(st.tcp_pose[:3] - goal[:3]) < cfg.start_tol_m:
                return
            if time.monotonic() > t_end:
                self.servo.close()
                raise EnvFault("start_pose", f"UR5eEnv.reset: TCP not within {cfg.start_tol_m} m of start_pose after "
                               f"{cfg.start_timeout_s} s")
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
        elif not self.servo.running:  # the loop thread ended without a fault: never expected, but never ignored
            info["safety"] = "servo_loop_ended: the servo thread is not running"
        if age > cfg.staleness_s:
            info["stale"] = float(age)
            self.servo.close()  # stale poses: stop the arm
        done = bool(info["safety"] or info["stale"] is not None or self._hold >= cfg.success_hold_steps
                    or self._steps >= self.max_steps)
        if done:
            self.servo.close()
            info["end"] = ("safety" if info["safety"] else "stale" if info["stale"] is not None
                           else "success" if self._hold >= cfg.success_hold_steps else "max_steps")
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
                "sent": st.sent, "refused": st.refused, "fault": self.servo.fault, "stop_taken": self.servo.stop_taken,
                "step_overruns": self.step_overruns, "realtime": self.servo.rt_active}

    def close(self) -> None:
        """Stop the servo loop and the arm, then disconnect; a signal meanwhile is held until the end."""
        if self._closed:
            return
        stop = self._stop
        if stop is not None:
            stop.hold()
        self._closed = True
        try:
            try:
                if getattr(self, "servo", None) is not None:
                    self.servo.close()
            finally:
                try:
                    self.arm.close()  # first: the arm's stop does not wait on perception or Zenoh
                finally:
                    try:
                        if getattr(self, "perception", None) is not None:
                            self.perception.close()
                        if self._publisher is not None:
                            self._publisher.close()
                        if self._own_session and self._session is not None:
                            self._session.close()
                    finally:
                        _OPEN.discard(self)
        finally:
            if stop is not None:
                _signals.release_for_env()
                stop.release(deliver=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_FIELDS = {f.name for f in fields(UR5eEnvConfig)}


def make_env(**kwargs: Any) -> UR5eEnv:
    """``--env-factory ur5e`` (entry point of skillmemo.envs): ``UR5eEnv(**kwargs)`` with UR5eEnvConfig fields."""
    return UR5eEnv(**kwargs)
