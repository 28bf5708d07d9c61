"""The real-time servo loop: an arm servoed in its own thread at its rate, interpolating toward
the policy's targets through the safety layer (after diffusion_policy's RTDEInterpolationController).

The policy side (the env, at 10 Hz) calls :meth:`ServoLoop.set_target` with a TCP pose and a
gripper opening; the loop thread runs at ``arm.control_hz`` (125 Hz for a UR5e, 120 Hz for the
pybullet arm, whose physics runs at 240 Hz)::

    every cycle k (deadline t0 + k*dt):
        state = arm.state()                 cached for the env: latest_state(); the arm checks its
                                            controller here (ur-rtde: data fresh, program running,
                                            robot and safety mode) and raises ArmFault when it cannot
                                            take commands
        state.safety.stopped?               -> fault = "protective_stop" | "emergency_stop" | "fault"; loop ends
        arm.kick_watchdog()                 the controller's watchdog, every cycle (False: refused)
        age = now - time of the last set_target()
        age > stop_after_s                  -> fault = "command_timeout"; loop ends
        age > hold_after_s                  -> target = None (the filter brakes and holds), counted "holds"
        else  setpoint = lerp(previous target, new target, (now - t_set) / interp_s)
        cmd = SafetyFilter.step(setpoint, dt)
        violations(cmd) non-empty           -> not sent; fault = "limit_check" (never expected)
        arm.servo(cmd, dt)                  counted "sent" only when the arm took it (a False or an
                                            ArmFault is counted "refused" and ends the loop)
        gripper when changed                (ur-rtde: handed to the gripper's own thread, returns at once)
        sleep until t0 + (k+1)*dt           a wake-up later than one period is an overrun; the
                                            schedule then restarts from now (no burst of catch-up cycles)
    finally: arm.stop()                     whatever ended the loop; ``stop_taken`` says whether the arm took it

An :class:`~.faults.ArmFault` ends the loop with ``fault = str(fault)`` (e.g. "program_stopped:
the control script is not running ..."); any other exception with ``"exception: ..."``; never
raised into the env.  The env reads ``fault`` and ``running`` every step and ends the episode
with ``info["safety"]``.  :meth:`ServoLoop.close` stops the thread and the arm; it does not
disconnect (the env's ``close`` does).

:class:`ServoStats` holds what the bench reports: cycles, achieved rate, period jitter, overruns,
and the commands found outside the limits (0 is the goal).
"""

from __future__ import annotations

import collections
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from skillmemo.protocol.arm import Arm, ArmState

from .faults import ArmFault
from .safety import SafetyFilter, SafetyLimits, violations

log = logging.getLogger(__name__)

RT_SWITCH_INTERVAL_S = 0.001  # the interpreter's GIL switch interval while a real-time loop runs (default 5 ms)


@dataclass
class ServoStats:
    cycles: int = 0
    overruns: int = 0  # wake-ups later than one full period past their deadline
    holds: int = 0  # cycles without a fresh target (command watchdog: hold)
    outside_limits: int = 0  # commands that failed violations() (refused, never sent)
    sent: int = 0  # commands the arm took
    refused: int = 0  # commands or watchdog kicks the arm did not take (each ends the loop)
    t_start: float = 0.0
    t_end: float = 0.0
    periods: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200_000))  # s, start-to-start

    @property
    def rate_hz(self) -> float:
        span = self.t_end - self.t_start
        return (self.cycles - 1) / span if self.cycles > 1 and span > 0 else float("nan")

    def jitter_ms(self, nominal_s: float) -> tuple[float, float]:
        """p50 and p99 of |period - nominal|, ms."""
        if not self.periods:
            return float("nan"), float("nan")
        dev = np.abs(np.asarray(self.periods) - nominal_s) * 1e3
        return float(np.percentile(dev, 50)), float(np.percentile(dev, 99))


class ServoLoop:
    """Servo ``arm`` in a thread; see the module docstring."""

    def __init__(self, arm: Arm, limits: SafetyLimits, *, hold_after_s: float = 0.25, stop_after_s: float = 1.0,
                 interp_s: float = 0.1, rt_priority: int = 0):
        """``rt_priority`` > 0: the loop thread asks for SCHED_FIFO at that priority (1-99; needs
        CAP_SYS_NICE or root, as ur-rtde's own ``rt_priority``), and the interpreter's GIL switch
        interval drops to RT_SWITCH_INTERVAL_S for the process; refused -> a warning, normal priority."""
        if not 0 < hold_after_s < stop_after_s:
            raise ValueError(f"ServoLoop needs 0 < hold_after_s={hold_after_s} < stop_after_s={stop_after_s}")
        self.arm, self.limits = arm, limits
        self.dt = 1.0 / float(arm.control_hz)
        self.hold_after_s, self.stop_after_s, self.interp_s = hold_after_s, stop_after_s, max(interp_s, self.dt)
        if not 0 <= int(rt_priority) <= 99:
            raise ValueError(f"ServoLoop rt_priority={rt_priority!r} must be 0 (off) or 1-99")
        self.rt_priority = int(rt_priority)
        self.rt_active = False
        self.stats = ServoStats()
        self.fault = ""  # why the loop stopped the arm ("" while running)
        self.t_fault: float | None = None  # time.monotonic() when the fault was noticed
        self.stop_taken: bool | None = None  # whether the arm took the loop's last stop() (None: not yet, or it does not say)
        self._lock = threading.Lock()
        self._state: ArmState | None = None
        self._stop_evt = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ policy side
    def start(self) -> None:
        """Read the arm's pose, start the filter there, and start the thread."""
        st = self.arm.state()
        self.filter = SafetyFilter(self.limits, st.tcp_pose)
        now = time.monotonic()
        self._state = st
        self._target = st.tcp_pose.copy()
        self._from = st.tcp_pose.copy()
        self._t_set = now
        self._gripper = st.gripper_opening
        self._gripper_sent = None
        self.fault = ""
        self.t_fault = None
        self.stop_taken = None
        self.rt_active = False
        self.stats = ServoStats()
        self._stop_evt.clear()
        self._thread = threading.Thread(target=self._run, name="servo-loop", daemon=True)
        self._thread.start()

    def set_target(self, pose, gripper_opening: float | None = None) -> None:
        """A new TCP target (6,) from the policy side, timestamped now; NaN/Inf is kept out by
        the filter (it holds)."""
        now = time.monotonic()
        pose = np.asarray(pose, dtype=np.float64).reshape(-1).copy()
        with self._lock:
            self._from = self._setpoint(now)
            self._target = pose
            self._t_set = now
            if gripper_opening is not None and np.isfinite(gripper_opening):
                self._gripper = float(np.clip(gripper_opening, 0.0, self.arm.max_gripper_opening))

    def latest_state(self) -> ArmState | None:
        with self._lock:
            return self._state

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def close(self, timeout: float = 5.0) -> None:
        """Stop the thread (the arm is stopped by the thread's ``finally``)."""
        self._stop_evt.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.error("servo loop did not end within %.1f s; stopping the arm from this thread", timeout)
                self.arm.stop()
            self._thread = None

    # ------------------------------------------------------------------ loop
    def _setpoint(self, now: float) -> np.ndarray:
        """Linear interpolation from the previous target to the new one over interp_s (caller holds the lock)."""
        a = min(1.0, max(0.0, (now - self._t_set) / self.interp_s))
        if not (np.isfinite(self._target).all() and np.isfinite(self._from).all()):
            return self._target  # the filter rejects it and holds
        s = self._from + a * (self._target - self._from)
        s[3:] = self._target[3:] if a >= 1.0 else s[3:]  # rotation vectors near pi do not lerp; the filter rate-limits
        return s

    def _end(self, fault: str) -> None:
        if not self.fault:
            self.t_fault = time.monotonic()
            self.fault = fault
            log.warning("servo loop stopped the arm: %s", fault)

    def _realtime(self) -> None:
        if not self.rt_priority or not hasattr(os, "sched_setscheduler"):
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))  # 0: this thread (Linux)
            self.rt_active = True
            # a thread that wakes on time still waits for the GIL: have holders hand it over sooner
            sys.setswitchinterval(min(sys.getswitchinterval(), RT_SWITCH_INTERVAL_S))
        except OSError as e:
            log.warning("servo loop: SCHED_FIFO priority %d refused (%s); running at normal priority", self.rt_priority, e)

    def _run(self) -> None:
        self._realtime()
        arm, st, dt = self.arm, self.stats, self.dt
        st.t_start = time.monotonic()
        deadline = st.t_start
        last_start = None
        try:
            while not self._stop_evt.is_set():
                t = time.monotonic()
                if last_start is not None:
                    st.periods.append(t - last_start)
                last_start = t
                st.cycles += 1
                st.t_end = t
                state = arm.state()
                with self._lock:
                    self._state = state
                if state.safety.stopped:
                    self._end(state.safety.reason)
                    break
                if arm.kick_watchdog() is False:
                    st.refused += 1
                    self._end("command_refused: kickWatchdog returned False")
                    break
                with self._lock:
                    age = t - self._t_set
                    target = self._setpoint(t) if age <= self.hold_after_s else None
                    grip = self._gripper
                if age > self.stop_after_s:
                    self._end(f"command_timeout: no target for {age * 1e3:.0f} ms")
                    break
                if target is None:
                    st.holds += 1
                prev = self.filter.prev_pose.copy()
                cmd = self.filter.step(target, dt)
                bad = violations(prev, cmd, self.limits, dt)
                if bad:
                    st.outside_limits += 1
                    self._end(f"limit_check: command {cmd.tolist()} breaks {bad}")
                    break
                if arm.servo(cmd, dt) is False:
                    st.refused += 1
                    self._end("command_refused: servo returned False")
                    break
                st.sent += 1
                if grip != self._gripper_sent:
                    arm.gripper(grip)
                    self._gripper_sent = grip
                deadline += dt
                now = time.monotonic()
                if now - deadline > dt:
                    st.overruns += 1
                    deadline = now  # restart the schedule: no burst of catch-up cycles
                self._stop_evt.wait(max(0.0, deadline - now))
        except ArmFault as f:  # the arm cannot take commands: a fault, reported as data
            st.refused += f.refused
            self._end(str(f))
        except Exception as e:  # noqa: BLE001 - any error in the loop must stop the arm, and is reported as data
            log.exception("servo loop failed")
            self._end(f"exception: {type(e).__name__}: {e}")
        finally:
            try:
                self.stop_taken = arm.stop()
            except Exception as e:  # noqa: BLE001 - a failed stop is reported; the controller's watchdog is the net
                log.error("servo loop: arm.stop() failed: %s", e)
                self.stop_taken = False
