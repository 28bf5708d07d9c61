"""Scripted expert for "put X in/on Y": a waypoint state machine on the observation vector.

It acts through the same 5-D action interface as any learned policy and reads only the
observation (which holds every present object's pose) and the task tokens, plus the known
geometry of the objects and receptacles (:mod:`.scene`).  It implements :class:`Policy`.

Phases (each ends on a reach test of the *measured* TCP, or after a fixed count)::

    approach   above the object at CARRY_Z, yaw turned so the fingers close across its long axis
    descend    down to the grasp height (object centre; high enough that the palm clears a tall top);
               a descent blocked for DESCEND_TIMEOUT steps retries turned by 90 degrees
    close      gripper closed, hold still for CLOSE_STEPS
    lift       up to CARRY_Z; a grasp that missed (fingers shut, or the object left behind) retries
    transport  above the receptacle, offset so the *object's* centre lands over the target
    lower      down until the object's bottom is RELEASE_CLEARANCE above the support surface
    release    gripper open, hold still for RELEASE_STEPS
    retreat    back up to CARRY_Z and wait for the episode to end

The expert integrates its own copy of the commanded TCP target (the env clips it to the same
workspace), so its deltas land the target exactly on each waypoint.
"""

from __future__ import annotations

import math

import numpy as np

from . import env as E
from .robot import MAX_OPENING
from .scene import OBJECT_SPECS, RECEPTACLE_SPECS
from .tasks import Task

CARRY_Z = 0.22  # m, TCP height while moving between places (clears the pot rim with a chip bucket held)
CLOSE_STEPS = 3
RELEASE_STEPS = 3
RELEASE_CLEARANCE = 0.012  # m
REACH_TOL = 0.006  # m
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
        self.count = 0
        self.retries = 0
        self._target: np.ndarray | None = None
        self._yaw: float | None = None
        self._grasp_yaw: float | None = None
        self._hold_offset = np.zeros(3)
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
        if self._target is None:
            self._target, self._yaw = ee.copy(), yaw_meas
            self._free_yaw = yaw_meas  # yaw for round objects: keep the start yaw
        so = E.obj_slot(self.task.obj).start
        obj_pos = obs[so + 1 : so + 4]
        obj_q = obs[so + 4 : so + 8]
        sr = E.rec_slot(self.task.receptacle).start
        rec_xy = obs[sr + 1 : sr + 3]
        ospec = OBJECT_SPECS[self.task.obj]
        rspec = RECEPTACLE_SPECS[self.task.receptacle]

        grip = -1.0
        wp, wyaw = self._target.copy(), self._yaw
        ph = PHASES[self.phase]
        if ph in ("approach", "descend"):
            if self._grasp_yaw is None or ph == "approach":
                base = self._choose_yaw(obj_q) if ospec.yaw_sensitive else self._free_yaw
                self._grasp_yaw = base + self._yaw_offset
                if abs(self._grasp_yaw) > E.YAW_LIMIT:
                    self._grasp_yaw -= math.copysign(math.pi, self._grasp_yaw)
            wyaw = self._grasp_yaw
            z = self._carry_z if ph == "approach" else grasp_height(self.task.obj)
            wp = np.array([obj_pos[0], obj_pos[1], z])
            if ph == "approach" and self._near(ee, wp, xy_tol=0.01, z_tol=0.03) and abs(wrap_pi(yaw_meas - wyaw)) < YAW_TOL:
                self._next()
            elif ph == "descend":
                self.count += 1
                if self._near(ee, wp, xy_tol=REACH_TOL, z_tol=REACH_TOL):
                    self._next()
                elif self.count > DESCEND_TIMEOUT:  # a finger is blocked: come again turned by 90 degrees
                    self._yaw_offset = math.pi / 2 - self._yaw_offset
                    self._retry()
        elif ph == "close":
            grip = 1.0
            self.count += 1
            if self.count >= CLOSE_STEPS:
                if opening < 0.25 * ospec.grasp_width:  # closed on nothing
                    self._retry()
                else:
                    self._hold_offset = ee - obj_pos
                    self._next()
        elif ph == "lift":
            grip = 1.0
            wp = np.array([self._target[0], self._target[1], self._carry_z])
            if opening < 0.25 * ospec.grasp_width or (ee[2] - obj_pos[2]) > self._hold_offset[2] + 0.03:
                self._retry()  # dropped, or slipped out
            elif self._near(ee, wp, xy_tol=0.02, z_tol=0.02):
                self._hold_offset = ee - obj_pos
                self._next()
        elif ph in ("transport", "lower"):
            grip = 1.0
            xy = rec_xy + self._hold_offset[:2]
            if ph == "transport":
                wp = np.array([xy[0], xy[1], self._carry_z])
                if self._near(ee, wp, xy_tol=0.01, z_tol=0.03):
                    self._next()
            else:
                z_obj = rspec.support_z + ospec.half_height + RELEASE_CLEARANCE
                wp = np.array([xy[0], xy[1], z_obj + self._hold_offset[2]])
                if self._near(ee, wp, xy_tol=REACH_TOL, z_tol=REACH_TOL):
                    self._next()
            if opening < 0.25 * ospec.grasp_width:
                self._retry()
        elif ph == "release":
            self.count += 1
            if self.count >= RELEASE_STEPS:
                self._next()
        else:  # retreat
            wp = np.array([self._target[0], self._target[1], self._carry_z])

        return self._command(wp, wyaw, grip)

    # internals -------------------------------------------------------------
    def _choose_yaw(self, q) -> float:
        """Grasp yaw: the object's long-axis yaw modulo pi, nearest the current commanded yaw."""
        a = long_axis_yaw(q)
        best = min((a + k * math.pi for k in range(-3, 4)), key=lambda c: abs(c - self._yaw) if abs(c) <= E.YAW_LIMIT else 1e9)
        return best

    def _near(self, ee, wp, xy_tol, z_tol) -> bool:
        return bool(np.hypot(*(ee[:2] - wp[:2])) < xy_tol and abs(ee[2] - wp[2]) < z_tol)

    def _next(self) -> None:
        self.phase += 1
        self.count = 0

    def _retry(self) -> None:
        self.retries += 1
        self.phase = 0 if self.retries <= MAX_RETRIES else PHASES.index("retreat")
        self.count = 0

    def _command(self, wp: np.ndarray, wyaw: float, grip: float) -> np.ndarray:
        d = np.clip((wp - self._target) / self.max_dpos, -1.0, 1.0)
        if self.noise > 0:
            fade = min(1.0, float(np.linalg.norm(wp - self._target)) / NOISE_FADE)
            d = np.clip(d + fade * self._rng.normal(0.0, self.noise, 3), -1.0, 1.0)
        dyaw = float(np.clip(wrap_pi(wyaw - self._yaw) / self.max_dyaw, -1.0, 1.0))
        new_t = np.clip(self._target + d * self.max_dpos, E.WORKSPACE[0], E.WORKSPACE[1])
        self._target = new_t
        self._yaw = float(np.clip(self._yaw + dyaw * self.max_dyaw, -E.YAW_LIMIT, E.YAW_LIMIT))
        return np.array([d[0], d[1], d[2], dyaw, grip], dtype=np.float32)
