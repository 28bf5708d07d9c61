"""The safety layer: every servo command either backend receives passes :class:`SafetyFilter`.

No policy output reaches an arm except through :meth:`SafetyFilter.step`, which the servo loop
(:mod:`.servo`) calls once per cycle; the loop then checks the result with :func:`violations`
and refuses (stops) rather than send a command outside the limits.  The same code runs over the
pybullet and the ur-rtde backends.

Per servo cycle of length dt, from the last commanded pose p (position p_x, rotation R_p) and
velocity (v, w), for a target (position t_x, rotation R_t) or ``None`` (hold)::

    1. target not 6 finite numbers          -> hold (target := p), counted "rejected"
    2. t_x clipped to the workspace box, z >= z_floor                        "clipped_box"
    3. t_x pulled to within max_lead_m of p_x, R_t within max_lead_rad of R_p  "clipped_lead"
    4. R_t: yaw clipped to +-yaw_limit, tilt from top-down to <= max_tilt    "clipped_orientation"
    5. translation: wanted velocity (t_x - p_x)/dt, capped at
       min(max_speed, sqrt(2 max_acc |t_x - p_x|)) (so it can brake before the target),
       slowed near the box so that braking fits: per axis, toward a face `room` away, at most
       the v with v^2 = 2 (max_acc/sqrt 3)(room - v dt)                    "slowed_boundary"
       then changed by at most max_acc*dt from v (the braking the boundary
       forces first)                                                        "clipped_speed" / "clipped_acc"
    6. rotation: the same with max_rot_speed, max_rot_acc on the rotation vector log(R_t R_p^T)
    7. the new position re-clipped to the box; a new orientation outside the orientation limit
       shortened to the largest fraction of its rotation that stays inside (bisection from the
       last command, which is inside).  Hard limits win over the acceleration cap: such a step
       is counted "acc_overridden"
    (a start pose outside the limits is brought in at the capped speeds)

Hard limits, which every command meets (the hypothesis test checks it against any policy
output, NaN and 1e30 included): inside the box and above the floor, translation per cycle <=
max_speed*dt, rotation per cycle <= max_rot_speed*dt, tilt <= max_tilt, |yaw| <= yaw_limit.
The translation acceleration cap holds on every step (the boundary braking of 5. leaves the box
clip of 7. nothing to do once the arm is inside the box); "acc_overridden" counts the steps where
a hard limit still won: a start outside the box, or the orientation limit of 7.

``speed_scale`` (``--speed-scale 0.25`` for a first run) multiplies the speed and acceleration
caps.  Defaults: 0.25 m/s and 0.16 rad/s, as diffusion_policy's UR controller.

Example (runs as is)::

    import numpy as np
    from skillmemo.protocol.arm import topdown_rotvec
    from skillmemo.robot_bridge.safety import SafetyFilter, SafetyLimits, violations
    lim = SafetyLimits()
    f = SafetyFilter(lim, np.r_[0.45, 0.0, 0.25, topdown_rotvec(0.0)])
    cmd = f.step(np.r_[5.0, 0.0, -3.0, topdown_rotvec(0.0)], dt=0.008)   # far outside the box
    assert not violations(f.prev_pose, cmd, lim, 0.008) and f.counts["clipped_box"] == 1
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np

from skillmemo.protocol.arm import matrix_to_quat, quat_to_matrix, quat_to_rotvec, rotvec_to_quat, topdown_rotvec, yaw_tilt
from skillmemo.protocol.config import Config, config_error, opt, validate

EPS_M = 1e-9  # m, slack of the hard-limit checks (float64 arithmetic on metre-scale poses)
EPS_RAD = 1e-7  # rad, slack of the angle checks (acos/atan2 round-off near 0)


@dataclass
class SafetyLimits(Config):
    """Limits the safety layer enforces on every servo command (errors name ``SafetyLimits.field=value``)."""

    workspace_lo: tuple = opt((0.20, -0.45, 0.012), "workspace box, lower corner x,y,z (m, base frame)", of="float")
    workspace_hi: tuple = opt((0.80, 0.45, 0.35), "workspace box, upper corner x,y,z (m, base frame)", of="float")
    z_floor: float = opt(0.012, "lowest TCP z (m): the table surface plus a margin")
    max_speed: float = opt(0.25, "TCP speed cap (m/s), as diffusion_policy's UR controller", gt=0.0, max=1.0)
    max_acc: float = opt(1.5, "TCP acceleration cap (m/s^2)", gt=0.0, max=10.0)
    max_rot_speed: float = opt(0.16, "TCP rotation speed cap (rad/s), as diffusion_policy's UR controller", gt=0.0, max=3.0)
    max_rot_acc: float = opt(1.0, "TCP rotation acceleration cap (rad/s^2)", gt=0.0, max=20.0)
    max_tilt: float = opt(0.5, "largest angle between the tool axis and straight down (rad)", min=0.0, max=1.0)
    yaw_limit: float = opt(math.pi, "largest |yaw| of the tool about world z (rad)", gt=0.0, max=math.pi)
    max_lead_m: float = opt(0.05, "per-step delta cap: a target is pulled to within this of the commanded TCP (m)", gt=0.0)
    max_lead_rad: float = opt(0.5, "per-step delta cap on orientation (rad)", gt=0.0)
    speed_scale: float = opt(1.0, "multiplies the speed and acceleration caps (0.25 for a first run)", gt=0.0, max=1.0)

    def __post_init__(self):
        validate(self)
        for name in ("workspace_lo", "workspace_hi"):
            if len(getattr(self, name)) != 3:
                raise config_error(self, name, "must have 3 numbers x,y,z")
        if any(lo >= hi for lo, hi in zip(self.workspace_lo, self.workspace_hi)):
            raise config_error(self, "workspace_hi", f"must exceed workspace_lo={self.workspace_lo} on every axis")
        if not self.workspace_lo[2] <= self.z_floor < self.workspace_hi[2]:
            raise config_error(self, "z_floor", f"must lie in [{self.workspace_lo[2]}, {self.workspace_hi[2]})")

    @property
    def lo(self) -> np.ndarray:
        return np.array([self.workspace_lo[0], self.workspace_lo[1], max(self.workspace_lo[2], self.z_floor)])

    @property
    def hi(self) -> np.ndarray:
        return np.asarray(self.workspace_hi, dtype=np.float64)

    @property
    def speed(self) -> float:
        return self.max_speed * self.speed_scale

    @property
    def acc(self) -> float:
        return self.max_acc * self.speed_scale

    @property
    def rot_speed(self) -> float:
        return self.max_rot_speed * self.speed_scale

    @property
    def rot_acc(self) -> float:
        return self.max_rot_acc * self.speed_scale


def _mat(rv) -> np.ndarray:
    return quat_to_matrix(rotvec_to_quat(rv))


def _log(m: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (3, 3), angle in [0, pi] (well conditioned at a half
    turn, where every top-down tool orientation lies)."""
    return quat_to_rotvec(matrix_to_quat(m))


def _exp(rv) -> np.ndarray:
    return _mat(rv)


def angle_between(rv_a, rv_b) -> float:
    """Angle of the rotation from orientation ``rv_a`` to ``rv_b`` (rad)."""
    return float(np.linalg.norm(_log(_mat(rv_b) @ _mat(rv_a).T)))


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def limit_orientation(rv, lim: SafetyLimits) -> tuple[np.ndarray, bool]:
    """``rv`` with its tilt limited to ``max_tilt`` (moved toward top-down at its yaw) and its yaw
    to ``yaw_limit`` (turned about world z, which keeps the tilt); returns (rv, changed)."""
    yaw, tilt = yaw_tilt(rv)
    m = _mat(rv)
    changed = False
    if tilt > lim.max_tilt:
        ref = _mat(topdown_rotvec(yaw))
        err = _log(m @ ref.T)  # rotation from top-down to rv, angle >= tilt
        ang = float(np.linalg.norm(err))
        # the angle to the top-down reference is >= the tilt; shrink it to max_tilt (slightly less,
        # so the round trip through yaw_tilt stays under the limit)
        m = _exp(err * (max(lim.max_tilt - 1e-6, 0.0) / ang)) @ ref
        changed = True
    yaw2, _ = yaw_tilt(quat_to_rotvec(_quat_of(m)))
    if abs(yaw2) > lim.yaw_limit:
        m = _rz(math.copysign(lim.yaw_limit - 1e-6, yaw2) - yaw2) @ m
        changed = True
    return (quat_to_rotvec(_quat_of(m)) if changed else np.asarray(rv, dtype=np.float64)), changed


def _quat_of(m: np.ndarray) -> np.ndarray:
    return matrix_to_quat(m)


def _orientation_ok(rv, lim: SafetyLimits) -> bool:
    yaw, tilt = yaw_tilt(rv)
    return tilt <= lim.max_tilt and abs(yaw) <= lim.yaw_limit


def _brake_speed(room: np.ndarray, a: float, dt: float) -> np.ndarray:
    """Per axis, the largest speed v toward a face ``room`` away that a deceleration ``a`` stops on
    it, in cycles of ``dt``: the root of v^2 = 2 a (room - v dt)."""
    ad = a * dt
    return -ad + np.sqrt(ad * ad + 2.0 * a * room)


def _clip_norm(v: np.ndarray, cap: float) -> tuple[np.ndarray, bool]:
    n = float(np.linalg.norm(v))
    if n > cap:
        return v * (cap / n), True
    return v, False


def violations(prev_pose, cmd, lim: SafetyLimits, dt: float) -> list[str]:
    """The hard limits ``cmd`` (6,) breaks, stepping from ``prev_pose`` in ``dt`` ([] when none)."""
    cmd = np.asarray(cmd, dtype=np.float64)
    out = []
    if cmd.shape != (6,) or not np.isfinite(cmd).all():
        return ["not_finite"]
    if (cmd[:3] < lim.lo - EPS_M).any() or (cmd[:3] > lim.hi + EPS_M).any():
        out.append("box")
    if np.linalg.norm(cmd[:3] - np.asarray(prev_pose[:3])) > lim.speed * dt + EPS_M:
        out.append("speed")
    if angle_between(prev_pose[3:], cmd[3:]) > lim.rot_speed * dt + EPS_RAD:
        out.append("rot_speed")
    yaw, tilt = yaw_tilt(cmd[3:])
    if tilt > lim.max_tilt + EPS_RAD:
        out.append("tilt")
    if abs(yaw) > lim.yaw_limit + EPS_RAD:
        out.append("yaw")
    return out


class SafetyFilter:
    """Turns targets into servo commands within :class:`SafetyLimits`; see the module docstring.

    ``start_pose`` (6,) is where the arm is (its measured TCP pose); it must itself be within the
    limits' box, or the first command moves it in at the capped speed.
    """

    def __init__(self, limits: SafetyLimits, start_pose):
        self.lim = limits
        self.counts: collections.Counter = collections.Counter()
        self.reset(start_pose)

    def reset(self, pose) -> None:
        pose = np.asarray(pose, dtype=np.float64).reshape(6)
        if not np.isfinite(pose).all():
            raise ValueError(f"SafetyFilter start pose {pose.tolist()} is not finite")
        self.prev_pose = pose.copy()
        self.v = np.zeros(3)
        self.w = np.zeros(3)

    def step(self, target, dt: float) -> np.ndarray:
        """One servo cycle: the (6,) command to send for ``target`` (6,) or ``None`` (hold)."""
        lim, c = self.lim, self.counts
        p = self.prev_pose
        c["steps"] += 1
        t = None if target is None else np.asarray(target, dtype=np.float64).reshape(-1)
        if t is None or t.shape != (6,) or not np.isfinite(t).all() or np.abs(t).max() > 1e6:
            if t is not None:
                c["rejected"] += 1
            t = p.copy()
        tx = np.clip(t[:3], lim.lo, lim.hi)
        if not np.array_equal(tx, t[:3]):
            c["clipped_box"] += 1
        d, lead = _clip_norm(tx - p[:3], lim.max_lead_m)
        tx = p[:3] + d
        rt, ch = limit_orientation(t[3:], lim)
        c["clipped_orientation"] += ch
        err = _log(_mat(rt) @ _mat(p[3:]).T)  # world-frame rotation from p to the target
        err, lead_r = _clip_norm(err, lim.max_lead_rad)
        c["clipped_lead"] += bool(lead or lead_r)

        # translation: brakeable speed toward the target; then slow near the box so that braking
        # always fits (per axis, the speed toward a face from which a deceleration of acc/sqrt(3)
        # per axis, at most acc in all, stops on it: v^2 <= 2 a (room - v dt)); then the
        # acceleration cap, the braking that the boundary forces taken first out of its budget
        dist = float(np.linalg.norm(d))
        cap = min(lim.speed, math.sqrt(2.0 * lim.acc * dist))
        v_want, sp = _clip_norm(d / dt, cap)
        a_b = lim.acc / math.sqrt(3.0)
        lo_v = -_brake_speed(np.maximum(p[:3] - lim.lo, 0.0), a_b, dt)
        hi_v = _brake_speed(np.maximum(lim.hi - p[:3], 0.0), a_b, dt)
        v_room = np.clip(v_want, lo_v, hi_v)
        c["slowed_boundary"] += not np.array_equal(v_room, v_want)
        forced = np.clip(self.v, lo_v, hi_v) - self.v  # |forced| <= acc*dt while the last command kept its room
        dv, ac = _clip_norm(v_room - (self.v + forced), max(0.0, lim.acc * dt - float(np.linalg.norm(forced))))
        v_new = np.clip(self.v + forced + dv, lo_v, hi_v)
        v_new, _ = _clip_norm(v_new, lim.speed)
        c["clipped_speed"] += sp
        c["clipped_acc"] += ac
        # rotation: the same on the rotation vector
        ang = float(np.linalg.norm(err))
        rcap = min(lim.rot_speed, math.sqrt(2.0 * lim.rot_acc * ang))
        w_want, rsp = _clip_norm(err / dt, rcap)
        dw, rac = _clip_norm(w_want - self.w, lim.rot_acc * dt)
        w_new, _ = _clip_norm(self.w + dw, lim.rot_speed)
        c["clipped_speed"] += rsp and not sp
        c["clipped_acc"] += rac and not ac

        x_new = np.clip(p[:3] + v_new * dt, lim.lo, lim.hi)
        if not np.array_equal(x_new, p[:3] + v_new * dt):
            c["acc_overridden"] += 1
        r_p = _mat(p[3:])
        r_lim = quat_to_rotvec(_quat_of(_exp(w_new * dt) @ r_p))
        if not _orientation_ok(r_lim, lim):
            c["acc_overridden"] += 1
            if _orientation_ok(p[3:], lim):
                # the largest fraction of this cycle's rotation that stays within the orientation
                # limit (bisection; fraction 0, the last command, is within it)
                lo_a, hi_a = 0.0, 1.0
                for _ in range(30):
                    mid = (lo_a + hi_a) / 2
                    if _orientation_ok(quat_to_rotvec(_quat_of(_exp(w_new * dt * mid) @ r_p)), lim):
                        lo_a = mid
                    else:
                        hi_a = mid
                r_lim = quat_to_rotvec(_quat_of(_exp(w_new * dt * lo_a) @ r_p))
            else:  # started outside the limit: turn toward it at the capped speed
                goal, _ = limit_orientation(p[3:], lim)
                step, _ = _clip_norm(_log(_mat(goal) @ r_p.T), lim.rot_speed * dt)
                r_lim = quat_to_rotvec(_quat_of(_exp(step) @ r_p))
        cmd = np.concatenate([x_new, r_lim])
        self.v = (x_new - p[:3]) / dt
        self.w = _log(_mat(r_lim) @ _mat(p[3:]).T) / dt
        self.prev_pose = cmd
        return cmd.copy()
