"""The arm contract: what a robot arm reads and takes, so a real and a simulated UR5e are interchangeable (numpy only).

Implementations: ``skillmemo.sim_bridge.arm.PybulletArm`` (the tabletop's pybullet UR5e, same
physics) and ``skillmemo.robot_bridge.ur_rtde.URRtdeArm`` (a real UR5e or URSim over ur-rtde).
``skillmemo.robot_bridge`` puts its safety layer and real-time servo loop over either one.

Frames and units: metres, radians, seconds.  A TCP pose is (6,) ``[x, y, z, rx, ry, rz]`` in the
robot base frame, the orientation a rotation vector (axis * angle), as UR controllers use it.

Timeline of one servo cycle at ``control_hz`` (the servo loop in ``robot_bridge.servo``)::

    t_k = t_0 + k / control_hz
    state = arm.state()              ArmState at t_k (positions, TCP pose, gripper, safety bits)
    arm.kick_watchdog()              the controller stops the arm if this stops arriving
    arm.servo(pose, dt)              one servo target, to be reached in dt = 1 / control_hz
    (sleep until t_{k+1})

Safety status bits follow UR's ``getSafetyStatusBits`` (bit 0 normal mode ... bit 10 stopped due
to safety), so a simulated arm reports them the same way.

Also here: :class:`PerceptionFrame`, the wire message of an observation source (object poses
from a lab's perception, timestamped), and :func:`perception_key`, its Zenoh key.

Example (runs as is)::

    import numpy as np
    from skillmemo.protocol.arm import SafetyStatus, rotvec_to_quat, quat_to_rotvec, topdown_rotvec, yaw_tilt
    rv = np.array([0.1, -0.2, 0.3])
    assert np.allclose(quat_to_rotvec(rotvec_to_quat(rv)), rv)
    yaw, tilt = yaw_tilt(topdown_rotvec(0.3))   # a top-down tool is a half turn: rv and -rv are the same

    assert abs(yaw - 0.3) < 1e-9 and tilt < 1e-9
    assert SafetyStatus.from_bits(1 << 2).protective_stop
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import msgspec
import numpy as np

from .keys import PREFIX, check_name

# ------------------------------------------------------------------------------ safety bits
# UR's getSafetyStatusBits, bits 0-10
BIT_NORMAL = 0
BIT_REDUCED = 1
BIT_PROTECTIVE_STOP = 2
BIT_RECOVERY = 3
BIT_SAFEGUARD_STOP = 4
BIT_SYSTEM_EMERGENCY_STOP = 5
BIT_ROBOT_EMERGENCY_STOP = 6
BIT_EMERGENCY_STOP = 7
BIT_VIOLATION = 8
BIT_FAULT = 9
BIT_STOPPED_DUE_TO_SAFETY = 10


@dataclass(frozen=True)
class SafetyStatus:
    """The arm controller's safety state, decoded from UR-style safety status bits."""

    bits: int = 1 << BIT_NORMAL

    @classmethod
    def from_bits(cls, bits: int) -> "SafetyStatus":
        return cls(int(bits))

    def _has(self, bit: int) -> bool:
        return bool(self.bits >> bit & 1)

    @property
    def normal(self) -> bool:
        return self._has(BIT_NORMAL)

    @property
    def reduced(self) -> bool:
        return self._has(BIT_REDUCED)

    @property
    def protective_stop(self) -> bool:
        return self._has(BIT_PROTECTIVE_STOP) or self._has(BIT_SAFEGUARD_STOP)

    @property
    def emergency_stop(self) -> bool:
        return any(self._has(b) for b in (BIT_SYSTEM_EMERGENCY_STOP, BIT_ROBOT_EMERGENCY_STOP, BIT_EMERGENCY_STOP))

    @property
    def fault(self) -> bool:
        return self._has(BIT_VIOLATION) or self._has(BIT_FAULT) or self._has(BIT_STOPPED_DUE_TO_SAFETY)

    @property
    def stopped(self) -> bool:
        """The controller has stopped the arm: the episode must end."""
        return self.emergency_stop or self.protective_stop or self.fault

    @property
    def reason(self) -> str:
        """"emergency_stop", "protective_stop", "fault" or "" (in that order of precedence)."""
        if self.emergency_stop:
            return "emergency_stop"
        if self.protective_stop:
            return "protective_stop"
        if self.fault:
            return "fault"
        return ""


@dataclass
class ArmState:
    """What an arm reads, at time ``t``."""

    t: float  # s, time.monotonic() when the state was read
    q: np.ndarray  # (6,) joint positions (rad)
    tcp_pose: np.ndarray  # (6,) [x, y, z, rx, ry, rz] in the base frame (m, rotation vector)
    gripper_opening: float  # m, distance between the finger pads
    safety: SafetyStatus = field(default_factory=SafetyStatus)


@runtime_checkable
class Arm(Protocol):
    """A robot arm servoed in TCP space; see the module docstring for one cycle."""

    control_hz: float  # the servo rate the arm expects (UR e-series: 125 or 500 Hz)
    max_gripper_opening: float  # m

    def state(self) -> ArmState: ...

    def servo(self, pose: np.ndarray, dt: float) -> None:
        """Move toward the (6,) TCP ``pose``, to be reached in ``dt`` seconds (UR servoL)."""

    def gripper(self, opening: float, force: float = 0.5) -> None:
        """Open the fingers to ``opening`` metres (0 closes), with ``force`` in [0, 1] of the gripper's maximum."""

    def stop(self) -> None:
        """Decelerate and hold (UR servoStop); the next servo() resumes."""

    def kick_watchdog(self) -> None:
        """Tell the controller the client is alive; it stops the arm when kicks stop."""

    def close(self) -> None:
        """Stop and disconnect; safe to call twice."""


# ------------------------------------------------------------------------------ rotations
def rotvec_to_quat(rv) -> np.ndarray:
    """(3,) rotation vector -> (4,) quaternion (x, y, z, w)."""
    rv = np.asarray(rv, dtype=np.float64)
    a = float(np.linalg.norm(rv))
    if a < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    s = math.sin(a / 2.0) / a
    return np.array([rv[0] * s, rv[1] * s, rv[2] * s, math.cos(a / 2.0)])


def quat_to_rotvec(q) -> np.ndarray:
    """(4,) quaternion (x, y, z, w) -> (3,) rotation vector with angle in [0, pi]."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    s = float(np.linalg.norm(q[:3]))
    if s < 1e-12:
        return np.zeros(3)
    a = 2.0 * math.atan2(s, q[3])
    return q[:3] / s * a


def quat_to_matrix(q) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(m) -> np.ndarray:
    """(3, 3) rotation matrix -> (4,) quaternion (x, y, z, w), by the largest of w, x, y, z
    (Shepperd's method: well conditioned at every angle, a half turn included)."""
    m = np.asarray(m, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2.0
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4.0)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2.0
        q = (s / 4.0, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2.0
        q = ((m[0, 1] + m[1, 0]) / s, s / 4.0, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2.0
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4.0, (m[1, 0] - m[0, 1]) / s)
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def topdown_rotvec(yaw: float) -> np.ndarray:
    """The tool pointing straight down (tool z = -world z), turned by ``yaw`` about world z.

    R = Rz(yaw) Rx(pi), quaternion (cos(yaw/2), sin(yaw/2), 0, 0): the same orientation the
    tabletop commands (``sim_bridge.env.topdown_quat``)."""
    return quat_to_rotvec((math.cos(yaw / 2.0), math.sin(yaw / 2.0), 0.0, 0.0))


def yaw_tilt(rv) -> tuple[float, float]:
    """(yaw, tilt) of a tool orientation: yaw of the tool x axis in the world xy plane, and the
    angle between the tool z axis and straight down (0 = top-down)."""
    m = quat_to_matrix(rotvec_to_quat(rv))
    yaw = math.atan2(m[1, 0], m[0, 0])
    tilt = math.acos(max(-1.0, min(1.0, -m[2, 2])))
    return yaw, tilt


# ------------------------------------------------------------------------------ perception
class ObjectPose(msgspec.Struct, array_like=True, forbid_unknown_fields=True):
    """One object's pose in the robot base frame: position (m) and quaternion (x, y, z, w)."""

    name: str
    xyz: list[float]
    quat: list[float]


class PerceptionFrame(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """What a perception process publishes on :func:`perception_key`, at a known rate.

    ``stamp`` is the wall-clock time (``time.time()``, s) the poses were measured; a subscriber
    refuses frames older than its staleness limit.  ``seq`` counts frames from 0.  ``objects``
    holds every object perception sees; ``receptacles`` the receptacles' base centres.
    ``success`` is the task's success predicate when the source can judge it (a simulator, an
    operator's button), else ``None``.
    """

    v: int = 1
    seq: int
    stamp: float
    objects: list[ObjectPose] = []
    receptacles: list[ObjectPose] = []
    success: bool | None = None


_FRAME_DECODER = msgspec.msgpack.Decoder(PerceptionFrame)
_FRAME_ENCODER = msgspec.msgpack.Encoder()


def encode_frame(frame: PerceptionFrame) -> bytes:
    return _FRAME_ENCODER.encode(frame)


def decode_frame(data) -> PerceptionFrame:
    """Decode and check a frame; ``ValueError`` naming the problem on a bad one."""
    try:
        f = _FRAME_DECODER.decode(bytes(data))
    except msgspec.DecodeError as e:
        raise ValueError(f"bad perception frame: {e}") from None
    for p in (*f.objects, *f.receptacles):
        if len(p.xyz) != 3 or len(p.quat) != 4 or not all(math.isfinite(v) for v in (*p.xyz, *p.quat)):
            raise ValueError(f"bad perception frame: pose of {p.name!r} is not 3 finite + 4 finite numbers")
    if not math.isfinite(f.stamp):
        raise ValueError(f"bad perception frame: stamp={f.stamp!r}")
    return f


def perception_key(scene: str) -> str:
    """Zenoh key of a scene's perception frames: ``skillmemo/v1/_perception/<scene>``."""
    return f"{PREFIX}/_perception/{check_name(scene, 'scene')}"
