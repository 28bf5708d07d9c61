"""The Robotiq 2F-85 driver against a stand-in for the URCap's socket protocol on loopback
(SET -> ack, GET -> '<VAR> <value>'), alone and driven by the servo loop through URRtdeArm."""

import socket
import threading
import time

import numpy as np
import pytest

from skillmemo.robot_bridge.gripper import GripperError, RobotiqGripper
from skillmemo.robot_bridge.safety import SafetyLimits
from skillmemo.robot_bridge.servo import ServoLoop


class FakeURCap:
    """Answers the URCap's ASCII protocol; POS follows the last SET POS at once."""

    def __init__(self, silent_after: int | None = None):
        self.vars = {"ACT": 0, "GTO": 0, "POS": 0, "SPE": 0, "FOR": 0, "STA": 0}
        self.lines: list[str] = []
        self.silent_after = silent_after
        self.srv = socket.socket()
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(2)
        self.port = self.srv.getsockname()[1]
        self._t = threading.Thread(target=self._serve, daemon=True)
        self._t.start()

    def _serve(self):
        try:
            conn, _ = self.srv.accept()
        except OSError:
            return
        buf = b""
        with conn:
            while True:
                try:
                    data = conn.recv(256)
                except OSError:
                    return
                if not data:
                    return
                buf += data
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    self.lines.append(line.decode())
                    if self.silent_after is not None and len(self.lines) > self.silent_after:
                        continue
                    parts = line.decode().split()
                    if parts[0] == "SET":
                        self.vars[parts[1]] = int(parts[2])
                        if parts[1] == "ACT" and int(parts[2]) == 1:
                            self.vars["STA"] = 3
                        conn.sendall(b"ack\n")
                    else:
                        conn.sendall(f"{parts[1]} {self.vars[parts[1]]}\n".encode())

    def close(self):
        self.srv.close()


def test_activate_move_and_read():
    cap = FakeURCap()
    g = RobotiqGripper("127.0.0.1", cap.port, poll_s=0.0)
    try:
        g.activate()
        g.move(0.0, speed=0.5, force=1.0)  # close
        assert cap.vars["POS"] == 255 and cap.vars["SPE"] == 128 and cap.vars["FOR"] == 255 and cap.vars["GTO"] == 1
        assert g.opening() == pytest.approx(0.0)
        g.move(1.0)
        assert g.opening() == pytest.approx(0.085)
    finally:
        g.close()
        cap.close()
    assert cap.lines[:2] == ["GET STA", "SET ACT 1"]


def test_silent_urcap_is_a_clear_error():
    cap = FakeURCap(silent_after=0)
    g = RobotiqGripper("127.0.0.1", cap.port, timeout=0.3)
    try:
        with pytest.raises(GripperError, match="no answer to 'GET STA'"):
            g.activate()
    finally:
        g.close()
        cap.close()


def test_no_urcap_is_a_clear_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(GripperError, match="Robotiq URCap"):
        RobotiqGripper("127.0.0.1", port)


def test_servo_loop_drives_the_gripper_through_the_arm():
    from test_ur_rtde import FakeControl, FakeReceive

    from skillmemo.robot_bridge.ur_rtde import URRtdeArm

    cap = FakeURCap()
    r = FakeReceive()
    arm = URRtdeArm(host="127.0.0.1", gripper_port=cap.port, interfaces=(FakeControl(r), r))
    loop = ServoLoop(arm, SafetyLimits(), hold_after_s=5.0, stop_after_s=10.0)
    loop.start()
    try:
        loop.set_target(np.asarray(r.pose), gripper_opening=0.0)
        t_end = time.monotonic() + 30
        while cap.vars["POS"] != 255 and time.monotonic() < t_end:
            time.sleep(0.01)
        t_end = time.monotonic() + 30
        while loop.latest_state().gripper_opening > 1e-9 and time.monotonic() < t_end:
            time.sleep(0.01)
    finally:
        loop.close()
        arm.close()
        cap.close()
    assert cap.vars["POS"] == 255 and loop.latest_state().gripper_opening == pytest.approx(0.0)
