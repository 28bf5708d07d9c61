"""Scripted expert for "put X in/on Y": a reactive controller on the observation vector.

It acts through the same 5-D action interface as any learned policy and reads only the
observation (which holds every present object's pose, the TCP pose and the finger opening) and
the task tokens, plus the known geometry of the objects and receptacles (:mod:`.scene`).  It
implements :class:`Policy`.

Built to be *imitable*: each step's action is (almost) a function of the current observation
alone, so a policy that sees the same observation can reproduce it.

* **Phase from the observation.** The phase is re-derived every step from what the observation
  shows (no hidden counters)::

      placed     the object sits at the release height over the receptacle -> open; once the
                 fingers are clear, retreat up to CARRY_Z       (phases "release", "retreat")
      held       fingers closed to about the object's width around it -> lift to CARRY_Z, carry
                 over the receptacle (offset so the object's centre lands on it), lower
                                                                ("lift", "transport", "lower")
      at grasp   TCP settled within GRASP_TOL_XY / GRASP_TOL_Z of the grasp pose (looser once the
                 fingers are closing) -> close ("close")
      empty hand fingers shut on nothing (missed or dropped) -> open and back up ("lift")
      otherwise  approach the object: xy towards it while the height follows a funnel from
                 CARRY_Z down to the grasp height as the xy (and yaw) error shrinks
                                                                ("approach", "descend")

  The gripper command therefore has hysteresis through the physical state (closing fingers
  keep the "at grasp" / "held" tests true), not through a timer.
* **Proportional moves.** Translation is ``GAIN`` times the remaining error to the waypoint,
  limited in norm (not per axis) to one full step; yaw likewise. Actions shrink smoothly near
  each waypoint instead of bang-bang steps with a deadbeat last step.
* **Rare recovery.** A descent that cannot reach the grasp height for DESCEND_TIMEOUT steps
  (a finger blocked) backs up and retries turned by 90 degrees; this is the one piece of hidden
  state (``retries``, the yaw offset).
"""

from __future__ import annotations

import math

import numpy as np

from . import env as E
from .robot import MAX_OPENING
from .scene import OBJECT_SPECS, RECEPTACLE_SPECS
from .tasks import Task

CARRY_Z = 0.22  # m, TCP height while moving between places (clears the pot rim with a chip bucket held)
GAIN = 0.6  # fraction of the remaining translation error commanded per step (norm-limited to max_dpos)
YAW_GAIN = 0.7  # fraction of the remaining yaw error commanded per step
RELEASE_CLEARANCE = 0.012  # m, object bottom above the support surface when it is let go
GRASP_TOL_XY = (0.005, 0.012)  # m, TCP-object xy distance within which the gripper starts closing / keeps closing
GRASP_TOL_Z = (0.004, 0.008)  # m, TCP height above the grasp height, same
CLOSING = 0.9  # opening (fraction of MAX_OPENING) below which the fingers count as closing
LOWER_TOL = 0.012  # m, object-receptacle xy distance to start lowering (it goes on while within half the support radius)
FUNNEL_XY = (0.006, 0.04)  # m, xy error range over which the approach height falls from CARRY_Z to the grasp height (a cone)
FUNNEL_YAW = (0.04, 0.25)  # rad, same for the yaw error
YAW_TOL = 0.05  # rad
MAX_RETRIES = 3
NOISE_FADE = 0.06  # m
DESCEND_TIMEOUT = 15  # control steps: a descent that does not arrive is blocked
PHASES = ("approach", "descend", "close", "lift", "transport", "lower", "release", "retreat")


def grasp_height(obj: str) -> float:
    """TCP z at which to close on ``obj`` resting on the table."""
    s = OBJECT_SPECS[obj]
    palm_clear = s.top - 0.035  # palm bottom sits 0.043 above the TCP: keep it off a tall top
    return max(0.016, s.half_height, palm_clear)


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def long_axis_yaw(quat) -> float:
    """Yaw of an object's local x axis (its long axis) in the world xy plane."""
    x, y, z, w = quat
    return math.atan2(2 * (x * y + z * w), 1 - 2 * (y * y + z * z))


class ScriptedExpert:
    """Privileged-state scripted expert; see the module docstring."""

    def __init__(self, max_dpos: float = 0.04, max_dyaw: float = 0.3, noise: float = 0.0, seed: int | None = None):
        self.max_dpos = float(max_dpos)
        self.max_dyaw = float(max_dyaw)
        # Demo diversity (0 = the deterministic expert): Gaussian noise of this std on the
        # translation actions, faded out within NOISE_FADE of each waypoint so the reach tests
        # still pass, plus a per-episode carry height in CARRY_Z +- 0.04.
        self.noise = float(noise)
        self._rng = np.random.default_rng(seed)
        self.task: Task | None = None

    def seed(self, seed) -> None:
        """Reseed the demo-diversity noise (collection does it per episode: reproducible per task and seed)."""
        self._rng = np.random.default_rng(seed)

    # Policy API -----------------------------------------------------------
    def reset(self, task: str, task_tokens: np.ndarray) -> None:
        self.task = Task.from_tokens(task_tokens)
        self.phase = 0
        self.retries = 0
        self._blocked = 0  # consecutive descent steps that did not arrive
        self._backing_up = False  # retry: back up to CARRY_Z before coming again
        self._yaw_offset = 0.0
        self._free_yaw: float | None = None
        self._carry_z = CARRY_Z + (float(self._rng.uniform(-0.04, 0.04)) if self.noise > 0 else 0.0)

    def telemetry(self) -> dict:
        return {"phase": self.phase, "phase_name": PHASES[self.phase]}

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.task is None:
            raise RuntimeError("call reset(task, task_tokens) before act()")
        obs = np.asarray(obs, dtype=np.float64)
        ee = obs[0:3]
        yaw_meas = math.atan2(obs[3], obs[4])
        opening = obs[5] * MAX_OPENING
        if self._free_yaw is None:
            self._free_yaw = yaw_meas
        so = E.obj_slot(self.task.obj).start
        obj_pos = obs[so + 1 : so + 4]
        obj_q = obs[so + 4 : so + 8]
        sr = E.rec_slot(self.task.receptacle).start
        rec_xy = obs[sr + 1 : sr + 3]
        ospec = OBJECT_SPECS[self.task.obj]
        rspec = RECEPTACLE_SPECS[self.task.receptacle]
        gw = ospec.grasp_width
        gz = grasp_height(self.task.obj)
        rel_z = rspec.support_z + ospec.half_height + RELEASE_CLEARANCE  # object centre height at release
        carry = self._carry_z

        d_xy = float(np.hypot(*(obj_pos[:2] - ee[:2])))
        grip_dz = ee[2] - obj_pos[2]  # TCP above the object centre
        in_hand = d_xy < 0.03 and abs(grip_dz - (gz - ospec.half_height)) < 0.04
        shut = opening < 0.25 * gw
        held = in_hand and not shut and opening < gw + 0.003
        placed = float(np.hypot(*(obj_pos[:2] - rec_xy))) < 0.5 * rspec.radius and obj_pos[2] < rel_z + 0.006

        grip, wp, wyaw = -1.0, ee.copy(), yaw_meas
        if placed:
            if opening < gw + 0.015:  # let go and wait until the fingers are clear
                ph = "release"
            else:
                ph, wp = "retreat", np.array([ee[0], ee[1], carry])
        elif held:
            grip = 1.0
            xy = ee[:2] + (rec_xy - obj_pos[:2])  # TCP xy that puts the object's centre over the receptacle
            off = float(np.hypot(*(rec_xy - obj_pos[:2])))  # the object's centre from the receptacle's
            if off < LOWER_TOL or (off < 0.5 * rspec.radius and ee[2] < carry - 0.02):
                ph, wp = "lower", np.array([xy[0], xy[1], rel_z - 0.006 + grip_dz])
            elif ee[2] < carry - 0.04:
                ph, wp = "lift", np.array([ee[0], ee[1], carry])
            else:
                ph, wp = "transport", np.array([xy[0], xy[1], carry])
        elif shut:  # closed on nothing: open and back up
            ph, wp = "lift", np.array([ee[0], ee[1], ee[2] + 0.04])
        else:
            if ospec.yaw_sensitive:
                wyaw = self._choose_yaw(obj_q, yaw_meas)
            elif self._yaw_offset:
                wyaw = self._wrap_limit(self._free_yaw + self._yaw_offset)
            e_yaw = abs(wrap_pi(wyaw - yaw_meas))
            # start closing only when the TCP has settled on the grasp pose (a learner that closes a
            # step or two early is still close enough); once the fingers move, a looser test holds
            k = 1 if obs[5] < CLOSING else 0
            at_grasp = d_xy < GRASP_TOL_XY[k] and ee[2] < gz + GRASP_TOL_Z[k]
            if self._backing_up:
                if ee[2] > carry - 0.03:
                    self._backing_up = False
                ph, wp = "approach", np.array([obj_pos[0], obj_pos[1], carry])
            elif at_grasp and e_yaw < 2 * YAW_TOL:
                grip = 1.0
                ph, wp = "close", np.array([obj_pos[0], obj_pos[1], gz])
                self._blocked = 0
            else:
                f = max(_ramp(d_xy, *FUNNEL_XY), _ramp(e_yaw, *FUNNEL_YAW))
                ph = "approach" if f > 0.5 else "descend"
                wp = np.array([obj_pos[0], obj_pos[1], gz + f * (max(carry, gz) - gz)])
                if f == 0.0:
                    self._blocked += 1
                    if self._blocked > DESCEND_TIMEOUT:  # a finger is blocked: come again turned by 90 degrees
                        self._blocked = 0
                        self.retries += 1
                        if self.retries <= MAX_RETRIES:
                            self._yaw_offset = math.pi / 2 - self._yaw_offset
                            self._backing_up = True
                else:
                    self._blocked = 0
        self.phase = PHASES.index(ph)
        return self._command(ee, wp, yaw_meas, wyaw, grip)

    # internals -------------------------------------------------------------
    @staticmethod
    def _wrap_limit(a: float) -> float:
        a = wrap_pi(a)
        return a if abs(a) <= E.YAW_LIMIT else a - math.copysign(2 * math.pi, a)

    def _choose_yaw(self, q, yaw_meas: float) -> float:
        """Grasp yaw: the object's long-axis yaw (plus the retry offset) modulo pi, nearest the current yaw."""
        a = long_axis_yaw(q) + self._yaw_offset
        cands = [a + k * math.pi for k in range(-3, 4)]
        return min((c for c in cands if abs(c) <= E.YAW_LIMIT), key=lambda c: abs(c - yaw_meas))

    def _command(self, ee: np.ndarray, wp: np.ndarray, yaw: float, wyaw: float, grip: float) -> np.ndarray:
        v = GAIN * (wp - ee)
        n = float(np.linalg.norm(v))
        if n > self.max_dpos:
            v *= self.max_dpos / n
        d = v / self.max_dpos
        if self.noise > 0:
            fade = min(1.0, float(np.linalg.norm(wp - ee)) / NOISE_FADE)
            d = np.clip(d + fade * self._rng.normal(0.0, self.noise, 3), -1.0, 1.0)
        dyaw = float(np.clip(YAW_GAIN * wrap_pi(wyaw - yaw) / self.max_dyaw, -1.0, 1.0))
        return np.array([d[0], d[1], d[2], dyaw, grip], dtype=np.float32)


def _ramp(x: float, lo: float, hi: float) -> float:
    """0 below lo, 1 above hi, linear between."""
    return float(min(1.0, max(0.0, (x - lo) / (hi - lo))))


def scripted_expert(env, noise: float = 0.0, seed: int | None = None) -> ScriptedExpert:
    """Demonstrator factory (``skillmemo-sim collect --demonstrator expert``): the expert with the
    step sizes of ``env`` (a :class:`~.env.TabletopEnv`: ``env.config.max_dpos`` / ``max_dyaw``)."""
    cfg = getattr(env, "config", None)
    if cfg is None or not hasattr(cfg, "max_dpos") or not hasattr(cfg, "max_dyaw"):
        raise ValueError(f"the scripted expert drives the tabletop; environment {type(env).__name__} has no config.max_dpos/max_dyaw")
    return ScriptedExpert(max_dpos=cfg.max_dpos, max_dyaw=cfg.max_dyaw, noise=noise, seed=seed)
