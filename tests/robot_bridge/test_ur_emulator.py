"""The real ur-rtde 1.6.5 against a UR controller emulator on loopback (``ur_emulator.py``), one
test per fault: what the arm was sent, that nothing moved it after the fault, that servoStop and
stopScript reach the controller where it can still take them, and that nothing hangs.

No timing bound is asserted (the tests hold at any load); the measured figures (how soon a
fault was noticed, how long close took) are printed with ``-s``.  The generous waits only bound
a hang."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rtde_control")
pytest.importorskip("rtde_receive")

from ur_emulator import EmulatorPortBusy, EmulatorProcess  # noqa: E402

from skillmemo.robot_bridge.faults import ArmFault  # noqa: E402
from skillmemo.robot_bridge.safety import SafetyLimits  # noqa: E402
from skillmemo.robot_bridge.servo import ServoLoop  # noqa: E402
from skillmemo.robot_bridge.ur_rtde import RobotConnectionError, URRtdeArm  # noqa: E402

HANG = 60.0  # s: only bounds a hang
# the emulator is a Python process that a loaded machine can delay by tens of ms, which a real
# controller never is: the tests that do not measure the silence bound allow it 0.5 s
LATE_OK = {"data_timeout_s": 0.5}


def start_emulator(**kw) -> EmulatorProcess:
    emu = EmulatorProcess(**kw)
    try:
        emu.start()
    except EmulatorPortBusy as e:
        pytest.skip(str(e))
    return emu


@pytest.fixture
def emu(request):
    e = start_emulator(**getattr(request, "param", {}))
    yield e
    e.close()


def _wait(pred, timeout=HANG) -> bool:
    t_end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > t_end:
            return False
        time.sleep(0.002)
    return True


class Run:
    """A URRtdeArm on the emulator and a servo loop moving it toward a goal."""

    def __init__(self, emu, **arm_kw):
        self.emu = emu
        self.arm = URRtdeArm(emu.host, 125.0, **{"gripper": False, **LATE_OK, **arm_kw})
        self.loop = ServoLoop(self.arm, SafetyLimits(), hold_after_s=5.0, stop_after_s=30.0)
        self.loop.start()
        goal = self.loop.latest_state().tcp_pose.copy()
        goal[0] += 0.05
        self.loop.set_target(goal)
        assert _wait(lambda: self.loop.stats.sent >= 30 or not self.loop.running)

    def inject(self, fault: str) -> float:
        t = time.monotonic()
        self.emu.call(fault)
        return t

    def events(self):
        return self.emu.events

    def wait_stopped(self) -> None:
        assert _wait(lambda: not self.loop.running), "the servo loop did not stop"

    def close(self) -> float:
        self.loop.close()
        t = time.monotonic()
        self.arm.close()
        return time.monotonic() - t

    def servols_taken(self) -> int:
        return self.emu.taken.count("servoL")


def _nothing_moved_after(sent_after: list[str]) -> None:
    """After the fault's event: possibly a few servoL already in flight, then no servoL once a stop was sent."""
    if "servoStop" in sent_after:
        first_stop = sent_after.index("servoStop")
        assert "servoL" not in sent_after[first_stop:], sent_after


def test_a_normal_run_ends_in_servo_stop_then_stop_script(emu):
    run = Run(emu)
    time.sleep(0.3)
    assert run.loop.running and not run.loop.fault
    t_close = run.close()
    print(f"\nnormal: rate {run.loop.stats.rate_hz:.1f} Hz, close {t_close * 1e3:.0f} ms, report {run.arm.close_report}")
    assert emu.last_commands(2) == ["servoStop", "stopScript"]
    assert run.loop.stats.sent == run.servols_taken() and run.loop.stats.refused == 0
    assert run.arm.close_report["abandoned"] == [] and run.arm.close_report["disconnect"] is True
    assert emu.kicks >= run.loop.stats.sent  # a kick every cycle


def test_program_stopped_on_the_pendant_is_noticed_and_nothing_more_is_sent(emu):
    run = Run(emu)
    t0 = run.inject("stop_program")
    run.wait_stopped()
    print(f"\nprogram stopped: noticed after {(run.loop.t_fault - t0) * 1e3:.1f} ms: {run.loop.fault}")
    assert run.loop.fault.startswith("program_stopped")
    run.close()
    after = emu.sent_after("program stopped on the pendant")
    _nothing_moved_after(after)
    # "sent" counts what the controller took (issue 29: 1,254 counted against 344 that arrived),
    # besides the few ur-rtde still sent before the loop saw the stop (its cached state said running)
    assert run.loop.stats.sent == run.servols_taken() + after.count("servoL")
    # ur-rtde itself refuses servoStop/stopScript to a stopped program: asked, not sent
    assert run.arm.close_report["servoStop"] is False and run.loop.stop_taken is False


def test_protective_stop_mid_run_stops_the_arm(emu):
    run = Run(emu)
    t0 = run.inject("protective_stop")
    run.wait_stopped()
    print(f"\nprotective stop: noticed after {(run.loop.t_fault - t0) * 1e3:.1f} ms")
    assert run.loop.fault.split(":")[0] == "protective_stop"  # from the bits, or the refusal they caused
    run.close()
    after = emu.sent_after("protective stop")
    assert "servoStop" in after  # the loop's own stop reached the controller
    _nothing_moved_after(after)
    assert emu.last_commands(1) == ["servoStop"] or emu.last_commands(2) == ["servoStop", "stopScript"]


def test_emergency_stop_mid_run_stops_the_loop(emu):
    run = Run(emu)
    run.inject("emergency_stop")
    run.wait_stopped()
    assert run.loop.fault.split(":")[0] == "emergency_stop"
    run.close()
    after = emu.sent_after("emergency stop")
    _nothing_moved_after(after)
    assert run.loop.stats.sent == run.servols_taken() + after.count("servoL")


# A silent controller leaves ur-rtde threads behind (an abandoned interface still waiting on
# it), which spin for seconds: the test runs in a child process, so that they end with it and
# load nobody else's test.  (A control script that never starts, which leaves a half-built
# interface alike, is test_robot_cli_faults.py's test_script_that_never_starts_is_exit_4.)
ISOLATED = textwrap.dedent("""
    import json, sys, time
    sys.path[:0] = [sys.argv[1]]
    from test_ur_emulator import Run
    from ur_emulator import EmulatorProcess
    out = {}
    emu = EmulatorProcess(**json.loads(sys.argv[2]))
    emu.start()
    try:
        run = Run(emu, data_timeout_s=None)  # the default bound, measured
        t0 = run.inject("go_silent")
        run.wait_stopped()
        out["noticed_s"] = run.loop.t_fault - t0
        out["fault"] = run.loop.fault
        out["close_s"] = run.close()
        out["report"] = run.arm.close_report
        out["data_timeout_s"] = run.arm.data_timeout_s
        out["after"] = emu.sent_after("silent")
    finally:
        emu.close()
    print("RESULT " + json.dumps(out), flush=True)
    import os
    os._exit(0)  # the abandoned interfaces' threads end with the process
""")


def _isolated(**emu_kw) -> dict:
    p = subprocess.run([sys.executable, "-c", ISOLATED, str(Path(__file__).parent), json.dumps(emu_kw)],
                       capture_output=True, text=True, timeout=300)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    assert p.returncode == 0 and lines, p.stdout[-2000:] + p.stderr[-3000:]
    return json.loads(lines[-1][len("RESULT "):])


def test_controller_that_goes_silent_is_noticed_and_close_has_a_deadline():
    r = _isolated()
    bound = 2 / 125.0 + r["data_timeout_s"]
    print(f"\nsilent controller: noticed after {r['noticed_s'] * 1e3:.1f} ms (bound {bound * 1e3:.0f} ms at no load), "
          f"close {r['close_s']:.2f} s, report {r['report']}")
    assert r["fault"].startswith("controller_silent")
    assert r["report"]["abandoned"] and r["report"]["disconnect"] is False  # given up on, and said so
    after = r["after"]
    assert after[-2:] == ["servoStop", "stopScript"], after[-6:]  # sent, though nobody answers them
    _nothing_moved_after(after)


@pytest.mark.parametrize("emu", [{"remote_control": False}], indirect=True)
def test_pendant_not_in_remote_control_is_an_arm_fault(emu):
    with pytest.raises(ArmFault, match="remote_control") as err:
        URRtdeArm(emu.host, 125.0, gripper=False)
    assert "Remote Control" in err.value.detail and emu.scripts == []


def test_handshake_then_silence_is_a_connection_error(emu):
    emu.go_silent()
    with pytest.raises(RobotConnectionError, match="no RTDE answer"):
        URRtdeArm(emu.host, 125.0, gripper=False, connect_timeout_s=0.5)


def test_garbage_from_the_controller_is_a_connection_error(emu):
    emu.set("garbage", True)
    with pytest.raises(RobotConnectionError, match="handshake refused|closed the connection"):
        URRtdeArm(emu.host, 125.0, gripper=False, connect_timeout_s=0.5)


@pytest.mark.parametrize("emu", [{"gripper_delay_s": 0.005}], indirect=True)
def test_a_slow_gripper_does_not_hold_up_the_servo_loop(emu):
    run = Run(emu, gripper=True)
    n0 = run.loop.stats.cycles
    for i in range(12):  # open, close, open ... while the loop servos
        run.loop.set_target(run.loop.latest_state().tcp_pose, 0.085 * (i % 2))
        time.sleep(0.05)
    assert _wait(lambda: run.arm._gripper.moves >= 3)
    assert run.loop.running and not run.loop.fault
    cycles = run.loop.stats.cycles - n0
    run.close()
    print(f"\nslow gripper: {cycles} cycles, {run.loop.stats.overruns} overruns, "
          f"largest gap between kicks {emu.max_kick_gap() * 1e3:.1f} ms, rate {run.loop.stats.rate_hz:.1f} Hz")
    assert emu.last_commands(2) == ["servoStop", "stopScript"]


def test_a_stalled_gripper_is_a_fault_the_servo_loop_outlives(emu):
    run = Run(emu, gripper=True, gripper_timeout_s=3.0)
    emu.stall_gripper()
    run.loop.set_target(run.loop.latest_state().tcp_pose, 0.0)  # close: the gripper thread blocks on it
    n0 = run.loop.stats.cycles
    assert _wait(lambda: run.loop.stats.cycles >= n0 + 50 or not run.loop.running)
    assert run.loop.running, run.loop.fault  # 50 cycles while the gripper said nothing
    run.wait_stopped()
    assert run.loop.fault.startswith("gripper")
    run.close()
    _nothing_moved_after(emu.sent)
    assert emu.last_commands(2) == ["servoStop", "stopScript"]


def test_send_counts_only_what_the_controller_took_and_the_cap_holds(emu):
    """Hostile targets at full speed: the commands that arrived stay within the acceleration cap."""
    run = Run(emu)
    rng = np.random.default_rng(0)
    base = run.loop.latest_state().tcp_pose.copy()
    for _ in range(40):
        t = base.copy()
        t[:3] += rng.uniform(-2.0, 2.0, 3)
        run.loop.set_target(t)
        time.sleep(0.02)
    run.close()
    assert run.loop.stats.sent == run.servols_taken()
    assert run.loop.filter.counts["acc_overridden"] == 0 and run.loop.stats.outside_limits == 0
