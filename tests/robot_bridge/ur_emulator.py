"""A UR e-series controller emulator that the real ur-rtde 1.6.5 connects to on loopback.

A test peer, not a product: it speaks just enough of the controller's side for
``rtde_control.RTDEControlInterface`` and ``rtde_receive.RTDEReceiveInterface`` to connect, upload
their control script and servo, and it lets a test inject the faults a lab meets.  Written from
ur-rtde's source (``src/rtde.cpp``, ``src/rtde_control_interface.cpp``, ``src/dashboard_client.cpp``,
``scripts/rtde_control.script``); no code of it is used.

ur-rtde hard-codes its ports (RTDE 30004, dashboard 29999, script 30003; the Robotiq URCap is
63352, and 30001 is the primary port), so each emulator takes a loopback address of its own,
127.0.k.k, where all five are free (:class:`EmulatorProcess` picks one; ``host=`` names one,
and a port held there is an :class:`EmulatorPortBusy` naming it).  An address of its own also
keeps an abandoned ur-rtde interface of an earlier test, which reconnects on its own, away
from the next test's controller.  (ur-rtde skips its remote-control check only for
127.0.0.1; this emulator answers that it is in remote control.)

What it speaks::

    RTDE v2 (30004), per connection      header >HB (size incl. header, type)
      'V' request protocol version       -> 'V' accepted=1 (version 2 only)
      'v' controller version             -> 5.11.1.108318 (e-series)
      'O' output setup (freq, names)     -> 'O' recipe id + types ("NOT_FOUND" for names it lacks)
      'I' input setup (names)            -> 'I' recipe id (1, 2, ... in order) + types
      'S' start / 'P' pause              -> success=1; after 'S' data packages at ``rate_hz``
      'U' data package (recipe id, ...)  -> the input registers; the control script reacts at once
    dashboard (29999)                    a welcome line, then one answer line per command line
    script (30003)                       a whole "def ...():" .. "end" program starts the control script
    Robotiq URCap (63352)                SET/GET of ACT, GTO, POS, SPE, FOR, STA

The control script's register protocol (ur-rtde's rtde_control.script)::

    input_int_register_0   the command (0 idle; 24 servoL, 16 servoStop, 35 setWatchdog, 255 stopScript, ...)
    output_int_register_0  1 ready for a command, 2 done with it
    real-time commands (servoL, servoJ, speedL, ..., and a watchdog kick, which is 0 on recipe 11)
        run and leave 1; others run once, answer 2, and wait for the clear (0) to answer 1 again;
        255 ends the script (runtime_state STOPPED)
    setWatchdog(f): the register must be written at least every watchdog_grace/f s, or the
        program stops (a real controller allows 1/f; the grace, 25 by default, 0.5 s at 50 Hz,
        keeps a test on a loaded machine from tripping it by a late Python thread, while still
        stopping a client whose kicks stopped)

This emulator is a Python process: on a loaded machine its data packages can come tens of ms
late, which a real controller's never do, so the tests that do not measure the silence bound
give the arm ``data_timeout_s=0.5``.

Faults a test injects: ``remote_control=False`` (the pendant in local mode), :meth:`stop_program` (the pendant's stop button), :meth:`protective_stop`,
:meth:`emergency_stop`, :meth:`go_silent` (no more data packages; TCP stays open; new connections
are accepted and never answered), ``script_starts=False`` (the upload is taken and the script never
runs), ``garbage=True`` (RTDE answers garbage), and the gripper's ``gripper_delay_s`` /
:meth:`stall_gripper`.

What the arm was sent is recorded: :attr:`sent` lists every command data package by name in
arrival order (``servoL``, ``kickWatchdog``, ``servoStop``, ``stopScript``, ``setWatchdog``, ...),
:attr:`taken` the ones the running script executed, with the watchdog and the program events
in :attr:`events`.
"""

from __future__ import annotations

import contextlib
import math
import re
import socket
import struct
import threading
import time
from collections import Counter

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT, PRIMARY_PORT, GRIPPER_PORT = 30004, 29999, 30003, 30001, 63352
PORTS = (RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT, PRIMARY_PORT, GRIPPER_PORT)

# runtime_state, robot_mode, safety_mode values (UR's RTDE guide)
STOPPED, PLAYING, PAUSED = 1, 2, 4
ROBOT_MODE_RUNNING, ROBOT_MODE_IDLE = 7, 5
SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP, SAFETY_ROBOT_EMERGENCY_STOP = 1, 3, 7
BIT_NORMAL, BIT_PROTECTIVE_STOP, BIT_ROBOT_EMERGENCY_STOP = 0, 2, 6

COMMAND_NAMES = {0: "noCmd", 1: "moveJ", 3: "moveL", 9: "speedJ", 10: "speedL", 11: "servoJ", 12: "servoC",
                 15: "speedStop", 16: "servoStop", 24: "servoL", 33: "stopL", 34: "stopJ", 35: "setWatchdog",
                 255: "stopScript"}
REALTIME = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58}
WATCHDOG_RECIPE = 11  # ur-rtde's kickWatchdog: a NO_CMD on this recipe

_V3 = {"actual_tool_accelerometer", "payload_cog", "elbow_position", "elbow_velocity"}
_DOUBLES = {"timestamp", "actual_execution_time", "speed_scaling", "target_speed_fraction", "actual_momentum",
            "actual_main_voltage", "actual_robot_voltage", "actual_robot_current", "standard_analog_input0",
            "standard_analog_input1", "standard_analog_output0", "standard_analog_output1", "payload",
            "tool_analog_input0", "tool_analog_input1", "tool_output_voltage", "tool_output_current",
            "tool_temperature", "io_current"}
_INT32 = {"robot_mode", "safety_mode", "tool_mode", "tool_output_voltage_int"}
_UINT32 = {"runtime_state", "robot_status_bits", "safety_status_bits", "output_bit_registers0_to_31",
           "output_bit_registers32_to_63", "analog_io_types", "tool_analog_input_types"}
_UINT64 = {"actual_digital_input_bits", "actual_digital_output_bits"}
_PACK = {"DOUBLE": "d", "VECTOR3D": "3d", "VECTOR6D": "6d", "INT32": "i", "UINT32": "I", "UINT64": "Q",
         "VECTOR6INT32": "6i", "UINT8": "B", "BOOL": "?"}


def output_type(name: str) -> str:
    """The RTDE type of an output variable, "NOT_FOUND" for one this emulator does not have."""
    if name in _DOUBLES or name.startswith("output_double_register_"):
        return "DOUBLE"
    if name in _INT32 or name.startswith("output_int_register_"):
        return "INT32"
    if name in _UINT32:
        return "UINT32"
    if name in _UINT64:
        return "UINT64"
    if name == "joint_mode":
        return "VECTOR6INT32"
    if name in _V3:
        return "VECTOR3D"
    if name.startswith(("actual_", "target_", "joint_", "ft_raw_wrench", "payload_inertia")):
        return "VECTOR6D"
    return "NOT_FOUND"


def input_type(name: str) -> str:
    if name.startswith("input_int_register_"):
        return "INT32"
    if name.startswith("input_double_register_"):
        return "DOUBLE"
    if name == "external_force_torque":
        return "VECTOR6D"
    if name.startswith("input_bit_register"):
        return "BOOL"
    return "NOT_FOUND"


class EmulatorPortBusy(RuntimeError):
    """A port the emulator needs is held by another process."""


def _listen(port: int, host: str = "127.0.0.1") -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        s.bind((host, port))
    except OSError as e:
        s.close()
        raise EmulatorPortBusy(f"UR emulator: {host}:{port} is in use ({e}); ur-rtde hard-codes its ports, so "
                               "nothing else (URSim, another emulator) may listen there on 30004/29999/30003/30001/63352") from None
    s.listen(8)
    s.settimeout(0.2)
    return s


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    buf = b""
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


class _RTDEConn:
    """One RTDE client connection: its recipes, its start state, its reader thread."""

    def __init__(self, emu: "URControllerEmulator", sock: socket.socket):
        self.emu, self.sock = emu, sock
        self.outputs: list[str] = []
        self.out_fmt: struct.Struct | None = None
        self.inputs: dict[int, list[str]] = {}
        self.started = False
        self.send_lock = threading.Lock()
        self.alive = True
        self.is_control = False
        threading.Thread(target=self._read, name="emu-rtde-conn", daemon=True).start()

    def send(self, kind: int, payload: bytes = b"") -> None:
        with self.send_lock:
            try:
                self.sock.sendall(struct.pack(">HB", 3 + len(payload), kind) + payload)
            except OSError:
                self.alive = False

    def _read(self) -> None:
        emu = self.emu
        try:
            while self.alive and not emu._closed:
                head = _recv_exact(self.sock, 3)
                if head is None:
                    break
                size, kind = struct.unpack(">HB", head)
                body = _recv_exact(self.sock, size - 3) if size > 3 else b""
                if body is None:
                    break
                if emu.silent:  # a hung controller reads and says nothing (what arrived is still recorded)
                    if kind == ord("U"):
                        self._handle(kind, body, record_only=True)
                    continue
                if emu.garbage:
                    with self.send_lock:
                        self.sock.sendall(b"\xff\xfe garbage \x00" * 4)
                    continue
                self._handle(kind, body)
        except OSError:
            pass
        finally:
            self.alive = False
            with contextlib.suppress(OSError):
                self.sock.close()

    def _handle(self, kind: int, body: bytes, record_only: bool = False) -> None:
        emu = self.emu
        if kind == ord("V"):
            (version,) = struct.unpack(">H", body[:2])
            self.send(kind, struct.pack(">B", 1 if version == 2 else 0))
        elif kind == ord("v"):
            self.send(kind, struct.pack(">IIII", *emu.controller_version))
        elif kind == ord("O"):
            (_freq,) = struct.unpack(">d", body[:8])
            self.outputs = [n for n in body[8:].decode().split(",") if n]
            types = [output_type(n) for n in self.outputs]
            missing = [n for n, t in zip(self.outputs, types) if t == "NOT_FOUND"]
            if missing:
                emu.unknown_outputs.update(missing)
            else:
                self.out_types = types
                self.out_fmt = struct.Struct(">B" + "".join(_PACK[t] for t in types))
            self.send(kind, struct.pack(">B", 1) + ",".join(types).encode())
        elif kind == ord("I"):
            names = [n for n in body.decode().split(",") if n]
            rid = len(self.inputs) + 1
            self.inputs[rid] = names
            self.is_control = True
            self.send(kind, struct.pack(">B", rid) + ",".join(input_type(n) for n in names).encode())
        elif kind == ord("S"):
            self.started = self.out_fmt is not None
            self.send(kind, struct.pack(">B", 1 if self.started else 0))
        elif kind == ord("P"):
            self.started = False
            self.send(kind, struct.pack(">B", 1))
        elif kind == ord("U"):
            rid = body[0]
            names = self.inputs.get(rid)
            if names is None:
                return
            fmt = ">" + "".join(_PACK[input_type(n)] for n in names)
            vals = struct.unpack(fmt, body[1:1 + struct.calcsize(fmt)])
            flat, i = {}, 0
            for n in names:
                if input_type(n) == "VECTOR6D":
                    flat[n] = vals[i:i + 6]
                    i += 6
                else:
                    flat[n] = vals[i]
                    i += 1
            emu._on_inputs(rid, flat, record_only)

    def package(self, values: dict) -> bytes | None:
        if self.out_fmt is None:
            return None
        flat = []
        for n, t in zip(self.outputs, self.out_types):
            width = int(_PACK[t][0]) if _PACK[t][0].isdigit() else 1
            v = values.get(n, [0] * width if width > 1 else 0)
            if width > 1:
                flat.extend(v)
            else:
                flat.append(v)
        return self.out_fmt.pack(1, *flat)


class URControllerEmulator:
    """See the module docstring.  ``with URControllerEmulator() as emu:`` binds, serves and closes."""

    def __init__(self, *, rate_hz: float = 500.0, pose=(0.45, 0.0, 0.25, math.pi, 0.0, 0.0),
                 script_starts: bool = True, gripper: bool = True, gripper_delay_s: float = 0.0,
                 watchdog_grace: float = 25.0, remote_control: bool = True, host: str = "127.0.0.1"):
        self.host, self.rate_hz = host, float(rate_hz)
        self.controller_version = (5, 11, 1, 108318)
        self.script_starts = script_starts
        self.watchdog_grace = float(watchdog_grace)
        self.remote_control = remote_control
        self.gripper_enabled, self.gripper_delay_s = gripper, float(gripper_delay_s)
        self.gripper_stalled = False
        self.lock = threading.RLock()
        self.tcp_pose = list(pose)
        self.q = [0.0, -1.7, 1.9, -1.77, -1.57, 0.0]
        self.runtime_state = STOPPED
        self.robot_mode = ROBOT_MODE_RUNNING
        self.safety_mode = SAFETY_NORMAL
        self.safety_bits = 1 << BIT_NORMAL
        self.script_running = False
        self.executing = False
        self.out_int = [0] * 48
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.watchdog_hz = 0.0
        self.t_watchdog = 0.0
        self.silent = False
        self.garbage = False
        self.sent: list[str] = []
        self.taken: list[str] = []
        self.events: list[tuple[float, str]] = []
        self.kicks = 0
        self.kick_times: list[float] = []
        self.unknown_outputs: set[str] = set()
        self.dashboard_log: list[str] = []
        self.gripper_pos = 0  # 0 open .. 255 closed
        self.gripper_log: list[str] = []
        self.scripts: list[str] = []
        self._conns: list[_RTDEConn] = []
        self._socks: list[socket.socket] = []
        self._closed = False
        self._t0 = time.monotonic()

    # ------------------------------------------------------------------ life cycle
    def __enter__(self) -> "URControllerEmulator":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self) -> None:
        try:
            for port, serve in ((RTDE_PORT, self._serve_rtde), (DASHBOARD_PORT, self._serve_dashboard),
                                (SCRIPT_PORT, self._serve_script), (PRIMARY_PORT, self._serve_primary),
                                (GRIPPER_PORT, self._serve_gripper)):
                if port == GRIPPER_PORT and not self.gripper_enabled:
                    continue
                s = _listen(port, self.host)
                self._socks.append(s)
                threading.Thread(target=self._accept, args=(s, serve), name=f"emu-{port}", daemon=True).start()
        except BaseException:
            self.close()
            raise
        threading.Thread(target=self._tick, name="emu-tick", daemon=True).start()

    def close(self) -> None:
        self._closed = True
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.close()
        for c in list(self._conns):
            c.alive = False
            with contextlib.suppress(OSError):
                c.sock.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                c.sock.close()

    def _accept(self, lsock: socket.socket, serve) -> None:
        while not self._closed:
            try:
                sock, _ = lsock.accept()
            except (socket.timeout, TimeoutError):
                continue
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(None)
            threading.Thread(target=serve, args=(sock,), daemon=True).start()

    def _event(self, what: str) -> None:
        """(t, what, how many commands had been sent by then)."""
        self.events.append((time.monotonic() - self._t0, what, len(self.sent)))

    # ------------------------------------------------------------------ faults a test injects
    def stop_program(self) -> None:
        """The pendant's stop button: the control script ends, the arm stays where it is."""
        with self.lock:
            self._end_script("program stopped on the pendant")

    def protective_stop(self) -> None:
        """A protective stop: motion halts; the script stays loaded (ur-rtde then refuses commands)."""
        with self.lock:
            self.safety_mode = SAFETY_PROTECTIVE_STOP
            self.safety_bits = 1 << BIT_PROTECTIVE_STOP
            self._event("protective stop")

    def emergency_stop(self) -> None:
        with self.lock:
            self.safety_mode = SAFETY_ROBOT_EMERGENCY_STOP
            self.safety_bits = 1 << BIT_ROBOT_EMERGENCY_STOP
            self.robot_mode = ROBOT_MODE_IDLE
            self._end_script("emergency stop")

    def go_silent(self) -> None:
        """The controller stops sending data (and answers nothing more); TCP connections stay open."""
        self.silent = True
        self._event("silent")

    def stall_gripper(self) -> None:
        self.gripper_stalled = True

    def _end_script(self, why: str) -> None:
        if self.script_running:
            self._event(why)
        self.script_running = False
        self.runtime_state = STOPPED
        self.out_int[0] = 0

    # ------------------------------------------------------------------ what the arm was sent
    def counts(self) -> Counter:
        return Counter(self.sent)

    def last_commands(self, n: int = 2, *, skip=("kickWatchdog",)) -> list[str]:
        """The last ``n`` commands sent, kicks left out."""
        return [c for c in self.sent if c not in skip][-n:]

    def sent_after(self, event: str) -> list[str]:
        """The commands sent after the first event named ``event``."""
        for _t, what, n in self.events:
            if what == event:
                return self.sent[n:]
        raise KeyError(f"no event {event!r} in {self.events}")

    def max_kick_gap(self) -> float:
        k = self.kick_times
        return max((b - a for a, b in zip(k, k[1:])), default=0.0)

    def wait_for(self, pred, timeout: float = 30.0) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if pred():
                return True
            time.sleep(0.005)
        return bool(pred())

    # ------------------------------------------------------------------ the control script
    def _on_inputs(self, rid: int, vals: dict, record_only: bool = False) -> None:
        with self.lock:
            if record_only:
                cmd = int(vals.get("input_int_register_0", 0))
                if rid == WATCHDOG_RECIPE and cmd == 0:
                    self.sent.append("kickWatchdog")
                elif cmd != 0:
                    self.sent.append(COMMAND_NAMES.get(cmd, f"cmd{cmd}"))
                return
            for n, v in vals.items():
                if n.startswith("input_int_register_"):
                    self.in_int[int(n.rsplit("_", 1)[1]) % 48] = int(v)
                elif n.startswith("input_double_register_"):
                    self.in_double[int(n.rsplit("_", 1)[1]) % 48] = float(v)
            if "input_int_register_0" not in vals:
                return
            self.t_watchdog = time.monotonic()
            cmd = self.in_int[0]
            if rid == WATCHDOG_RECIPE and cmd == 0:
                self.kicks += 1
                self.kick_times.append(time.monotonic() - self._t0)
                self.sent.append("kickWatchdog")
            elif cmd != 0:
                self.sent.append(COMMAND_NAMES.get(cmd, f"cmd{cmd}"))
            if not self.script_running:
                return
            if cmd in REALTIME:
                self._process(cmd)
                self.out_int[0] = 1
            elif cmd == 0:
                self.executing = False
                self.out_int[0] = 1
            elif not self.executing:
                self.executing = True
                self._process(cmd)
                if self.script_running:
                    self.out_int[0] = 2

    def _process(self, cmd: int) -> None:
        name = COMMAND_NAMES.get(cmd, f"cmd{cmd}")
        self.taken.append(name)
        if cmd == 24 and self.safety_mode == SAFETY_NORMAL:  # servoL: the TCP follows at once
            self.tcp_pose = [self.in_double[i] for i in range(6)]
        elif cmd == 35:
            self.watchdog_hz = self.in_double[0]
            self.t_watchdog = time.monotonic()
        elif cmd == 255:
            self._end_script("stopScript")

    def _start_script(self, text: str) -> None:
        with self.lock:
            self.scripts.append(text)
            if not self.script_starts:
                self._event("script upload ignored")
                return
            self.script_running = True
            self.executing = False
            self.runtime_state = PLAYING
            self.out_int[0] = 1
            self.watchdog_hz = 0.0
            self._event("script started")

    # ------------------------------------------------------------------ servers
    def _values(self) -> dict:
        now = time.monotonic()
        v = {"timestamp": now - self._t0, "actual_q": self.q, "target_q": self.q, "actual_TCP_pose": self.tcp_pose,
             "target_TCP_pose": self.tcp_pose, "robot_mode": self.robot_mode, "safety_mode": self.safety_mode,
             "runtime_state": self.runtime_state, "safety_status_bits": self.safety_bits,
             "robot_status_bits": 0b11 if self.runtime_state == PLAYING else 0b01, "speed_scaling": 1.0,
             "target_speed_fraction": 1.0, "joint_mode": [253] * 6}
        for i in range(48):
            v[f"output_int_register_{i}"] = self.out_int[i]
        return v

    def _tick(self) -> None:
        period = 1.0 / self.rate_hz
        t_next = time.monotonic()
        while not self._closed:
            with self.lock:
                if (self.script_running and self.watchdog_hz > 0
                        and time.monotonic() - self.t_watchdog > self.watchdog_grace / self.watchdog_hz):
                    self._end_script(f"RTDE watchdog ({self.watchdog_hz:g} Hz) not kicked")
                values = self._values()
            if not self.silent:
                for c in list(self._conns):
                    if not c.alive:
                        self._conns.remove(c)
                    elif c.started:
                        pkg = c.package(values)
                        if pkg is not None:
                            c.send(ord("U"), pkg)
            t_next += period
            delay = t_next - time.monotonic()
            if delay < -0.05:
                t_next = time.monotonic()
            time.sleep(max(0.0, delay))

    def _serve_rtde(self, sock: socket.socket) -> None:
        if self.silent:
            self._hold_silent(sock)
            return
        self._conns.append(_RTDEConn(self, sock))

    def _hold_silent(self, sock: socket.socket) -> None:
        with contextlib.suppress(OSError):
            while not self._closed and sock.recv(4096):
                pass
        with contextlib.suppress(OSError):
            sock.close()

    def _lines(self, sock: socket.socket):
        buf = b""
        while not self._closed:
            try:
                chunk = sock.recv(4096)
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                yield line.decode(errors="replace").strip()

    def _serve_dashboard(self, sock: socket.socket) -> None:
        if self.silent:
            self._hold_silent(sock)
            return
        with contextlib.suppress(OSError):
            sock.sendall(b"Connected: Universal Robots Dashboard Server\n")
            for line in self._lines(sock):
                self.dashboard_log.append(line)
                low = line.lower()
                if self.silent:
                    continue
                if low == "polyscopeversion":
                    ans = "URSoftware 5.11.1.108318 (Mar 22 2021)"
                elif low == "get serial number":
                    ans = "20185500001"
                elif low == "is in remote control":
                    ans = "true" if self.remote_control else "false"
                elif low == "stop":
                    with self.lock:
                        self._end_script("dashboard stop")
                    ans = "Stopped"
                elif low == "programstate":
                    ans = "PLAYING <unnamed>" if self.runtime_state == PLAYING else "STOPPED <unnamed>"
                elif low == "robotmode":
                    ans = "Robotmode: RUNNING" if self.robot_mode == ROBOT_MODE_RUNNING else "Robotmode: IDLE"
                elif low == "safetystatus":
                    ans = "Safetystatus: NORMAL" if self.safety_mode == SAFETY_NORMAL else "Safetystatus: PROTECTIVE_STOP"
                elif low == "quit":
                    sock.sendall(b"Disconnected\n")
                    break
                else:
                    ans = f"could not understand: '{line}'"
                sock.sendall((ans + "\n").encode())
        with contextlib.suppress(OSError):
            sock.close()

    def _serve_script(self, sock: socket.socket) -> None:
        buf = ""
        with contextlib.suppress(OSError):
            while not self._closed:
                chunk = sock.recv(65536)
                if not chunk:
                    break
                buf += chunk.decode(errors="replace")
                m = re.search(r"^def \w+\(\):\n.*?^end\s*$", buf, re.S | re.M)
                if m:
                    self._start_script(m.group(0))
                    buf = buf[m.end():]
        with contextlib.suppress(OSError):
            sock.close()

    def _serve_primary(self, sock: socket.socket) -> None:
        self._hold_silent(sock)

    def _serve_gripper(self, sock: socket.socket) -> None:
        vars_ = {"ACT": 0, "GTO": 0, "POS": 0, "SPE": 0, "FOR": 0, "STA": 0}
        with contextlib.suppress(OSError):
            for line in self._lines(sock):
                if self.gripper_stalled:
                    continue
                if self.gripper_delay_s:
                    time.sleep(self.gripper_delay_s)
                parts = line.split()
                self.gripper_log.append(line)
                if len(parts) == 3 and parts[0] == "SET" and parts[1] in vars_:
                    vars_[parts[1]] = int(parts[2])
                    if parts[1] == "ACT" and int(parts[2]) == 1:
                        vars_["STA"] = 3
                    if parts[1] == "POS":
                        self.gripper_pos = int(parts[2])
                    ans = "ack"
                elif len(parts) == 2 and parts[0] == "GET" and parts[1] in vars_:
                    val = self.gripper_pos if parts[1] == "POS" else vars_[parts[1]]
                    ans = f"{parts[1]} {val}"
                else:
                    ans = "?"
                sock.sendall((ans + "\n").encode())
        with contextlib.suppress(OSError):
            sock.close()


# ---------------------------------------------------------------------- in its own process
# ur-rtde's constructors hold the GIL while they wait for the controller, so an emulator in the
# same interpreter as the client could never answer them: it runs in a child process, driven
# over a pipe.

def _candidate_hosts():
    import random

    ks = list(range(2, 250))
    random.shuffle(ks)
    return [f"127.0.{k}.{k}" for k in ks]


def _child(conn, kwargs: dict) -> None:
    hosts = [kwargs.pop("host")] if kwargs.get("host") else _candidate_hosts()
    err = ""
    for host in hosts[:50]:
        emu = URControllerEmulator(host=host, **kwargs)
        try:
            emu.start()
            break
        except EmulatorPortBusy as e:
            err = str(e)
    else:
        conn.send(("err", err))
        return
    conn.send(("ok", emu.host))
    try:
        while True:
            try:
                op, name, args = conn.recv()
            except EOFError:
                break
            if op == "close":
                break
            try:
                if op == "call":
                    res = getattr(emu, name)(*args)
                elif op == "get":
                    res = getattr(emu, name)
                else:
                    setattr(emu, name, args[0])
                    res = None
                conn.send(("ok", res))
            except Exception as e:  # noqa: BLE001 - a test's bad request is answered, the emulator keeps serving
                conn.send(("err", f"{type(e).__name__}: {e}"))
    finally:
        emu.close()


class EmulatorProcess:
    """A :class:`URControllerEmulator` in a child process: ``call(method, *args)``, ``get(attr)``,
    ``set(attr, value)``; the fault methods and the records as attributes, e.g.
    ``emu.stop_program()``, ``emu.sent``; ``emu.host`` is the loopback address it serves on."""

    _METHODS = {"stop_program", "protective_stop", "emergency_stop", "go_silent", "stall_gripper", "counts",
                "last_commands", "sent_after", "max_kick_gap"}

    def __init__(self, **kwargs):
        import multiprocessing as mp

        self.kwargs = kwargs
        self._ctx = mp.get_context("spawn")
        self._lock = threading.Lock()
        self._proc = None
        self.host = ""

    def __enter__(self) -> "EmulatorProcess":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self, timeout: float = 60.0) -> None:
        try:
            self._conn, child = self._ctx.Pipe()
            self._proc = self._ctx.Process(target=_child, args=(child, self.kwargs), name="ur-emulator", daemon=True)
            self._proc.start()
            if not self._conn.poll(timeout):
                raise RuntimeError(f"UR emulator did not start within {timeout:.0f} s")
            status, msg = self._conn.recv()
            if status != "ok":
                raise EmulatorPortBusy(msg)
            self.host = msg
        except BaseException:
            self.close()
            raise

    def _ask(self, op: str, name: str, *args, timeout: float = 30.0):
        with self._lock:
            self._conn.send((op, name, args))
            if not self._conn.poll(timeout):
                raise RuntimeError(f"UR emulator: no answer to {op} {name} within {timeout:.0f} s")
            status, res = self._conn.recv()
        if status != "ok":
            raise RuntimeError(f"UR emulator: {op} {name}: {res}")
        return res

    def call(self, name: str, *args):
        return self._ask("call", name, *args)

    def get(self, name: str):
        return self._ask("get", name)

    def set(self, name: str, value) -> None:
        self._ask("set", name, value)

    def __getattr__(self, name: str):
        if name.startswith("_"):
            raise AttributeError(name)
        if name in self._METHODS:
            return lambda *a: self.call(name, *a)
        return self.get(name)

    def wait_for(self, pred, timeout: float = 30.0) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if pred(self):
                return True
            time.sleep(0.01)
        return bool(pred(self))

    def close(self) -> None:
        if self._proc is not None:
            with contextlib.suppress(OSError, BrokenPipeError):
                self._conn.send(("close", "", ()))
            self._proc.join(10)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(10)
            self._proc = None


# ---------------------------------------------------------------------- on its own, for docs/robot_guide.md
def publish_static_scene(listen: str, scene: str = "tabletop", hz: float = 30.0):
    """A lab's perception for the emulated arm: one strawberry and one bowl, published at ``hz``
    on ``skillmemo/v1/_perception/<scene>`` from a Zenoh session listening on ``listen``.
    Returns a stop() callable."""
    from skillmemo.protocol.arm import ObjectPose, PerceptionFrame, encode_frame, perception_key
    from skillmemo.client.session import ZenohArgs

    session = ZenohArgs(mode="peer", listen=[listen]).open()
    pub = session.declare_publisher(perception_key(scene))
    stop = threading.Event()

    def run():
        seq = 0
        while not stop.wait(1.0 / hz):
            pub.put(encode_frame(PerceptionFrame(
                seq=seq, stamp=time.time(),
                objects=[ObjectPose("strawberry", [0.5, 0.1, 0.021], [0.0, 0.0, 0.0, 1.0])],
                receptacles=[ObjectPose("bowl", [0.6, -0.1, 0.0], [0.0, 0.0, 0.0, 1.0])])))
            seq += 1

    th = threading.Thread(target=run, name="emu-scene", daemon=True)
    th.start()

    def close():
        stop.set()
        th.join(5)
        pub.undeclare()
        session.close()

    return close


def main(argv=None) -> int:
    import argparse
    import signal

    ap = argparse.ArgumentParser(prog="ur_emulator.py", description="A UR e-series controller emulator for ur-rtde 1.6.5 "
                                 "(a test peer): RTDE 30004, dashboard 29999, script 30003, Robotiq 63352.")
    ap.add_argument("--host", default="127.0.0.1", help="loopback address to serve on (default 127.0.0.1)")
    ap.add_argument("--perception", default=None, metavar="ENDPOINT",
                    help="also publish a static scene (a strawberry, a bowl) on a Zenoh session listening here, "
                         "e.g. tcp/127.0.0.1:7461")
    ap.add_argument("--no-gripper", action="store_true", help="no Robotiq socket on 63352")
    args = ap.parse_args(argv)
    emu = URControllerEmulator(host=args.host, gripper=not args.no_gripper)
    try:
        emu.start()
    except EmulatorPortBusy as e:
        print(f"ur_emulator.py: {e}", file=__import__("sys").stderr)
        return 2
    stop_scene = publish_static_scene(args.perception) if args.perception else None
    done = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: done.set())
    print(f"ur_emulator.py: a UR controller on {args.host} (RTDE 30004, dashboard 29999, script 30003"
          f"{', gripper 63352' if not args.no_gripper else ''})"
          + (f"; scene on {args.perception}" if args.perception else "") + "; Ctrl-C stops it", flush=True)
    while not done.wait(0.5):
        pass
    if stop_scene is not None:
        stop_scene()
    emu.close()
    print(f"ur_emulator.py: stopped; the arm was sent {dict(emu.counts())}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
