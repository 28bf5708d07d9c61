"""The ur-rtde backend: against a test double of RTDEControlInterface / RTDEReceiveInterface
(the commands sent, watchdog kicks, the stop on every exit path, the safety bits read), and
ur-rtde itself against no controller on loopback (refused, and a silent peer)."""

import socket
import threading
import time

import numpy as np
import pytest

from skillmemo.protocol.arm import BIT_EMERGENCY_STOP, BIT_NORMAL, BIT_PROTECTIVE_STOP, topdown_rotvec
from skillmemo.robot_bridge.safety import SafetyLimits, violations
from skillmemo.robot_bridge.servo import ServoLoop
from skillmemo.robot_bridge.ur_rtde import (
    GAIN_RANGE,
    LOOKAHEAD_RANGE,
    RobotConnectionError,
    URRtdeArm,
    construct_with_timeout,
    probe_rtde,
)

START = [0.45, 0.0, 0.25, *topdown_rotvec(0.0)]


class FakeReceive:
    """RTDEReceiveInterface's methods the arm calls; the pose follows the last servoL target."""

    def __init__(self):
        self.bits = 1 << BIT_NORMAL
        self.pose = list(START)
        self.calls = []
        self.protective = self.emergency = False

    def getSafetyStatusBits(self):
        self.calls.append("getSafetyStatusBits")
        return self.bits

    def isProtectiveStopped(self):
        self.calls.append("isProtectiveStopped")
        return self.protective

    def isEmergencyStopped(self):
        self.calls.append("isEmergencyStopped")
        return self.emergency

    def getActualQ(self):
        return [0.0, -1.7, 1.9, -1.77, -1.57, 0.0]

    def getTimestamp(self):  # the controller's clock: a new data package at every read
        return time.monotonic()

    def getRobotMode(self):
        return 7  # RUNNING

    def getSafetyMode(self):
        return 1  # NORMAL

    def getActualTCPPose(self):
        return list(self.pose)

    def disconnect(self):
        self.calls.append("disconnect")


class FakeControl:
    def __init__(self, receive: FakeReceive, fail_on_servo: int | None = None):
        self.r = receive
        self.calls = []
        self.servo_args = []
        self.fail_on_servo = fail_on_servo
        self.lock = threading.Lock()

    def _rec(self, name, *a):
        with self.lock:
            self.calls.append(name)

    def setWatchdog(self, hz):
        self._rec("setWatchdog")
        self.watchdog_hz = hz
        return True

    def kickWatchdog(self):
        self._rec("kickWatchdog")
        return True

    def isProgramRunning(self):
        return True

    def servoL(self, pose, speed, acc, t, lookahead, gain):
        self._rec("servoL")
        self.servo_args.append((list(pose), speed, acc, t, lookahead, gain))
        if self.fail_on_servo is not None and len(self.servo_args) >= self.fail_on_servo:
            raise RuntimeError("RTDE control script is not running")
        self.r.pose = list(pose)
        return True

    def servoStop(self, *a):
        self._rec("servoStop")
        return True

    def stopScript(self):
        self._rec("stopScript")

    def disconnect(self):
        self._rec("disconnect")


def _arm(**kw):
    r = FakeReceive()
    c = FakeControl(r, kw.pop("fail_on_servo", None))
    arm = URRtdeArm(host="double", frequency=125.0, gripper=False, interfaces=(c, r), **kw)
    return arm, c, r


def _run(loop, seconds, target=None):
    loop.start()
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end and loop.running:
        if target is not None:
            loop.set_target(target)
        time.sleep(0.02)


def _wait_cycles(loop, n, timeout=30.0):
    t_end = time.monotonic() + timeout
    while loop.stats.cycles < n and loop.running and time.monotonic() < t_end:
        time.sleep(0.01)


def _moves(c):
    """The calls to the controller other than watchdog kicks (an idle arm's kicks come between them)."""
    return [x for x in c.calls if x != "kickWatchdog"]


def _assert_shut_down(c, r):
    assert _moves(c)[-3:] == ["servoStop", "stopScript", "disconnect"] and r.calls[-1] == "disconnect"
    assert c.calls[-1] == "disconnect"  # nothing, not even a kick, after close


def test_servo_arguments_in_range_watchdog_kicked_and_commands_within_limits():
    arm, c, r = _arm(lookahead_time=0.1, gain=300.0)
    lim = SafetyLimits()
    loop = ServoLoop(arm, lim, hold_after_s=5.0, stop_after_s=10.0)
    loop.start()
    try:
        goal = np.r_[0.60, 0.2, 0.05, topdown_rotvec(1.0)]
        loop.set_target(goal)
        _wait_cycles(loop, 60)
        loop.set_target(np.r_[np.nan, 0, 0, 0, 0, 0])  # rejected: holds
        _wait_cycles(loop, 90)
    finally:
        loop.close()
        arm.close()
    assert c.watchdog_hz == 50.0 and _moves(c)[0] == "setWatchdog"
    n = len(c.servo_args)
    assert n >= 80
    prev = np.asarray(START)
    for pose, speed, acc, t, la, gain in c.servo_args:
        assert t == pytest.approx(1 / 125.0)
        assert LOOKAHEAD_RANGE[0] <= la <= LOOKAHEAD_RANGE[1] and GAIN_RANGE[0] <= gain <= GAIN_RANGE[1]
        assert violations(prev, np.asarray(pose), lim, 1 / 125.0) == []
        prev = np.asarray(pose)
    # a kick in every cycle that sent a command, before it
    kicks = [i for i, x in enumerate(c.calls) if x == "kickWatchdog"]
    servos = [i for i, x in enumerate(c.calls) if x == "servoL"]
    assert len(kicks) >= len(servos) and all(k < s for k, s in zip(kicks, servos))
    assert "getSafetyStatusBits" in r.calls and "isProtectiveStopped" in r.calls and "isEmergencyStopped" in r.calls
    assert loop.stats.outside_limits == 0 and loop.filter.counts["rejected"] >= 1
    _assert_shut_down(c, r)


@pytest.mark.parametrize("how", ["protective_bits", "protective_flag", "emergency"])
def test_safety_stop_read_from_the_controller_stops_the_loop(how):
    arm, c, r = _arm()
    loop = ServoLoop(arm, SafetyLimits(), hold_after_s=5.0, stop_after_s=10.0)
    loop.start()
    _wait_cycles(loop, 10)
    if how == "protective_bits":
        r.bits = 1 << BIT_PROTECTIVE_STOP
    elif how == "protective_flag":
        r.protective = True
    else:
        r.bits = 1 << BIT_EMERGENCY_STOP
    t_end = time.monotonic() + 30
    while loop.running and time.monotonic() < t_end:
        time.sleep(0.01)
    assert not loop.running
    assert loop.fault == ("emergency_stop" if how == "emergency" else "protective_stop")
    assert _moves(c)[-1] == "servoStop"  # the loop's finally
    n = len(c.servo_args)
    loop.close()
    arm.close()
    assert len(c.servo_args) == n
    _assert_shut_down(c, r)


def test_exception_in_servo_stops_the_arm_and_is_reported():
    arm, c, r = _arm(fail_on_servo=5)
    loop = ServoLoop(arm, SafetyLimits(), hold_after_s=5.0, stop_after_s=10.0)
    _run(loop, 30.0)
    assert loop.fault.startswith("exception: RuntimeError") and _moves(c)[-1] == "servoStop"
    arm.close()
    _assert_shut_down(c, r)


def test_command_watchdog_holds_then_stops():
    arm, c, r = _arm()
    loop = ServoLoop(arm, SafetyLimits(), hold_after_s=0.05, stop_after_s=0.3)
    _run(loop, 30.0)  # nobody sets a target
    assert loop.fault.startswith("command_timeout") and loop.stats.holds >= 1 and _moves(c)[-1] == "servoStop"
    arm.close()
    _assert_shut_down(c, r)


def test_close_shuts_down_even_when_servo_stop_raises():
    arm, c, r = _arm()

    def bad_stop(*a):
        c.calls.append("servoStop")
        raise RuntimeError("lost connection")

    c.servoStop = bad_stop
    arm.close()  # reported, not raised: the rest of the shutdown runs
    assert "lost connection" in arm.close_report["servoStop"] and arm.close_report["abandoned"] == []
    _assert_shut_down(c, r)


def test_bad_servo_parameters_are_refused():
    r = FakeReceive()
    with pytest.raises(ValueError, match="lookahead_time"):
        URRtdeArm(host="x", lookahead_time=0.5, gripper=False, interfaces=(FakeControl(r), r))
    with pytest.raises(ValueError, match="gain"):
        URRtdeArm(host="x", gain=50, gripper=False, interfaces=(FakeControl(r), r))
    with pytest.raises(ValueError, match="125 or 500"):
        URRtdeArm(host="x", frequency=100.0, gripper=False)


# ------------------------------------------------------------------ real ur-rtde, no controller
def _free_loopback_host_with_port(port: int) -> str:
    """A loopback address on which ``port`` is free (127.0.0.0/8 all reach this machine)."""
    for last in range(50, 250):
        host = f"127.0.{last}.{last}"
        s = socket.socket()
        try:
            s.bind((host, port))
            return host
        except OSError:
            continue
        finally:
            s.close()
    pytest.skip(f"no loopback address with port {port} free")


@pytest.fixture
def silent_peer():
    """A socket on <loopback>:30004 that accepts and never answers."""
    host = _free_loopback_host_with_port(30004)
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((host, 30004))
    srv.listen(8)
    conns = []
    stop = threading.Event()

    def accept():
        srv.settimeout(0.1)
        while not stop.is_set():
            try:
                conns.append(srv.accept()[0])
            except (socket.timeout, TimeoutError):
                continue
            except OSError:
                return

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    yield host
    stop.set()
    t.join(5)
    for c in conns:
        c.close()
    srv.close()


def test_refused_connection_is_a_clear_error():
    pytest.importorskip("rtde_control")
    host = _free_loopback_host_with_port(30004)
    with pytest.raises(RobotConnectionError, match=r"30004 refused the connection"):
        URRtdeArm(host=host, gripper=False)


def test_ur_rtde_itself_refused_says_so():
    pytest.importorskip("rtde_receive")
    host = _free_loopback_host_with_port(30004)
    with pytest.raises(RobotConnectionError, match="Could not connect"):
        construct_with_timeout("rtde_receive", "RTDEReceiveInterface", host, 125.0, 60.0)


def test_silent_peer_fails_the_handshake_probe(silent_peer):
    pytest.importorskip("rtde_control")
    with pytest.raises(RobotConnectionError, match="no RTDE answer within 0.5 s"):
        URRtdeArm(host=silent_peer, gripper=False, connect_timeout_s=0.5)


def test_silent_peer_constructor_times_out(silent_peer):
    """ur-rtde's own constructor blocks on a silent peer; construct_with_timeout turns it into an error."""
    pytest.importorskip("rtde_receive")
    with pytest.raises(RobotConnectionError, match="no answer within 3.0 s"):
        construct_with_timeout("rtde_receive", "RTDEReceiveInterface", silent_peer, 125.0, 3.0)


def test_probe_refused_and_silent_without_ur_rtde(silent_peer):
    """The probe itself needs no ur-rtde (runs in the core-only venv too)."""
    host = _free_loopback_host_with_port(30004)
    with pytest.raises(RobotConnectionError, match="refused"):
        probe_rtde(host, 1.0)
    with pytest.raises(RobotConnectionError, match="no RTDE answer"):
        probe_rtde(silent_peer, 0.3)
