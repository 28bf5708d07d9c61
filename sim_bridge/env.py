"""The pybullet UR5e tabletop environment: "put X in/on Y" with distractors.

It implements :class:`skillmemo.protocol.contracts.MultiTaskEnv` (``set_task`` takes
``"lemon->bowl"``, ``"put lemon in bowl"`` or a :class:`~.tasks.Task`).

Control (10 Hz by default, 240 Hz physics, so 24 physics steps per control step)::

    action (5,) float32 in [-1, 1]:
        [0:3]  dx, dy, dz   end-effector (TCP) translation, times ``max_dpos`` metres
        [3]    dyaw         rotation about the world z axis, times ``max_dyaw`` radians
        [4]    grip         > 0 closes the gripper (force-limited, friction grasp), <= 0 opens it

The deltas move a *commanded* TCP target (clipped to ``WORKSPACE``), not the measured pose,
so tracking lag does not accumulate.  The gripper always points straight down; only its yaw
turns.  Each control step solves IK for the target (pybullet's damped least squares, seeded
with the previous solution; the target is expressed in the robot base frame, as pybullet's IK
expects when ``currentPositions`` is given), then drives the arm joints with high-gain
position control along a linear joint-space interpolation over the physics substeps.

Observation (70,) float32, names in :data:`OBS_NAMES`; [0:62] in the world frame::

    [0:3]    ee_x, ee_y, ee_z            measured TCP position (m)
    [3:5]    ee_sin_yaw, ee_cos_yaw      gripper yaw
    [5]      gripper_opening             finger gap / MAX_OPENING, 0 closed .. 1 open
    [6:46]   5 object slots, in OBJECTS order, 8 each:
             present, x, y, z, qx, qy, qz, qw   (quaternion with qw >= 0; zeros when absent)
    [46:62]  4 receptacle slots, in RECEPTACLES order, 4 each:
             present, x, y, z                 (the centre of its base on the table; zeros when absent)
    [62:70]  goal features of the current task, relative to the TCP:
             obj_dx, obj_dy, obj_dz          task object position minus TCP position (m)
             rec_dx, rec_dy, rec_dz          task receptacle (base centre) minus TCP position (m)
             obj_sin2yaw, obj_cos2yaw        sin/cos of twice the task object's long-axis yaw relative
                                             to the gripper yaw (0, 1 for objects without one)

With ``TabletopConfig.goal_features="all"`` the observation is (99,) instead: [0:62] as above, then
the same egocentric features for every slot, with no selection by the task (zeros for an absent
item), names in :data:`OBS_NAMES_ALL`::

    [62:77]  <object>_dx, _dy, _dz          for the 5 objects in OBJECTS order, minus the TCP (m)
    [77:89]  <receptacle>_dx, _dy, _dz      for the 4 receptacles in RECEPTACLES order, minus the TCP
    [89:99]  <object>_sin2yaw, _cos2yaw     twice the object's long-axis yaw relative to the gripper
                                            (0, 1 for objects without one or absent)

so only the task tokens say which object and receptacle matter (the routing, not the
observation, then has to carry the task).

The goal features repeat information of the slots, selected by the task and put in the TCP's
frame of reference (egocentric), which is what a policy has to compute to act: with 100 demos
per task a policy does not learn the slot selection and subtraction across random layouts
and distractors (measured: an MLP-BC goes 0/20 -> 6/20 on seen tasks from this alone).

Objects absent from a scene are parked off the table and their slots read zero, so a slot's
meaning never changes: the task tokens say which slots matter.

An episode ends (``done``) when the success predicate (see :mod:`.scene`) has held for
``success_hold_steps`` consecutive control steps, when the target object falls off the table,
or at ``max_steps``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from skillmemo.protocol.config import Config, config_error, opt, validate
from skillmemo.protocol.contracts import StepResult

from . import robot as R
from .scene import (
    OBJECT_SPECS,
    RECEPTACLE_SPECS,
    Layout,
    Placement,
    create_object,
    create_receptacle,
    create_table,
    evaluate_placement,
    sample_layout,
)
from .tasks import NUM_OBJECTS, NUM_RECEPTACLES, OBJECTS, RECEPTACLES, Task, parse_task

ACTION_DIM = 5
ACTION_NAMES = ("dx", "dy", "dz", "dyaw", "grip")
OBS_NAMES: tuple[str, ...] = (
    ("ee_x", "ee_y", "ee_z", "ee_sin_yaw", "ee_cos_yaw", "gripper_opening")
    + tuple(f"{o}_{k}" for o in OBJECTS for k in ("present", "x", "y", "z", "qx", "qy", "qz", "qw"))
    + tuple(f"{r}_{k}" for r in RECEPTACLES for k in ("present", "x", "y", "z"))
    + ("obj_dx", "obj_dy", "obj_dz", "rec_dx", "rec_dy", "rec_dz", "obj_sin2yaw", "obj_cos2yaw")
)
OBS_DIM = len(OBS_NAMES)  # 70
# goal_features="all": every slot's egocentric features, no selection by the task
OBS_NAMES_ALL: tuple[str, ...] = (
    OBS_NAMES[:62]
    + tuple(f"{o}_d{k}" for o in OBJECTS for k in "xyz")
    + tuple(f"{r}_d{k}" for r in RECEPTACLES for k in "xyz")
    + tuple(f"{o}_{k}" for o in OBJECTS for k in ("sin2yaw", "cos2yaw"))
)
OBS_DIM_ALL = len(OBS_NAMES_ALL)  # 99
EE_SLICE = slice(0, 6)
OBJ_OFFSET, OBJ_STRIDE = 6, 8
REC_OFFSET, REC_STRIDE = OBJ_OFFSET + NUM_OBJECTS * OBJ_STRIDE, 4
GOAL_OFFSET = REC_OFFSET + NUM_RECEPTACLES * REC_STRIDE  # 62
GOAL_SLICE = slice(GOAL_OFFSET, GOAL_OFFSET + 8)

WORKSPACE = np.array([[0.20, -0.45, 0.012], [0.80, 0.45, 0.35]])  # (2, 3) lower, upper TCP bounds (m)
YAW_LIMIT = math.pi  # rad, |commanded yaw| bound
CAMERA_EYE = (1.15, 0.0, 0.75)
CAMERA_TARGET = (0.48, 0.0, 0.0)


def obj_slot(name: str) -> slice:
    i = OBJ_OFFSET + OBJECTS.index(name) * OBJ_STRIDE
    return slice(i, i + OBJ_STRIDE)


def rec_slot(name: str) -> slice:
    i = REC_OFFSET + RECEPTACLES.index(name) * REC_STRIDE
    return slice(i, i + REC_STRIDE)


@dataclass
class TabletopConfig(Config):
    """Settings of :class:`TabletopEnv`; validated on construction (errors name ``TabletopConfig.field=value``)."""

    task: str = opt("strawberry->bowl", "instruction: 'put X in/on Y' or 'X->Y'")
    control_hz: float = opt(10.0, "control rate (Hz); must divide physics_hz; 10-20", min=1.0, max=60.0)
    physics_hz: float = opt(240.0, "physics rate (Hz)", min=60.0, max=2000.0)
    max_steps: int = opt(120, "control steps before an episode times out", min=1)
    n_distractor_objects: int = opt(2, f"objects besides the target (0-{NUM_OBJECTS - 1})", min=0, max=NUM_OBJECTS - 1)
    n_distractor_receptacles: int = opt(2, f"receptacles besides the target (0-{NUM_RECEPTACLES - 1})", min=0, max=NUM_RECEPTACLES - 1)
    max_dpos: float = opt(0.04, "TCP translation per control step at |action|=1 (m)", gt=0.0)
    max_dyaw: float = opt(0.3, "yaw change per control step at |action|=1 (rad)", gt=0.0)
    gripper_force: float = opt(40.0, "force limit of each finger motor (N)", gt=0.0)
    success_hold_steps: int = opt(3, "control steps the success predicate must hold to end the episode", min=1)
    randomize_start: bool = opt(True, "randomise the initial TCP pose by the seed")
    solver_iterations: int = opt(15, "pybullet constraint solver iterations", min=1)
    ik_iterations: int = opt(100, "max IK iterations per control step", min=1)
    camera: bool = opt(False, "render an RGB image into info['rgb'] every step (TinyRenderer)")
    camera_width: int = opt(96, "camera image width (px)", min=8, max=1024)
    camera_height: int = opt(96, "camera image height (px)", min=8, max=1024)
    goal_features: str = opt("task", "egocentric goal features: 'task' (the task's object and receptacle, 70-d observation) or "
                             "'all' (every object and receptacle, no selection by the task, 99-d)", choices=("task", "all"))

    def __post_init__(self):
        validate(self)
        try:
            parse_task(self.task)
        except ValueError as e:
            raise config_error(self, "task", f"is not a task: {e}") from None
        ratio = self.physics_hz / self.control_hz
        if abs(ratio - round(ratio)) > 1e-9:
            raise config_error(self, "control_hz", f"must divide physics_hz={self.physics_hz}")

    @property
    def substeps(self) -> int:
        return int(round(self.physics_hz / self.control_hz))

    @classmethod
    def help(cls) -> dict[str, str]:
        return {f.name: f.metadata.get("help", "") for f in fields(cls)}


def topdown_quat(yaw: float) -> tuple:
    """Quaternion (x, y, z, w) of the TCP pointing straight down, turned by ``yaw`` about world z.

    R = Rz(yaw) * Rx(pi) = [[cy, sy, 0], [sy, -cy, 0], [0, 0, -1]], quaternion (cos(yaw/2), sin(yaw/2), 0, 0).
    """
    return (math.cos(yaw / 2.0), math.sin(yaw / 2.0), 0.0, 0.0)


def yaw_of_topdown(quat) -> float:
    """Yaw of a (roughly) top-down TCP orientation: the angle of its x axis in the world xy plane."""
    x, y, z, w = quat
    # first column of the rotation matrix
    c0x = 1 - 2 * (y * y + z * z)
    c0y = 2 * (x * y + z * w)
    return math.atan2(c0y, c0x)


class TabletopEnv:
    """UR5e + parallel gripper, pybullet DIRECT. See the module docstring for spaces and timing."""

    obs_dim: int = OBS_DIM
    action_dim: int = ACTION_DIM
    obs_names: tuple[str, ...] = OBS_NAMES
    action_names: tuple[str, ...] = ACTION_NAMES

    def __init__(self, config: TabletopConfig | None = None, **overrides: Any):
        from ._pybullet import import_pybullet

        p = import_pybullet()
        self._pb = p
        if config is None:
            config = TabletopConfig(**overrides)
        elif overrides:
            config = TabletopConfig(**{**config.to_dict(), **overrides})
        self.config = config
        if config.goal_features == "all":  # per instance: the class attributes describe the default observation
            self.obs_dim, self.obs_names = OBS_DIM_ALL, OBS_NAMES_ALL
        self.control_hz = float(config.control_hz)
        self.max_steps = int(config.max_steps)
        self._task = parse_task(config.task)
        self.render_count = 0  # how many camera images were rendered (tests check it stays 0 by default)

        self.client = c = p.connect(p.DIRECT)
        self._build_world()
        self.world_builds = 1  # how many times the world was built (tests read it)
        self._seed_rng = np.random.default_rng()
        self.layout: Layout | None = None
        self.seed: int | None = None
        self._view = p.computeViewMatrix(CAMERA_EYE, CAMERA_TARGET, [0, 0, 1], physicsClientId=c)
        self._proj = p.computeProjectionMatrixFOV(55, config.camera_width / config.camera_height, 0.05, 4.0, physicsClientId=c)
        self._steps = 0
        self._hold = 0
        self._closed = False

    def _build_world(self) -> None:
        """Create the world from nothing: physics settings, table, robot, every object and receptacle.

        :meth:`reset` calls it after ``resetSimulation`` so an episode never inherits engine state from
        the episodes before it. ``restoreState`` of a saved pristine state is not enough: it does not
        clear the contact manifolds left by the last step (measured: 12 contact points survive it), so
        the solver's warm start, and mid-episode physics, depended on the worker's history.
        Cost: reset went from 4-6 ms to 61-71 ms (load 10, 2 cores), about a tenth of a 120-step episode.
        """
        p, c, config = self._pb, self.client, self.config
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(1.0 / config.physics_hz, physicsClientId=c)
        p.setPhysicsEngineParameter(
            numSolverIterations=config.solver_iterations, deterministicOverlappingPairs=1, physicsClientId=c
        )
        self.table = create_table(c)
        self.robot = p.loadURDF(R.urdf_path(), [0, 0, 0], [0, 0, 0, 1], useFixedBase=True,
                                flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        joints = {p.getJointInfo(self.robot, i, physicsClientId=c)[1].decode(): i for i in range(p.getNumJoints(self.robot, physicsClientId=c))}
        links = {p.getJointInfo(self.robot, i, physicsClientId=c)[12].decode(): i for i in range(p.getNumJoints(self.robot, physicsClientId=c))}
        self._arm = [joints[j] for j in R.ARM_JOINTS]
        self._fingers = [joints[j] for j in R.FINGER_JOINTS]
        self._tcp = links[R.TCP_LINK]
        self._movable = [i for i in range(p.getNumJoints(self.robot, physicsClientId=c))
                         if p.getJointInfo(self.robot, i, physicsClientId=c)[2] != p.JOINT_FIXED]
        self._arm_in_movable = [self._movable.index(j) for j in self._arm]
        self._arm_forces = [150.0, 150.0, 150.0, 28.0, 28.0, 28.0]
        for f in self._fingers:
            p.changeDynamics(self.robot, f, lateralFriction=1.5, spinningFriction=0.01, frictionAnchor=1, physicsClientId=c)
        # Parking: absent items wait off the table (objects on a shelf of their own).
        shelf = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.2, 1.0, 0.02], physicsClientId=c)
        p.createMultiBody(0, shelf, -1, [-1.5, 0, -0.02], physicsClientId=c)
        self._park_obj = {o: (-1.5, -0.8 + 0.4 * i, OBJECT_SPECS[o].half_height + 0.001) for i, o in enumerate(OBJECTS)}
        self._park_rec = {r: (-2.5, -0.9 + 0.6 * i, 0.0) for i, r in enumerate(RECEPTACLES)}
        self.objects = {o: create_object(c, o, self._park_obj[o]) for o in OBJECTS}
        self._inertia = {o: p.getDynamicsInfo(b, -1, physicsClientId=c)[2] for o, b in self.objects.items()}
        self.receptacles = {r: create_receptacle(c, r, self._park_rec[r]) for r in RECEPTACLES}
        self._rec_collidable = [self.receptacles[r] for r in RECEPTACLES if RECEPTACLE_SPECS[r].kind != "spot"]
        self._home = self._solve_home()

    # ----------------------------------------------------------------- task
    @property
    def task(self) -> str:
        return self._task.text

    @property
    def task_tokens(self) -> np.ndarray:
        return self._task.tokens

    @property
    def task_spec(self) -> Task:
        return self._task

    def set_task(self, task: "str | Task") -> None:
        """Change the instruction; takes effect at the next :meth:`reset`."""
        self._task = parse_task(task)

    # ----------------------------------------------------------------- kinematics
    def _solve_home(self) -> list[float]:
        p, c = self._pb, self.client
        for j, q in zip(self._arm, R.HOME_JOINTS):
            p.resetJointState(self.robot, j, q, physicsClientId=c)
        return [p.getJointState(self.robot, j, physicsClientId=c)[0] for j in self._movable]

    def _ik(self, pos, yaw, seed_q) -> list[float]:
        p, c = self._pb, self.client
        # pybullet's IK with currentPositions reads the target in the *base* frame: transform it.
        bpos, born = p.getBasePositionAndOrientation(self.robot, physicsClientId=c)
        ipos, iorn = p.invertTransform(bpos, born)
        lpos, lorn = p.multiplyTransforms(ipos, iorn, list(pos), topdown_quat(yaw))
        q = p.calculateInverseKinematics(
            self.robot, self._tcp, lpos, lorn, currentPositions=list(seed_q),
            maxNumIterations=self.config.ik_iterations, residualThreshold=1e-5, physicsClientId=c,
        )
        return list(q)

    def ee_pose(self) -> tuple[np.ndarray, float]:
        """Measured TCP position (3,) and yaw."""
        ls = self._pb.getLinkState(self.robot, self._tcp, computeForwardKinematics=True, physicsClientId=self.client)
        return np.asarray(ls[4], dtype=np.float64), yaw_of_topdown(ls[5])

    def gripper_opening(self) -> float:
        """Gap between the finger pads (m)."""
        st = self._pb.getJointStates(self.robot, self._fingers, physicsClientId=self.client)
        return float(st[0][0] + st[1][0])

    # ----------------------------------------------------------------- reset / step
    def reset(self, seed: int | None = None, options: Mapping[str, Any] | None = None) -> np.ndarray:
        """Lay out a new scene (deterministic by ``seed``) and return the first observation (70,).

        ``options={"layout": Layout}`` places a given scene instead of sampling one (it must hold
        the task's object and receptacle); the seed still draws the start pose.
        """
        p, c, cfg = self._pb, self.client, self.config
        layout = self._layout_option(options)
        if seed is None:
            seed = int(self._seed_rng.integers(0, 2**31 - 1))
        self.seed = int(seed)
        rng = np.random.default_rng(self.seed)
        # A fresh world every episode: history-independent, bit for bit (see _build_world).
        p.resetSimulation(physicsClientId=c)
        self._build_world()
        self.world_builds += 1
        task = self._task
        if layout is None:
            layout = sample_layout(rng, task.obj, task.receptacle, cfg.n_distractor_objects, cfg.n_distractor_receptacles)
        self.layout = layout
        for name, (x, y) in self.layout.receptacles.items():
            p.resetBasePositionAndOrientation(self.receptacles[name], [x, y, 0.0], [0, 0, 0, 1], physicsClientId=c)
        for name, body in self.objects.items():
            # Absent objects wait on their parking shelf, static and without collisions: no physics cost.
            present = name in self.layout.objects
            p.setCollisionFilterGroupMask(body, -1, 1 if present else 0, -1 if present else 0, physicsClientId=c)
            if present:  # mass 0 makes a body static; the original mass and inertia bring it back
                p.changeDynamics(body, -1, mass=OBJECT_SPECS[name].mass, localInertiaDiagonal=self._inertia[name], physicsClientId=c)
            else:
                p.changeDynamics(body, -1, mass=0.0, physicsClientId=c)
        for name, (x, y, yaw) in self.layout.objects.items():
            z = OBJECT_SPECS[name].half_height + 0.0005
            p.resetBasePositionAndOrientation(self.objects[name], [x, y, z], p.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=c)
        if cfg.randomize_start:
            start = np.array([rng.uniform(0.38, 0.5), rng.uniform(-0.12, 0.12), rng.uniform(0.2, 0.28)])
            start_yaw = float(rng.uniform(-0.4, 0.4))
        else:
            start, start_yaw = np.array([0.45, 0.0, 0.25]), 0.0
        q = self._home
        for _ in range(3):  # a few IK rounds from home: exact start pose
            q = self._ik(start, start_yaw, q)
        q[-2:] = [R.MAX_OPENING / 2, R.MAX_OPENING / 2]
        for j, v in zip(self._movable, q):
            p.resetJointState(self.robot, j, v, 0.0, physicsClientId=c)
        self._q_cmd = list(q)
        self._target = start.copy()
        self._target_yaw = start_yaw
        self._closed = False
        self._drive(self._q_cmd, self._q_cmd, steps=max(1, cfg.substeps // 2))  # let objects settle
        self._steps = 0
        self._hold = 0
        return self._obs()

    def _layout_option(self, options: Mapping[str, Any] | None) -> Layout | None:
        if options is None:
            return None
        unknown = sorted(set(options) - {"layout"})
        if unknown:
            raise ValueError(f"TabletopEnv.reset options {unknown} are not known; known: ['layout']")
        layout = options.get("layout")
        if layout is None:
            return None
        if not isinstance(layout, Layout):
            raise ValueError(f"TabletopEnv.reset options['layout']={layout!r}: expected a scene.Layout")
        bad_o = sorted(set(layout.objects) - set(OBJECTS))
        bad_r = sorted(set(layout.receptacles) - set(RECEPTACLES))
        if bad_o or bad_r:
            raise ValueError(f"TabletopEnv.reset options['layout'] names unknown objects {bad_o} / receptacles {bad_r}")
        if self._task.obj not in layout.objects or self._task.receptacle not in layout.receptacles:
            raise ValueError(f"TabletopEnv.reset options['layout'] lacks the task's {self._task.obj!r} or {self._task.receptacle!r}")
        return layout

    def _drive(self, q_from, q_to, steps: int) -> None:
        p, c = self._pb, self.client
        arm_from = np.asarray([q_from[i] for i in self._arm_in_movable])
        arm_to = np.asarray([q_to[i] for i in self._arm_in_movable])
        finger_target = 0.0 if self._closed else R.MAX_OPENING / 2
        p.setJointMotorControlArray(self.robot, self._fingers, p.POSITION_CONTROL,
                                    targetPositions=[finger_target] * 2, forces=[self.config.gripper_force] * 2,
                                    physicsClientId=c)
        for k in range(steps):
            qk = arm_from + (arm_to - arm_from) * ((k + 1) / steps)
            p.setJointMotorControlArray(self.robot, self._arm, p.POSITION_CONTROL, targetPositions=qk.tolist(),
                                        forces=self._arm_forces, positionGains=[0.3] * 6, physicsClientId=c)
            p.stepSimulation(physicsClientId=c)

    def step(self, action: np.ndarray) -> StepResult:
        cfg = self.config
        if self.layout is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},) = {ACTION_NAMES}, got {np.shape(action)}")
        if not np.isfinite(a).all():
            raise ValueError(f"action has NaN or Inf: {a.tolist()}")
        a = np.clip(a, -1.0, 1.0)
        self._target = np.clip(self._target + a[:3] * cfg.max_dpos, WORKSPACE[0], WORKSPACE[1])
        self._target_yaw = float(np.clip(self._target_yaw + a[3] * cfg.max_dyaw, -YAW_LIMIT, YAW_LIMIT))
        self._closed = bool(a[4] > 0.0)
        q_new = self._ik(self._target, self._target_yaw, self._q_cmd)
        self._drive(self._q_cmd, q_new, cfg.substeps)
        self._q_cmd = q_new
        self._steps += 1

        obs = self._obs()
        placement = self.placement()
        success = placement.success
        self._hold = self._hold + 1 if success else 0
        obj_pos = obs[obj_slot(self._task.obj)][1:4]
        fell = bool(obj_pos[2] < -0.05)
        done = self._hold >= cfg.success_hold_steps or fell or self._steps >= self.max_steps
        info: dict[str, Any] = {"step": self._steps, "fell": fell, "placement": placement}
        if cfg.camera:
            info["rgb"] = self.render()
        return StepResult(obs=obs, done=bool(done), success=bool(success), info=info)

    # ----------------------------------------------------------------- state
    def _obs(self) -> np.ndarray:
        p, c = self._pb, self.client
        o = np.zeros(self.obs_dim, dtype=np.float32)
        pos, yaw = self.ee_pose()
        o[0:3] = pos
        o[3], o[4] = math.sin(yaw), math.cos(yaw)
        o[5] = self.gripper_opening() / R.MAX_OPENING
        for name in self.layout.objects:
            bpos, q = p.getBasePositionAndOrientation(self.objects[name], physicsClientId=c)
            s = obj_slot(name).start
            o[s] = 1.0
            o[s + 1 : s + 4] = bpos
            q = np.asarray(q)
            o[s + 4 : s + 8] = -q if q[3] < 0 else q
        for name, (x, y) in self.layout.receptacles.items():
            s = rec_slot(name).start
            o[s : s + 4] = (1.0, x, y, 0.0)
        if self.config.goal_features == "all":
            return self._all_goal_features(o, yaw)
        task = self._task
        so, sr = obj_slot(task.obj).start, rec_slot(task.receptacle).start
        g = GOAL_OFFSET
        if o[so] > 0.5:
            o[g : g + 3] = o[so + 1 : so + 4] - o[0:3]
        if o[sr] > 0.5:
            o[g + 3 : g + 6] = o[sr + 1 : sr + 4] - o[0:3]
        d = 0.0
        if OBJECT_SPECS[task.obj].yaw_sensitive and o[so] > 0.5:
            qx, qy, qz, qw = (float(v) for v in o[so + 4 : so + 8])
            d = math.atan2(2 * (qx * qy + qz * qw), 1 - 2 * (qy * qy + qz * qz)) - yaw
        o[g + 6], o[g + 7] = math.sin(2 * d), math.cos(2 * d)
        return o

    def _all_goal_features(self, o: np.ndarray, yaw: float) -> np.ndarray:
        """Fill [62:99] of ``o`` (slots already filled) for goal_features="all" (module docstring)."""
        g_obj, g_rec = GOAL_OFFSET, GOAL_OFFSET + 3 * NUM_OBJECTS  # 62, 77
        g_yaw = g_rec + 3 * NUM_RECEPTACLES  # 89
        for i, name in enumerate(OBJECTS):
            s = obj_slot(name).start
            d = 0.0
            if o[s] > 0.5:
                o[g_obj + 3 * i : g_obj + 3 * i + 3] = o[s + 1 : s + 4] - o[0:3]
                if OBJECT_SPECS[name].yaw_sensitive:
                    qx, qy, qz, qw = (float(v) for v in o[s + 4 : s + 8])
                    d = math.atan2(2 * (qx * qy + qz * qw), 1 - 2 * (qy * qy + qz * qz)) - yaw
            o[g_yaw + 2 * i], o[g_yaw + 2 * i + 1] = math.sin(2 * d), math.cos(2 * d)
        for i, name in enumerate(RECEPTACLES):
            s = rec_slot(name).start
            if o[s] > 0.5:
                o[g_rec + 3 * i : g_rec + 3 * i + 3] = o[s + 1 : s + 4] - o[0:3]
        return o

    def placement(self, obj: str | None = None, receptacle: str | None = None) -> Placement:
        """The success predicate's parts for ``obj`` in/on ``receptacle`` (default: the task's)."""
        obj = obj or self._task.obj
        receptacle = receptacle or self._task.receptacle
        if self.layout is None or obj not in self.layout.objects or receptacle not in self.layout.receptacles:
            return Placement(False, True, True, False, False, False)
        return evaluate_placement(
            self.client, self.objects[obj], obj, self.receptacles[receptacle], receptacle,
            self.layout.receptacles[receptacle], self.table, self.robot, self._rec_collidable,
        )

    def object_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        pos, q = self._pb.getBasePositionAndOrientation(self.objects[name], physicsClientId=self.client)
        return np.asarray(pos), np.asarray(q)

    def receptacle_xy(self, name: str) -> np.ndarray:
        return np.asarray(self.layout.receptacles[name])

    def place_object(self, name: str, pos, yaw: float = 0.0) -> None:
        """Teleport an object (tests and tools); it must be present in the current layout."""
        if self.layout is None or name not in self.layout.objects:
            raise ValueError(f"object {name!r} is not in the current scene")
        p = self._pb
        p.resetBasePositionAndOrientation(self.objects[name], list(pos), p.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=self.client)
        p.resetBaseVelocity(self.objects[name], [0, 0, 0], [0, 0, 0], physicsClientId=self.client)

    def settle(self, seconds: float = 1.0) -> None:
        """Advance physics with the arm holding its command (tests and tools)."""
        n = max(1, int(round(seconds * self.config.physics_hz)))
        self._drive(self._q_cmd, self._q_cmd, n)

    def body_poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """World poses of the robot links, present objects and receptacles, for visualisation."""
        p, c = self._pb, self.client
        out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for name in self.layout.objects:
            out[f"objects/{name}"] = self.object_pose(name)
        for name, (x, y) in self.layout.receptacles.items():
            out[f"receptacles/{name}"] = (np.array([x, y, 0.0]), np.array([0, 0, 0, 1.0]))
        for i in range(p.getNumJoints(self.robot, physicsClientId=c)):
            ls = p.getLinkState(self.robot, i, physicsClientId=c)
            out[f"robot/{i}"] = (np.asarray(ls[4]), np.asarray(ls[5]))
        return out

    def render(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB image from the fixed scene camera (TinyRenderer, CPU)."""
        p = self._pb
        w, h = self.config.camera_width, self.config.camera_height
        img = p.getCameraImage(w, h, self._view, self._proj, renderer=p.ER_TINY_RENDERER,
                               flags=p.ER_NO_SEGMENTATION_MASK, physicsClientId=self.client)
        self.render_count += 1
        rgba = np.asarray(img[2], dtype=np.uint8).reshape(h, w, 4)
        return rgba[:, :, :3].copy()

    def close(self) -> None:
        if self.client is not None and self.client >= 0:
            try:
                self._pb.disconnect(physicsClientId=self.client)
            except Exception:  # already disconnected
                pass
            self.client = -1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
