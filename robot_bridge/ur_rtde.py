"""A real UR5e (or URSim) behind the arm contract, over ur-rtde 1.6.5 (the ``robot`` extra).

Connection, under a deadline (ur-rtde's constructors block forever against a peer that accepts
and never answers)::

    probe(host, 30004): TCP connect within connect_timeout_s; a refused or unreachable port is a
        RobotConnectionError at once, naming host and port
        then RTDE's own handshake (REQUEST_PROTOCOL_VERSION 2): a peer that accepts and says
        nothing is a RobotConnectionError after connect_timeout_s
    probe(host, 29999) and probe(host, 30003): the dashboard and the script port, which
        RTDEControlInterface connects to (it uploads its control script to 30003)
    RTDEReceiveInterface(host, frequency) built once in a child process killed after
        construct_timeout_s: blocked or failed -> RobotConnectionError (a thread cannot do it:
        the constructors hold the GIL while they block, so the whole interpreter would hang)
    then both interfaces in this process (a controller that goes silent in the few ms between
        the check and these can still block them: SIGKILL is then the way out; the arm is not
        moving, as nothing has been sent); a control script that does not start within ur-rtde's
        5 s is ArmFault("script_not_started")
    setWatchdog(watchdog_hz): the controller stops the program when kicks stop for 1/watchdog_hz;
        while the arm is idle (from construction to the servo loop's first command, and after a
        servoStop the controller took) an idle thread kicks it, so the program outlives a reset, a
        slow Zenoh start or the gripper's activation; once the loop commands, only the loop kicks

Every call that waits on the controller (servoL, kickWatchdog, servoStop, stopScript, setWatchdog,
disconnect) runs on one worker thread under a deadline (ur-rtde's methods release the GIL, so
the caller can wait with a timeout): ``call_timeout_s`` for the per-cycle calls, ``stop_timeout_s``
for servoStop.  A call past its deadline is ArmFault("call_timeout") and wedges the interface:
nothing more is sent through it.  The getters read ur-rtde's local cache of the last data
package and do not wait.

Liveness, every servo cycle (``state``)::

    getTimestamp() unchanged for data_timeout_s      -> ArmFault("controller_silent")
        (default the RTDE watchdog's period, 20 ms at 50 Hz; seen at the next cycle after it, so a
        controller that stops sending is noticed within 2 servo periods + that: 36 ms at 125 Hz)
    safety bits (getSafetyStatusBits, isProtectiveStopped, isEmergencyStopped, and getSafetyMode's
        stops: each read from the newest package, so any of them says a stop)
        a stop -> returned in ArmState.safety; the servo loop ends the episode with its reason
    isProgramRunning() false                         -> ArmFault("program_stopped")
    getRobotMode() != RUNNING (7)                    -> ArmFault("robot_mode")
    getSafetyMode() not NORMAL/REDUCED               -> ArmFault("safety_mode")
    the gripper thread's fault                       -> ArmFault("gripper")

``servo`` is ``servoL(pose, 0.0, 0.0, dt, lookahead_time, gain)`` with lookahead in [0.03, 0.2] s
and gain in [100, 2000] (checked at construction; speed and acceleration are unused by servoL in
ur-rtde 1.6.5); it returns True only when ur-rtde says the controller took it, and a refusal is
ArmFault (its reason read from the state: a stop, the program not running, else
"command_refused").  ``kick_watchdog`` is ``kickWatchdog``, checked alike.  ``stop`` is
``servoStop``; it returns whether the controller took it and never raises.

``close`` has a deadline (``close_timeout_s``, 2 s): ``servoStop`` then ``stopScript`` on the
worker, then both ``disconnect`` calls side by side.  Whatever has not returned by the deadline
is abandoned, said in one log line and in ``close_report``; the controller's RTDE watchdog
stops the program once the kicks have stopped.  The interfaces' Python objects are kept alive
for the life of the process, closed or abandoned: ur-rtde's destructors call ``disconnect``
again, which sleeps 0.5 s holding the GIL (every thread of the process stops with it) or, for an
abandoned one, blocks in the call that did not return.  ``close`` first takes
the command lock and marks the arm closed, so no servoL or kick can follow its servoStop,
whichever thread or signal calls it.

The gripper is a Robotiq 2F-85 through its URCap's socket on port 63352 (:mod:`.gripper`), its
I/O on its own thread with its own deadline (:class:`~.gripper.GripperWorker`), so a slow or
stalled gripper never delays a watchdog kick; or none (``gripper=False``: opening reads 0 and
commands are ignored, for an arm without one).

``interfaces=(control, receive)`` hands in already built interfaces (the tests' doubles).

Example (a UR5e at 192.168.1.10, remote control mode on)::

    arm = URRtdeArm(host="192.168.1.10", frequency=125.0)
    try:
        print(arm.state())
    finally:
        arm.close()
"""

from __future__ import annotations

import ctypes
import logging
import queue
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np

from skillmemo.protocol.arm import (
    BIT_EMERGENCY_STOP,
    BIT_FAULT,
    BIT_PROTECTIVE_STOP,
    BIT_ROBOT_EMERGENCY_STOP,
    BIT_SAFEGUARD_STOP,
    BIT_SYSTEM_EMERGENCY_STOP,
    BIT_VIOLATION,
    ArmState,
    SafetyStatus,
)

from .faults import ArmFault

log = logging.getLogger(__name__)

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003  # ur-rtde's ScriptClient uploads the control script here
RTDE_REQUEST_PROTOCOL_VERSION = 86  # 'V'
LOOKAHEAD_RANGE = (0.03, 0.2)  # s, servoL lookahead_time
GAIN_RANGE = (100.0, 2000.0)  # servoL gain
MAX_OPENING = 0.085  # m, Robotiq 2F-85
ROBOT_MODE_RUNNING = 7
# safety modes that are stops, as the safety bits that say the same (UR's safety_mode / safety_status_bits)
_SAFETY_MODE_BITS = {3: 1 << BIT_PROTECTIVE_STOP, 5: 1 << BIT_SAFEGUARD_STOP, 6: 1 << BIT_SYSTEM_EMERGENCY_STOP,
                     7: 1 << BIT_ROBOT_EMERGENCY_STOP, 8: 1 << BIT_VIOLATION, 9: 1 << BIT_FAULT}
ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF", 4: "POWER_ON",
               5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
                10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
                13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}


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


class _Caller:
    """Runs ur-rtde calls on one worker thread, each under a deadline.

    A call past its deadline wedges the caller (``wedged`` says which call): ur-rtde is then
    blocked inside, and every later call is refused at once with ArmFault("call_timeout")."""

    def __init__(self, name: str):
        self.wedged = ""
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def call(self, fn, timeout: float, what: str):
        if self.wedged:
            raise ArmFault("call_timeout", f"{what} not sent: {self.wedged}")
        box: list = [None, None]
        done = threading.Event()
        self._q.put((fn, box, done))
        if not done.wait(timeout):
            self.wedged = f"{what} did not return within {timeout * 1e3:.0f} ms"
            raise ArmFault("call_timeout", self.wedged)
        if box[1] is not None:
            raise box[1]
        return box[0]

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            fn, box, done = item
            try:
                box[0] = fn()
            except Exception as e:  # noqa: BLE001 - handed to the caller, which raises it
                box[1] = e
            done.set()

    def close(self) -> None:
        self._q.put(None)


def _call_within(fn, timeout: float, name: str) -> tuple[bool, object]:
    """``fn()`` on a fresh daemon thread: (True, its value or error text) when it returned within
    ``timeout``, else (False, "timeout")."""
    box: list = ["timeout"]

    def run():
        try:
            box[0] = fn()
        except Exception as e:  # noqa: BLE001 - reported as data in close_report
            box[0] = f"{type(e).__name__}: {e}"

    th = threading.Thread(target=run, name=name, daemon=True)
    th.start()
    th.join(max(0.0, timeout))
    return (not th.is_alive()), box[0]


def _keep_alive(obj) -> None:
    """Never free ``obj``: a ur-rtde interface's destructor calls disconnect(), which sleeps 0.5 s
    with the GIL held (the whole interpreter stops), and for an abandoned one blocks in the very
    call that did not return.  A closed arm's two interfaces are a few kB each."""
    if obj is not None:
        ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))
        _ABANDONED.append(obj)


_ABANDONED: list = []


class URRtdeArm:
    """A UR5e over ur-rtde; see the module docstring."""

    max_gripper_opening = MAX_OPENING

    def __init__(self, host: str = "192.168.1.10", frequency: float = 125.0, *, lookahead_time: float = 0.1,
                 gain: float = 300.0, watchdog_hz: float = 50.0, connect_timeout_s: float = 1.0,
                 construct_timeout_s: float = 10.0, gripper: bool = True, gripper_port: int = 63352,
                 gripper_timeout_s: float = 1.0, data_timeout_s: float | None = None, call_timeout_s: float = 0.25,
                 stop_timeout_s: float = 1.0, close_timeout_s: float = 2.0, interfaces: tuple | None = None,
                 gripper_driver=None):
        if frequency not in (125.0, 500.0) and interfaces is None:
            raise ValueError(f"URRtdeArm frequency={frequency!r}: a UR e-series servos at 125 or 500 Hz")
        if not LOOKAHEAD_RANGE[0] <= lookahead_time <= LOOKAHEAD_RANGE[1]:
            raise ValueError(f"URRtdeArm lookahead_time={lookahead_time!r} must lie in {LOOKAHEAD_RANGE} s")
        if not GAIN_RANGE[0] <= gain <= GAIN_RANGE[1]:
            raise ValueError(f"URRtdeArm gain={gain!r} must lie in {GAIN_RANGE}")
        if not 0 < watchdog_hz <= frequency:
            raise ValueError(f"URRtdeArm watchdog_hz={watchdog_hz!r} must be in (0, frequency={frequency}]")
        for name, v in (("call_timeout_s", call_timeout_s), ("stop_timeout_s", stop_timeout_s),
                        ("close_timeout_s", close_timeout_s), ("gripper_timeout_s", gripper_timeout_s)):
            if not v > 0:
                raise ValueError(f"URRtdeArm {name}={v!r} must be > 0")
        self.host, self.control_hz = host, float(frequency)
        self.lookahead_time, self.gain = float(lookahead_time), float(gain)
        self.watchdog_hz = float(watchdog_hz)
        # silence is seen at the first cycle more than data_timeout_s after the last fresh package was
        # seen, itself up to a cycle late: within 2 servo periods + data_timeout_s of the last package
        self.data_timeout_s = 1.0 / self.watchdog_hz if data_timeout_s is None else float(data_timeout_s)
        if not self.data_timeout_s > 0:
            raise ValueError(f"URRtdeArm data_timeout_s={data_timeout_s!r} must be > 0")
        self.call_timeout_s, self.stop_timeout_s = float(call_timeout_s), float(stop_timeout_s)
        self.close_timeout_s = float(close_timeout_s)
        self.closed = False
        self.close_report: dict = {}
        self.rtde_c = self.rtde_r = None
        self._gripper = None
        self._cmd_lock = threading.Lock()
        self._caller = _Caller("ur-rtde-calls")
        self._last_ts = None
        self._t_fresh = time.monotonic()
        self._idle = True  # no motion commanded since construction or since a servoStop the controller took
        self.idle_kicks = 0
        try:
            if interfaces is not None:
                self.rtde_c, self.rtde_r = interfaces
            else:
                self._connect(connect_timeout_s, construct_timeout_s)
            # the idle kicks run before the watchdog is set, so its first period is never missed
            threading.Thread(target=self._idle_kicks, name="ur-rtde-idle-kicks", daemon=True).start()
            ok = self._caller.call(lambda: self.rtde_c.setWatchdog(self.watchdog_hz), self.stop_timeout_s, "setWatchdog")
            if ok is False:
                raise ArmFault(*self._why_refused("setWatchdog"))
            if gripper_driver is None and gripper:
                from .gripper import RobotiqGripper

                gripper_driver = RobotiqGripper(host, gripper_port, timeout=gripper_timeout_s)
                gripper_driver.activate()
            if gripper_driver is not None:
                from .gripper import GripperWorker

                self._gripper = GripperWorker(gripper_driver, deadline_s=gripper_timeout_s)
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
        probe_port(self.host, DASHBOARD_PORT, connect_timeout_s).close()
        probe_port(self.host, SCRIPT_PORT, connect_timeout_s).close()
        # the read-only receive interface, built once in a child process under the deadline:
        # the controller answers a whole RTDE session, not only the handshake
        construct_with_timeout("rtde_receive", "RTDEReceiveInterface", self.host, self.control_hz, construct_timeout_s)
        self.rtde_r = rtde_receive.RTDEReceiveInterface(self.host, self.control_hz)
        try:
            self.rtde_c = rtde_control.RTDEControlInterface(self.host, self.control_hz)
        except RuntimeError as e:  # ur-rtde raises std::logic_error / runtime_error as RuntimeError
            if "remote control" in str(e):
                raise ArmFault("remote_control", f"{e} (pendant: Settings > System > Remote Control, then switch to "
                               "Remote Control at the top right)") from None
            if "control script" in str(e):
                raise ArmFault("script_not_started", f"{e} (the controller took ur-rtde's control script and did not "
                               "run it: is the arm in remote control mode, powered on, brakes released, and no "
                               "other program holding it?)") from None
            raise RobotConnectionError(f"RTDEControlInterface({self.host}): {e}") from None

    def _idle_kicks(self) -> None:
        """Kick the watchdog while the arm is idle (see the module docstring); ends at close or a wedged call."""
        c, period = self.rtde_c, 1.0 / (3.0 * self.watchdog_hz)
        while not self.closed and not self._caller.wedged:
            if not self._idle:
                time.sleep(period)
                continue
            with self._cmd_lock:
                if self.closed or not self._idle:
                    continue
                try:
                    if self._caller.call(lambda: c.kickWatchdog(), self.call_timeout_s, "kickWatchdog"):
                        self.idle_kicks += 1
                except Exception as e:  # noqa: BLE001 - an idle arm whose kicks fail: the next command says why
                    log.warning("URRtdeArm: idle watchdog kick failed: %s", e)
                    return
            time.sleep(period)

    # ------------------------------------------------------------------ liveness
    def _bits(self) -> int:
        """The safety bits, with ur-rtde's own flags and the safety mode folded in (each is read
        from the newest data package, which may change between the reads: any of them says a stop)."""
        r = self.rtde_r
        bits = int(r.getSafetyStatusBits())
        if r.isProtectiveStopped():
            bits |= 1 << BIT_PROTECTIVE_STOP
        if r.isEmergencyStopped():
            bits |= 1 << BIT_EMERGENCY_STOP
        bits |= _SAFETY_MODE_BITS.get(int(r.getSafetyMode()), 0)
        return bits

    def _check_running(self) -> None:
        """ArmFault when the control script or the robot cannot take commands (see the module docstring)."""
        c, r = self.rtde_c, self.rtde_r
        if not c.isProgramRunning():
            raise ArmFault("program_stopped", "the control script is not running (stopped on the pendant, by the "
                           "controller's RTDE watchdog, or by a script error)")
        mode = int(r.getRobotMode())
        if mode != ROBOT_MODE_RUNNING:
            raise ArmFault("robot_mode", f"robot mode {ROBOT_MODES.get(mode, mode)}, not RUNNING")
        sm = int(r.getSafetyMode())
        if sm not in (1, 2):
            raise ArmFault("safety_mode", f"safety mode {SAFETY_MODES.get(sm, sm)}")

    def _check_fresh(self, now: float) -> None:
        ts = self.rtde_r.getTimestamp()
        if ts != self._last_ts:
            self._last_ts, self._t_fresh = ts, now
        elif now - self._t_fresh > self.data_timeout_s:
            raise ArmFault("controller_silent", f"no new data from the controller for {(now - self._t_fresh) * 1e3:.0f} ms "
                           f"(data_timeout_s {self.data_timeout_s * 1e3:.0f} ms, the RTDE watchdog's period)")

    def _late_stop_bits(self) -> int:
        """The safety bits once the receive interface has caught up: the control and the receive
        interfaces are two RTDE connections, so the control side can see the program stop a
        package before the receive side sees the stop that ended it.  Waits up to 2 servo
        periods for a stop to show (only on a fault's path); 0 when none does."""
        t_end = time.monotonic() + 2.0 / self.control_hz
        while True:
            bits = self._bits()
            if SafetyStatus(bits).stopped or time.monotonic() > t_end:
                return bits if SafetyStatus(bits).stopped else 0
            time.sleep(0.002)

    def _why_refused(self, what: str) -> tuple[str, str]:
        """The reason a command was refused, read from the controller's state."""
        try:
            reason = SafetyStatus(self._late_stop_bits()).reason
            if reason:
                return reason, f"{what} refused: the controller reports {reason}"
            self._check_running()
        except ArmFault as f:
            return f.reason, f"{what} refused: {f.detail}"
        except Exception as e:  # noqa: BLE001 - the state could not be read either; say so
            return "command_refused", f"{what} refused, and the state could not be read ({type(e).__name__}: {e})"
        return "command_refused", f"{what} returned False (the controller did not take it)"

    # ------------------------------------------------------------------ the arm contract
    def state(self) -> ArmState:
        r = self.rtde_r
        now = time.monotonic()
        self._check_fresh(now)
        bits = self._bits()
        safety = SafetyStatus(bits)
        if not safety.stopped:
            try:
                self._check_running()
            except ArmFault:
                bits = self._late_stop_bits()  # a stop that stopped the program is the reason, if there is one
                if not bits:
                    raise
                safety = SafetyStatus(bits)
        opening = 0.0
        if self._gripper is not None:
            if self._gripper.fault:
                raise ArmFault("gripper", self._gripper.fault)
            opening = self._gripper.opening()
        return ArmState(t=now, q=np.asarray(r.getActualQ(), dtype=np.float64),
                        tcp_pose=np.asarray(r.getActualTCPPose(), dtype=np.float64),
                        gripper_opening=float(opening), safety=safety)

    def _command(self, what: str, fn) -> bool:
        with self._cmd_lock:
            if self.closed:
                raise ArmFault("closed", f"{what} after close()")
            self._idle = False  # the servo loop kicks from here on
            ok = self._caller.call(fn, self.call_timeout_s, what)
        if ok is False:
            raise ArmFault(*self._why_refused(what), refused=True)
        return True

    def servo(self, pose: np.ndarray, dt: float) -> bool:
        """servoL toward ``pose``; True when the controller took it, ArmFault otherwise."""
        pose = np.asarray(pose, dtype=np.float64).reshape(-1)
        if pose.shape != (6,) or not np.isfinite(pose).all():
            raise ValueError(f"URRtdeArm.servo pose must be 6 finite numbers, got {pose.tolist()}")
        c, p, t, la, g = self.rtde_c, pose.tolist(), float(dt), self.lookahead_time, self.gain
        return self._command("servoL", lambda: c.servoL(p, 0.0, 0.0, t, la, g))

    def gripper(self, opening: float, force: float = 0.5) -> None:
        """Ask the gripper thread to go to ``opening``; returns at once."""
        if self._gripper is not None:
            self._gripper.request(float(np.clip(opening, 0.0, MAX_OPENING)) / MAX_OPENING, speed=1.0, force=force)

    def stop(self) -> bool:
        """servoStop under stop_timeout_s; whether the controller took it (never raises)."""
        c = self.rtde_c
        if c is None or self._caller.wedged:
            return False
        try:
            with self._cmd_lock:
                if self.closed:  # close() sent its own servoStop and stopScript; nothing may follow them
                    return False
                ok = bool(self._caller.call(lambda: c.servoStop(), self.stop_timeout_s, "servoStop"))
                self._idle = ok  # stopped: the idle thread keeps the program alive until the next episode
                return ok
        except Exception as e:  # noqa: BLE001 - a stop that failed is logged; the controller's watchdog is the net
            log.error("URRtdeArm.stop: servoStop failed: %s", e)
            return False

    def kick_watchdog(self) -> bool:
        c = self.rtde_c
        return self._command("kickWatchdog", lambda: c.kickWatchdog())

    def close(self) -> None:
        """servoStop, stopScript, disconnect both, all within close_timeout_s; see the module docstring."""
        if self.closed:
            return
        t_end = time.monotonic() + self.close_timeout_s
        locked = self._cmd_lock.acquire(timeout=self.close_timeout_s)
        self.closed = True  # from here no servoL or kick is sent, whatever thread asks
        c, r, g = self.rtde_c, self.rtde_r, self._gripper
        report = {"servoStop": None, "stopScript": None, "disconnect": None, "abandoned": []}
        try:
            # each on a thread of its own (the worker may be wedged in a call to a silent
            # controller), servoStop within half the stop phase, the stop phase within half the deadline
            t_stop = time.monotonic() + self.close_timeout_s / 2
            for name, fn, share in (("servoStop", lambda: c.servoStop(), 0.5), ("stopScript", lambda: c.stopScript(), 1.0)):
                if c is None:
                    break
                left = (t_stop - time.monotonic()) * share
                ok, value = _call_within(fn, left, f"ur-rtde-{name}")
                report[name] = value
                if not ok:
                    report["abandoned"].append(name)
        finally:
            if locked:
                self._cmd_lock.release()
            threads = []
            for name, obj in (("control.disconnect", c), ("receive.disconnect", r)):
                if obj is not None:
                    th = threading.Thread(target=obj.disconnect, name=f"ur-rtde-{name}", daemon=True)
                    th.start()
                    threads.append((name, th))
            for name, th in threads:
                th.join(max(0.0, t_end - time.monotonic()))
                if th.is_alive():
                    report["abandoned"].append(name)
            report["disconnect"] = not any(n.endswith("disconnect") for n in report["abandoned"])
            if g is not None:
                g.close()
            self._caller.close()
            # never freed, abandoned or not: ur-rtde's destructors call disconnect() again, which sleeps
            # 0.5 s holding the GIL (measured: another arm's servo loop and watchdog kicks froze with it)
            _keep_alive(c)
            _keep_alive(r)
            if report["abandoned"]:
                log.error("URRtdeArm.close: %s did not finish within %.1f s; the ur-rtde interfaces are abandoned "
                          "(the controller's RTDE watchdog stops the program once the kicks have stopped)",
                          ", ".join(report["abandoned"]), self.close_timeout_s)
            self.close_report = report
