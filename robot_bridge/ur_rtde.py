"""A real UR5e (or URSim) behind the arm contract, over ur-rtde 1.6.5 (the ``robot`` extra).

Connection, under a deadline (ur-rtde's constructors block forever against a peer that accepts
and never answers)::

    probe(host, 30004): TCP connect within connect_timeout_s; a refused or unreachable port is a
        RobotConnectionError at once, naming host and port
        then RTDE's own handshake (REQUEST_PROTOCOL_VERSION 2): a peer that accepts and says
        nothing is a RobotConnectionError after connect_timeout_s
    probe(host, 30001): the primary interface RTDEControlInterface uploads its script through
    RTDEReceiveInterface(host, frequency) built once in a child process killed after
        construct_timeout_s: blocked or failed -> RobotConnectionError (a thread cannot do it:
        the constructors hold the GIL while they block, so the whole interpreter would hang)
    then both interfaces in this process (a controller that goes silent in the few ms between
        the check and these can still block them: SIGKILL is then the way out; the arm is not
        moving, as nothing has been sent)
    setWatchdog(min_frequency): the controller stops the arm when kicks stop

One servo cycle (``servo``): ``servoL(pose, 0.0, 0.0, dt, lookahead_time, gain)`` with
lookahead in [0.03, 0.2] s and gain in [100, 2000] (checked at construction; speed and
acceleration are unused by servoL in ur-rtde 1.6.5).  ``kick_watchdog`` is ``kickWatchdog``.
``state`` reads ``getActualQ``, ``getActualTCPPose``, ``getSafetyStatusBits``, ``isProtectiveStopped``,
``isEmergencyStopped`` (and the gripper's last position, polled at most every 50 ms).
``stop`` is ``servoStop``; ``close`` is ``servoStop``, ``stopScript`` and ``disconnect`` of both
interfaces, each in its own ``finally``, so one failing does not skip the others.

The gripper is a Robotiq 2F-85 through its URCap's socket on port 63352 (:mod:`.gripper`), or
none (``gripper=False``: opening reads 0 and commands are ignored, for an arm without one).

``interfaces=(control, receive)`` hands in already built interfaces (the tests' doubles).

Example (a UR5e at 192.168.1.10, remote control mode on)::

    arm = URRtdeArm(host="192.168.1.10", frequency=125.0)
    try:
        print(arm.state())
    finally:
        arm.close()
"""

from __future__ import annotations

import logging
import socket
import struct
import subprocess
import sys
import time

import numpy as np

from skillmemo.protocol.arm import BIT_EMERGENCY_STOP, BIT_PROTECTIVE_STOP, ArmState, SafetyStatus

log = logging.getLogger(__name__)

RTDE_PORT = 30004
PRIMARY_PORT = 30001
RTDE_REQUEST_PROTOCOL_VERSION = 86  # 'V'
LOOKAHEAD_RANGE = (0.03, 0.2)  # s, servoL lookahead_time
GAIN_RANGE = (100.0, 2000.0)  # servoL gain
MAX_OPENING = 0.085  # m, Robotiq 2F-85


class RobotConnectionError(ConnectionError):
    """The controller cannot be reached, or did not answer within the deadline."""


def probe_port(host: str, port: int, timeout: float) -> socket.socket:
    """A connected socket to ``host:port`` within ``timeout``; RobotConnectionError otherwise."""
    try:
        return socket.create_connection((host, port), timeout=timeout)
    except ConnectionRefusedError:
        raise RobotConnectionError(f"{host}:{port} refused the connection: no UR controller listening "
                                   "(is the robot on, and is this its IP?)") from None
    except (socket.timeout, TimeoutError):
        raise RobotConnectionError(f"{host}:{port}: no connection within {timeout:.1f} s (network, firewall or wrong IP)") from None
    except OSError as e:
        raise RobotConnectionError(f"{host}:{port}: {e}") from None


def probe_rtde(host: str, timeout: float, port: int = RTDE_PORT) -> None:
    """Connect to the RTDE port and do RTDE's protocol-version handshake within ``timeout``."""
    sock = probe_port(host, port, timeout)
    try:
        sock.settimeout(timeout)
        sock.sendall(struct.pack(">HBH", 5, RTDE_REQUEST_PROTOCOL_VERSION, 2))
        head = b""
        t_end = time.monotonic() + timeout
        while len(head) < 4:
            sock.settimeout(max(0.01, t_end - time.monotonic()))
            try:
                chunk = sock.recv(4 - len(head))
            except (socket.timeout, TimeoutError):
                raise RobotConnectionError(f"{host}:{port} accepted the connection but gave no RTDE answer "
                                           f"within {timeout:.1f} s (not a UR controller, or it is hung)") from None
            if not chunk:
                raise RobotConnectionError(f"{host}:{port} closed the connection during the RTDE handshake")
            head += chunk
        _size, kind, accepted = struct.unpack(">HBB", head)
        if kind != RTDE_REQUEST_PROTOCOL_VERSION or not accepted:
            raise RobotConnectionError(f"{host}:{port}: RTDE handshake refused (type {kind}, accepted {accepted})")
    finally:
        sock.close()


def construct_with_timeout(module: str, cls: str, host: str, frequency: float, timeout: float) -> None:
    """Build ``module.cls(host, frequency)`` in a child process, killed after ``timeout`` s;
    RobotConnectionError when it fails or is still blocked.

    A child process, not a thread: ur-rtde's constructors hold the GIL while they block, so a
    thread with a deadline would hang the whole interpreter with it (measured).
    """
    code = (f"import {module}, sys\n"
            f"o = {module}.{cls}(sys.argv[1], float(sys.argv[2]))\n"
            "o.disconnect()\n")
    what = f"{cls}({host})"
    try:
        proc = subprocess.run([sys.executable, "-c", code, host, str(frequency)], capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired:
        raise RobotConnectionError(f"{what}: no answer within {timeout:.1f} s (the controller accepted the "
                                   "connection and said nothing)") from None
    if proc.returncode != 0:
        lines = [ln for ln in (proc.stderr or "").strip().splitlines() if ln.strip()]
        raise RobotConnectionError(f"{what}: {lines[-1] if lines else f'exit code {proc.returncode}'}")


class URRtdeArm:
    """A UR5e over ur-rtde; see the module docstring."""

    max_gripper_opening = MAX_OPENING

    def __init__(self, host: str = "192.168.1.10", frequency: float = 125.0, *, lookahead_time: float = 0.1,
                 gain: float = 300.0, watchdog_hz: float = 50.0, connect_timeout_s: float = 1.0,
                 construct_timeout_s: float = 10.0, gripper: bool = True, gripper_port: int = 63352,
                 interfaces: tuple | None = None, gripper_driver=None):
        if frequency not in (125.0, 500.0) and interfaces is None:
            raise ValueError(f"URRtdeArm frequency={frequency!r}: a UR e-series servos at 125 or 500 Hz")
        if not LOOKAHEAD_RANGE[0] <= lookahead_time <= LOOKAHEAD_RANGE[1]:
            raise ValueError(f"URRtdeArm lookahead_time={lookahead_time!r} must lie in {LOOKAHEAD_RANGE} s")
        if not GAIN_RANGE[0] <= gain <= GAIN_RANGE[1]:
            raise ValueError(f"URRtdeArm gain={gain!r} must lie in {GAIN_RANGE}")
        if not 0 < watchdog_hz <= frequency:
            raise ValueError(f"URRtdeArm watchdog_hz={watchdog_hz!r} must be in (0, frequency={frequency}]")
        self.host, self.control_hz = host, float(frequency)
        self.lookahead_time, self.gain = float(lookahead_time), float(gain)
        self.closed = False
        self.rtde_c = self.rtde_r = None
        self._gripper = gripper_driver
        try:
            if interfaces is not None:
                self.rtde_c, self.rtde_r = interfaces
            else:
                self._connect(connect_timeout_s, construct_timeout_s)
            self.rtde_c.setWatchdog(float(watchdog_hz))
            if self._gripper is None and gripper:
                from .gripper import RobotiqGripper

                self._gripper = RobotiqGripper(host, gripper_port, timeout=connect_timeout_s)
                self._gripper.activate()
        except BaseException:
            self.close()
            raise

    def _connect(self, connect_timeout_s: float, construct_timeout_s: float) -> None:
        try:
            import rtde_control
            import rtde_receive
        except ImportError as e:
            raise ImportError("URRtdeArm needs ur-rtde: pip install 'skillmemo[robot]' (ur-rtde==1.6.5)") from e
        probe_rtde(self.host, connect_timeout_s)
        probe_port(self.host, PRIMARY_PORT, connect_timeout_s).close()
        # the read-only receive interface, built once in a child process under the deadline:
        # the controller answers a whole RTDE session, not only the handshake
        construct_with_timeout("rtde_receive", "RTDEReceiveInterface", self.host, self.control_hz, construct_timeout_s)
        self.rtde_r = rtde_receive.RTDEReceiveInterface(self.host, self.control_hz)
        self.rtde_c = rtde_control.RTDEControlInterface(self.host, self.control_hz)

    # ------------------------------------------------------------------ the arm contract
    def state(self) -> ArmState:
        r = self.rtde_r
        bits = int(r.getSafetyStatusBits())
        if r.isProtectiveStopped():  # ur-rtde's own flags too, in case the bits lag
            bits |= 1 << BIT_PROTECTIVE_STOP
        if r.isEmergencyStopped():
            bits |= 1 << BIT_EMERGENCY_STOP
        opening = self._gripper.opening() if self._gripper is not None else 0.0
        return ArmState(t=time.monotonic(), q=np.asarray(r.getActualQ(), dtype=np.float64),
                        tcp_pose=np.asarray(r.getActualTCPPose(), dtype=np.float64),
                        gripper_opening=float(opening), safety=SafetyStatus(bits))

    def servo(self, pose: np.ndarray, dt: float) -> None:
        pose = np.asarray(pose, dtype=np.float64).reshape(-1)
        if pose.shape != (6,) or not np.isfinite(pose).all():
            raise ValueError(f"URRtdeArm.servo pose must be 6 finite numbers, got {pose.tolist()}")
        self.rtde_c.servoL(pose.tolist(), 0.0, 0.0, float(dt), self.lookahead_time, self.gain)

    def gripper(self, opening: float, force: float = 0.5) -> None:
        if self._gripper is not None:
            self._gripper.move(float(np.clip(opening, 0.0, MAX_OPENING)) / MAX_OPENING, speed=1.0, force=force)

    def stop(self) -> None:
        if self.rtde_c is not None:
            self.rtde_c.servoStop()

    def kick_watchdog(self) -> None:
        self.rtde_c.kickWatchdog()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        c, r, g = self.rtde_c, self.rtde_r, self._gripper
        try:
            if c is not None:
                c.servoStop()
        finally:
            try:
                if c is not None:
                    c.stopScript()
            finally:
                try:
                    if c is not None:
                        c.disconnect()
                finally:
                    try:
                        if r is not None:
                            r.disconnect()
                    finally:
                        if g is not None:
                            g.close()
