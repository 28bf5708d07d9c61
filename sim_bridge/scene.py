"""Procedural objects, receptacles and table; layout sampling; the physical success predicates.

All geometry is built from pybullet primitives (sphere, capsule, cylinder, box), so nothing
needs mesh files.  Receptacles are static (mass 0): they cannot be knocked over, which keeps
the benchmark about the instruction, not about recovering a toppled bowl.  Objects are dynamic
and light; the gripper holds them by friction only.

World frame: the table top is the plane z = 0; the robot base sits at the origin; x points
away from the robot.  Object local frames: the long axis of lemon, corn and butter is local x,
so a top-down grasp closes along local y.

Success predicate for "put X in/on Y" (all must hold; see :func:`evaluate_placement`):

* **placed**: the object touches Y (for the table: touches the table and no receptacle), and
  its centre of mass lies over Y's support area (inner radius of bowl/pot, plate radius, the
  table spot's radius), and it does not touch the table when Y is a bowl, plate or pot (so an
  object leaning on the outside of a rim does not count);
* **released**: no contact with any link of the robot (fingers, palm, wrist);
* **at rest**: linear speed < ``REST_LIN`` and angular speed < ``REST_ANG``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .tasks import OBJECTS, RECEPTACLES

MAX_COMPOUND_SHAPES = 16  # pybullet's createCollisionShapeArray silently keeps only the first 16
REST_LIN = 0.05  # m/s
REST_ANG = 1.5  # rad/s

# Layout region on the table (robot base at the origin), and the reach limit from the base.
LAYOUT_X = (0.32, 0.70)
LAYOUT_Y = (-0.34, 0.34)
LAYOUT_MAX_RADIUS = 0.74
LAYOUT_GAP = 0.012  # m, free space left between the discs below
# Radius around an object's centre that the open fingers sweep at any yaw (pad gap/2 + finger
# thickness, and the finger's half width): neighbours must stay outside it, or a top-down grasp
# lands a finger on them.
FINGER_SWEEP = 0.058


@dataclass(frozen=True)
class ObjectSpec:
    name: str
    shape: str  # "sphere" | "capsule_x" | "cylinder_x" | "box" | "cylinder_z"
    size: tuple  # sphere (r,), capsule/cylinder (r, length), box (hx, hy, hz) half extents
    mass: float  # kg
    rgba: tuple
    footprint: float  # m, radius of the disc it occupies on the table
    half_height: float  # m, centre height when resting on a flat surface
    grasp_width: float  # m, width across the fingers
    yaw_sensitive: bool  # grasp must align with the long axis (local x)
    round: bool = False  # rolls: gets rolling friction

    @property
    def top(self) -> float:
        return 2.0 * self.half_height


OBJECT_SPECS: dict[str, ObjectSpec] = {
    "strawberry": ObjectSpec("strawberry", "sphere", (0.021,), 0.03, (0.85, 0.08, 0.15, 1), 0.021, 0.021, 0.042, False, True),
    "lemon": ObjectSpec("lemon", "capsule_x", (0.024, 0.03), 0.10, (0.96, 0.86, 0.12, 1), 0.039, 0.024, 0.048, True, True),
    "corn": ObjectSpec("corn", "cylinder_x", (0.019, 0.10), 0.12, (0.98, 0.72, 0.12, 1), 0.05, 0.019, 0.038, True, True),
    "butter": ObjectSpec("butter", "box", (0.036, 0.022, 0.015), 0.10, (1.0, 0.95, 0.62, 1), 0.042, 0.015, 0.044, True),
    "chip_bucket": ObjectSpec("chip_bucket", "cylinder_z", (0.031, 0.11), 0.12, (0.85, 0.25, 0.1, 1), 0.031, 0.055, 0.062, False),
}


@dataclass(frozen=True)
class ReceptacleSpec:
    name: str
    kind: str  # "container" (bowl, pot), "dish" (plate), "spot" (table)
    radius: float  # m, support radius: inner radius of a container, plate radius, table spot radius
    wall_height: float  # m, rim height above the table (0 for the table spot)
    support_z: float  # m, height of the surface an object rests on
    footprint: float  # m, radius of the disc it occupies
    rgba: tuple


WALL_T = 0.008  # m, wall and floor thickness
RECEPTACLE_SPECS: dict[str, ReceptacleSpec] = {
    "bowl": ReceptacleSpec("bowl", "container", 0.066, 0.05, WALL_T, 0.066 + WALL_T, (0.2, 0.42, 0.85, 1)),
    "plate": ReceptacleSpec("plate", "dish", 0.078, 0.018, 0.012, 0.078 + WALL_T, (0.93, 0.93, 0.9, 1)),
    "pot": ReceptacleSpec("pot", "container", 0.075, 0.085, WALL_T, 0.075 + WALL_T + 0.022, (0.32, 0.32, 0.36, 1)),
    "table": ReceptacleSpec("table", "spot", 0.07, 0.0, 0.0, 0.07, (0.3, 0.75, 0.35, 1)),
}
TABLE_HALF = (0.62, 0.75, 0.025)  # m, half extents of the table box; its top is z = 0
TABLE_CENTER = (0.42, 0.0, -0.025)


def _ring(radius: float, height: float, z0: float, n: int):
    """Boxes forming a closed wall ring of ``n`` segments: (half_extents, pos, quat) each."""
    out = []
    seg = 2.0 * (radius + WALL_T / 2) * math.tan(math.pi / n) + 0.002
    for k in range(n):
        a = 2.0 * math.pi * k / n
        rc = radius + WALL_T / 2
        pos = (rc * math.cos(a), rc * math.sin(a), z0 + height / 2)
        quat = (0.0, 0.0, math.sin(a / 2), math.cos(a / 2))
        out.append(((WALL_T / 2, seg / 2, height / 2), pos, quat))
    return out


def receptacle_shapes(spec: ReceptacleSpec):
    """Shape list of a receptacle: dicts with type, half extents / radius / length, pos, quat."""
    import pybullet as p

    shapes = []
    if spec.kind == "spot":
        return shapes  # the table spot is a marker only; objects rest on the table itself
    floor_r = spec.radius + WALL_T
    floor_h = spec.support_z
    shapes.append(dict(type=p.GEOM_CYLINDER, radius=floor_r, length=floor_h, pos=(0, 0, floor_h / 2), quat=(0, 0, 0, 1)))
    n = 12
    wall_h = spec.wall_height - floor_h
    for he, pos, quat in _ring(spec.radius, wall_h, floor_h, n):
        shapes.append(dict(type=p.GEOM_BOX, half=he, pos=pos, quat=quat))
    if spec.name == "pot":  # two handles
        for s in (1.0, -1.0):
            shapes.append(
                dict(type=p.GEOM_BOX, half=(0.011, 0.025, 0.006), pos=(s * (spec.radius + WALL_T + 0.011), 0, spec.wall_height - 0.015), quat=(0, 0, 0, 1))
            )
    if len(shapes) > MAX_COMPOUND_SHAPES:
        raise AssertionError(f"{spec.name} has {len(shapes)} shapes; pybullet keeps only the first {MAX_COMPOUND_SHAPES}")
    return shapes


def _create_compound(client: int, shapes, rgba, mass: float, pos, quat=(0, 0, 0, 1)) -> int:
    import pybullet as p

    kw = dict(
        shapeTypes=[s["type"] for s in shapes],
        radii=[s.get("radius", 0.0) for s in shapes],
        halfExtents=[list(s.get("half", (0, 0, 0))) for s in shapes],
        lengths=[s.get("length", 0.0) for s in shapes],
    )
    col = p.createCollisionShapeArray(
        **kw,
        collisionFramePositions=[list(s["pos"]) for s in shapes],
        collisionFrameOrientations=[list(s["quat"]) for s in shapes],
        physicsClientId=client,
    )
    vis = p.createVisualShapeArray(
        **kw,
        visualFramePositions=[list(s["pos"]) for s in shapes],
        visualFrameOrientations=[list(s["quat"]) for s in shapes],
        physicsClientId=client,
    )
    body = p.createMultiBody(mass, col, vis, pos, quat, physicsClientId=client)
    p.changeVisualShape(body, -1, rgbaColor=list(rgba), physicsClientId=client)
    return body


def create_receptacle(client: int, name: str, pos=(0.0, 3.0, 0.0)) -> int:
    import pybullet as p

    spec = RECEPTACLE_SPECS[name]
    if spec.kind == "spot":
        vis = p.createVisualShape(p.GEOM_CYLINDER, radius=spec.radius, length=0.001, rgbaColor=list(spec.rgba), physicsClientId=client)
        return p.createMultiBody(0, -1, vis, pos, physicsClientId=client)
    body = _create_compound(client, receptacle_shapes(spec), spec.rgba, 0.0, pos)
    p.changeDynamics(body, -1, lateralFriction=0.8, physicsClientId=client)
    return body


def create_object(client: int, name: str, pos=(0.0, 3.0, 0.05)) -> int:
    import pybullet as p

    spec = OBJECT_SPECS[name]
    rot_y = p.getQuaternionFromEuler([0, math.pi / 2, 0])  # local z -> local x for lying shapes
    if spec.shape == "sphere":
        shapes = [dict(type=p.GEOM_SPHERE, radius=spec.size[0], pos=(0, 0, 0), quat=(0, 0, 0, 1))]
    elif spec.shape == "capsule_x":
        shapes = [dict(type=p.GEOM_CAPSULE, radius=spec.size[0], length=spec.size[1], pos=(0, 0, 0), quat=rot_y)]
    elif spec.shape == "cylinder_x":
        shapes = [dict(type=p.GEOM_CYLINDER, radius=spec.size[0], length=spec.size[1], pos=(0, 0, 0), quat=rot_y)]
    elif spec.shape == "cylinder_z":
        shapes = [dict(type=p.GEOM_CYLINDER, radius=spec.size[0], length=spec.size[1], pos=(0, 0, 0), quat=(0, 0, 0, 1))]
    elif spec.shape == "box":
        shapes = [dict(type=p.GEOM_BOX, half=spec.size, pos=(0, 0, 0), quat=(0, 0, 0, 1))]
    else:  # pragma: no cover - specs are constants
        raise ValueError(spec.shape)
    body = _create_compound(client, shapes, spec.rgba, spec.mass, pos)
    p.changeDynamics(
        body,
        -1,
        lateralFriction=1.0,
        spinningFriction=0.002,
        rollingFriction=0.0015 if spec.round else 0.0,
        restitution=0.0,
        linearDamping=0.05,
        angularDamping=0.1,
        physicsClientId=client,
    )
    return body


def create_table(client: int) -> int:
    import pybullet as p

    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(TABLE_HALF), physicsClientId=client)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=list(TABLE_HALF), rgbaColor=[0.72, 0.6, 0.45, 1], physicsClientId=client)
    body = p.createMultiBody(0, col, vis, list(TABLE_CENTER), physicsClientId=client)
    p.changeDynamics(body, -1, lateralFriction=0.8, physicsClientId=client)
    return body


@dataclass
class Layout:
    """One scene: which objects and receptacles are present and where (table frame)."""

    objects: dict[str, tuple[float, float, float]]  # name -> (x, y, yaw)
    receptacles: dict[str, tuple[float, float]]  # name -> (x, y)


def sample_layout(rng: np.random.Generator, target_obj: str, target_rec: str, n_distractor_objects: int,
                  n_distractor_receptacles: int, max_tries: int = 2000) -> Layout:
    """Random non-overlapping layout with the target pair plus distractors (rejection sampling)."""
    others_o = [o for o in OBJECTS if o != target_obj]
    others_r = [r for r in RECEPTACLES if r != target_rec]
    objs = [target_obj] + [others_o[i] for i in rng.permutation(len(others_o))[:n_distractor_objects]]
    recs = [target_rec] + [others_r[i] for i in rng.permutation(len(others_r))[:n_distractor_receptacles]]
    # (name, footprint, grasp sweep, is receptacle): two items i, j need a centre distance of
    # max(sweep_i + fp_j, fp_i + sweep_j) + LAYOUT_GAP, so no neighbour sits where a finger goes.
    items = [(r, RECEPTACLE_SPECS[r].footprint, RECEPTACLE_SPECS[r].footprint, True) for r in recs] + [
        (o, OBJECT_SPECS[o].footprint, max(OBJECT_SPECS[o].footprint, FINGER_SWEEP), False) for o in objs
    ]
    for _ in range(max_tries):
        placed: list[tuple[float, float, float, float]] = []
        ok = True
        for name, fp, sw, _is_rec in items:
            for _k in range(200):
                x = rng.uniform(LAYOUT_X[0] + fp * 0.5, LAYOUT_X[1] - fp * 0.5)
                y = rng.uniform(LAYOUT_Y[0] + fp * 0.5, LAYOUT_Y[1] - fp * 0.5)
                if math.hypot(x, y) > LAYOUT_MAX_RADIUS - fp * 0.5:
                    continue
                if all(math.hypot(x - px, y - py) >= max(sw + pf, fp + ps) + LAYOUT_GAP for px, py, pf, ps in placed):
                    placed.append((x, y, fp, sw))
                    break
            else:
                ok = False
                break
        if ok:
            out_o = {}
            out_r = {}
            for (name, _fp, _sw, is_rec), (x, y, _f, _s) in zip(items, placed):
                if is_rec:
                    out_r[name] = (float(x), float(y))
                else:
                    out_o[name] = (float(x), float(y), float(rng.uniform(-math.pi, math.pi)))
            return Layout(out_o, out_r)
    raise RuntimeError(f"could not place {len(items)} items without overlap in {max_tries} tries")


@dataclass
class Placement:
    """The parts of the success predicate, for one object and one receptacle."""

    placed: bool
    released: bool
    at_rest: bool
    over_support: bool
    touching_receptacle: bool
    touching_table: bool

    @property
    def success(self) -> bool:
        return self.placed and self.released and self.at_rest


def evaluate_placement(client: int, obj_body: int, obj_name: str, rec_body: int, rec_name: str, rec_xy,
                       table_body: int, robot_body: int, receptacle_bodies) -> Placement:
    """Evaluate the physical success predicate (see the module docstring)."""
    import pybullet as p

    spec = RECEPTACLE_SPECS[rec_name]
    pos, _ = p.getBasePositionAndOrientation(obj_body, physicsClientId=client)
    lin, ang = p.getBaseVelocity(obj_body, physicsClientId=client)
    at_rest = float(np.linalg.norm(lin)) < REST_LIN and float(np.linalg.norm(ang)) < REST_ANG
    d = math.hypot(pos[0] - rec_xy[0], pos[1] - rec_xy[1])
    over = d <= spec.radius
    on_table = len(p.getContactPoints(obj_body, table_body, physicsClientId=client)) > 0
    released = len(p.getContactPoints(obj_body, robot_body, physicsClientId=client)) == 0
    if spec.kind == "spot":
        touching_rec = on_table
        touching_other = any(p.getContactPoints(obj_body, b, physicsClientId=client) for b in receptacle_bodies)
        placed = over and on_table and not touching_other
    else:
        touching_rec = len(p.getContactPoints(obj_body, rec_body, physicsClientId=client)) > 0
        placed = over and touching_rec and not on_table
    return Placement(placed, released, at_rest, over, touching_rec, on_table)
