"""The Robotiq 2F-85 through its URCap's socket interface on the UR controller (port 63352).

The Robotiq Grippers URCap, installed and active on the controller, listens on TCP 63352 for
ASCII commands, one per line: ``SET <VAR> <value>`` answers ``ack``, ``GET <VAR>`` answers
``<VAR> <value>``.  Variables used here: ``ACT`` (1 activates), ``GTO`` (1 go to the
requested position), ``POS`` (0 open .. 255 closed), ``SPE`` and ``FOR`` (0-255 speed and
force), ``STA`` (3 = activated).  Every call has the socket's timeout; a missing answer is a
``GripperError`` naming the command.

Opening in metres is mapped linearly onto POS (0.085 m at 0, 0 m at 255).  The real fingers'
calibrated range is a little narrower, so the reading is approximate to a few millimetres;
``opening()`` is polled at most every ``poll_s`` and cached.

:class:`GripperWorker` runs all of a gripper's I/O on its own thread: the servo loop hands it a
target (``request``, returns at once) and reads the last opening it polled (``opening``), so a
slow or stalled gripper never delays the servo loop or its watchdog kicks.  Each exchange has
the socket's deadline; one that fails, or no answer for ``deadline_s`` plus a poll period, sets
``fault`` (the arm then reports ArmFault("gripper") and the episode ends with the arm stopped).

Example (a controller at 192.168.1.10 with the URCap)::

    g = RobotiqGripper("192.168.1.10")
    g.activate(); g.move(0.5); print(g.opening()); g.close()
"""

from __future__ import annotations

import socket
import threading
import time

MAX_OPENING = 0.085  # m


class GripperError(ConnectionError):
    """The gripper's URCap socket did not answer as expected."""


class RobotiqGripper:
    def __init__(self, host: str, port: int = 63352, timeout: float = 1.0, poll_s: float = 0.05):
        self.host, self.port, self.poll_s = host, port, poll_s
        try:
            self._sock = socket.create_connection((host, port), timeout=timeout)
        except OSError as e:
            raise GripperError(f"Robotiq URCap socket {host}:{port}: {e} (is the Robotiq URCap installed and the gripper connected?)") from None
        self._sock.settimeout(timeout)
        self._lock = threading.Lock()
        self._opening = MAX_OPENING
        self._t_read = 0.0

    def _cmd(self, line: str) -> str:
        with self._lock:
            try:
                self._sock.sendall((line + "\n").encode())
                data = b""
                while not data.endswith(b"\n"):
                    chunk = self._sock.recv(64)
                    if not chunk:
                        raise GripperError(f"Robotiq URCap closed the socket after {line!r}")
                    data += chunk
            except (socket.timeout, TimeoutError):
                raise GripperError(f"Robotiq URCap: no answer to {line!r} within {self._sock.gettimeout()} s") from None
        return data.decode().strip()

    def _set(self, **vals: int) -> None:
        for k, v in vals.items():
            ans = self._cmd(f"SET {k} {int(v)}")
            if ans != "ack":
                raise GripperError(f"Robotiq URCap: SET {k} {v} answered {ans!r}")

    def _get(self, var: str) -> int:
        ans = self._cmd(f"GET {var}")
        parts = ans.split()
        if len(parts) != 2 or parts[0] != var or not parts[1].lstrip("-").isdigit():
            raise GripperError(f"Robotiq URCap: GET {var} answered {ans!r}")
        return int(parts[1])

    def activate(self, timeout: float = 5.0) -> None:
        if self._get("STA") == 3:
            return
        self._set(ACT=1)
        t_end = time.monotonic() + timeout
        while self._get("STA") != 3:
            if time.monotonic() > t_end:
                raise GripperError(f"Robotiq gripper not activated within {timeout} s")
            time.sleep(0.05)

    def move(self, fraction_open: float, speed: float = 1.0, force: float = 0.5) -> None:
        """Go to ``fraction_open`` (1 open, 0 closed) with speed and force in [0, 1]."""
        clip = (lambda x: min(1.0, max(0.0, float(x))))
        self._set(POS=round((1.0 - clip(fraction_open)) * 255), SPE=round(clip(speed) * 255),
                  FOR=round(clip(force) * 255), GTO=1)

    def read_opening(self) -> float:
        """Finger opening (m), read now."""
        self._opening = (1.0 - self._get("POS") / 255.0) * MAX_OPENING
        self._t_read = time.monotonic()
        return self._opening

    def opening(self) -> float:
        """Finger opening (m), read at most every poll_s."""
        if time.monotonic() - self._t_read >= self.poll_s:
            self.read_opening()
        return self._opening

    def close(self) -> None:
        self._sock.close()


class GripperWorker:
    """A gripper's I/O on its own thread (see the module docstring); ``gripper`` needs ``move``,
    ``read_opening`` and ``close``."""

    def __init__(self, gripper, poll_s: float = 0.05, deadline_s: float = 1.0):
        self.gripper, self.poll_s, self.deadline_s = gripper, float(poll_s), float(deadline_s)
        self.fault = ""
        self.moves = 0
        self._opening = MAX_OPENING
        self._target: tuple | None = None
        self._closed = False
        self._cv = threading.Condition()
        self._t_ok = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="gripper-io", daemon=True)
        self._thread.start()

    def request(self, fraction_open: float, speed: float = 1.0, force: float = 0.5) -> None:
        with self._cv:
            self._target = (fraction_open, speed, force)
            self._cv.notify()

    def opening(self) -> float:
        """The last opening read (m); sets ``fault`` when the thread has not heard from the gripper in time."""
        if not self.fault and time.monotonic() - self._t_ok > self.deadline_s + self.poll_s:
            self.fault = f"no answer from the gripper for {time.monotonic() - self._t_ok:.1f} s (deadline {self.deadline_s:g} s)"
        return self._opening

    def _run(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._target is not None or self._closed, timeout=self.poll_s)
                if self._closed:
                    return
                target, self._target = self._target, None
            try:
                if target is not None:
                    self.gripper.move(*target)
                    self.moves += 1
                else:
                    self._opening = float(self.gripper.read_opening())
                self._t_ok = time.monotonic()
            except (GripperError, OSError) as e:
                self.fault = str(e)
                return

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify()
        try:
            self.gripper.close()  # also wakes a thread blocked on the socket
        finally:
            self._thread.join(self.deadline_s + 1.0)
