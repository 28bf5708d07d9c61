"""Observations on a robot: the arm's state plus object poses from perception, over Zenoh.

A lab's perception (markers, a pose estimator, a motion-capture system; in the tests the
pybullet scene, ``sim_bridge.arm.ScenePublisher``) publishes
:class:`~skillmemo.protocol.arm.PerceptionFrame` messages on ``perception_key(scene)`` at a
known rate, each stamped with the wall-clock time its poses were measured.
:class:`PerceptionSubscriber` keeps the newest one; the env refuses a frame older than its
staleness limit (the episode stops, ``info["stale"]``).  Stamps are compared with this
machine's ``time.time()``: across machines the clocks must be synchronised (PTP or chrony)
to well under the staleness limit.

:class:`TabletopObservation` turns the arm state and a frame into the tabletop's observation
vector, the one a policy trained on ``sim_bridge``'s tabletop expects (70 floats: TCP, gripper,
5 object slots, 4 receptacle slots, 8 goal features relative to the TCP; see
``sim_bridge/env.py``).  The vocabularies are configuration (``objects``, ``receptacles``), so a
lab's own objects map onto a policy's slots; ``tests/robot_bridge`` checks the vector equals the
tabletop's own for the same scene.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from skillmemo.protocol.arm import ArmState, PerceptionFrame, decode_frame, perception_key, yaw_tilt

log = logging.getLogger(__name__)

DEFAULT_OBJECTS = ("strawberry", "lemon", "corn", "butter", "chip_bucket")
DEFAULT_RECEPTACLES = ("bowl", "plate", "pot", "table")
DEFAULT_YAW_OBJECTS = ("lemon", "corn", "butter")  # objects whose long axis the grasp must align with
DEFAULT_IN_RECEPTACLES = ("bowl", "pot")  # "put X in Y"; the others are "put X on Y"


class PerceptionSubscriber:
    """The newest perception frame on ``perception_key(scene)`` of an open zenoh session."""

    def __init__(self, session, scene: str):
        self.key = perception_key(scene)
        self._lock = threading.Lock()
        self._frame: PerceptionFrame | None = None
        self._received = 0
        self.bad_frames = 0
        self._sub = session.declare_subscriber(self.key, self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            frame = decode_frame(sample.payload.to_bytes())
        except ValueError as e:
            self.bad_frames += 1
            if self.bad_frames in (1, 10, 100) or self.bad_frames % 1000 == 0:
                log.warning("perception on %s: %s (%d bad frames so far)", self.key, e, self.bad_frames)
            return
        with self._lock:
            if self._frame is None or frame.stamp >= self._frame.stamp:  # the newest measurement wins
                self._frame = frame
            self._received += 1

    @property
    def received(self) -> int:
        return self._received

    def latest(self) -> tuple[PerceptionFrame | None, float]:
        """(newest frame or None, its age in s by its stamp; inf without a frame)."""
        with self._lock:
            f = self._frame
        return f, (time.time() - f.stamp) if f is not None else math.inf

    def wait_newer(self, stamp: float, timeout: float) -> PerceptionFrame | None:
        """The first frame stamped after ``stamp``, or None after ``timeout`` seconds."""
        t_end = time.monotonic() + timeout
        while True:
            f, _ = self.latest()
            if f is not None and f.stamp > stamp:
                return f
            if time.monotonic() >= t_end:
                return None
            time.sleep(0.005)

    def close(self) -> None:
        self._sub.undeclare()


@dataclass(frozen=True)
class TabletopTask:
    """"put OBJ in/on RECEPTACLE" as indices into the observation's vocabularies."""

    obj: str
    receptacle: str
    text: str
    tokens: np.ndarray  # (2,) int64 [object index, receptacle index]

    @property
    def short(self) -> str:
        return f"{self.obj}->{self.receptacle}"


class TabletopObservation:
    """Builds the tabletop's (70,) observation from an :class:`ArmState` and a frame."""

    def __init__(self, objects=DEFAULT_OBJECTS, receptacles=DEFAULT_RECEPTACLES, yaw_objects=DEFAULT_YAW_OBJECTS,
                 in_receptacles=DEFAULT_IN_RECEPTACLES, max_opening: float = 0.085):
        self.objects, self.receptacles = tuple(objects), tuple(receptacles)
        self.yaw_objects, self.in_receptacles = frozenset(yaw_objects), frozenset(in_receptacles)
        self.max_opening = float(max_opening)
        self.obj0 = 6
        self.rec0 = self.obj0 + 8 * len(self.objects)
        self.goal0 = self.rec0 + 4 * len(self.receptacles)
        self.obs_dim = self.goal0 + 8
        self.obs_names = (
            ("ee_x", "ee_y", "ee_z", "ee_sin_yaw", "ee_cos_yaw", "gripper_opening")
            + tuple(f"{o}_{k}" for o in self.objects for k in ("present", "x", "y", "z", "qx", "qy", "qz", "qw"))
            + tuple(f"{r}_{k}" for r in self.receptacles for k in ("present", "x", "y", "z"))
            + ("obj_dx", "obj_dy", "obj_dz", "rec_dx", "rec_dy", "rec_dz", "obj_sin2yaw", "obj_cos2yaw")
        )

    def task(self, spec) -> TabletopTask:
        """A task from ``"lemon->bowl"``, ``"put lemon in bowl"`` or an object with ``obj`` / ``receptacle``."""
        if hasattr(spec, "obj") and hasattr(spec, "receptacle"):
            obj, rec = str(spec.obj), str(spec.receptacle)
        else:
            s = str(spec).strip()
            if "->" in s:
                obj, rec = (x.strip().replace(" ", "_") for x in s.split("->", 1))
            else:
                words = s.split()
                if len(words) < 4 or words[0] != "put" or not ({"in", "on"} & set(words)):
                    raise ValueError(f"task {spec!r}: use 'OBJ->RECEPTACLE' or 'put OBJ in/on RECEPTACLE'")
                k = max(i for i, w in enumerate(words) if w in ("in", "on"))
                obj, rec = "_".join(words[1:k]), "_".join(words[k + 1:])
        if obj not in self.objects or rec not in self.receptacles:
            raise ValueError(f"task {spec!r}: object must be one of {self.objects}, receptacle one of {self.receptacles}")
        prep = "in" if rec in self.in_receptacles else "on"
        text = f"put {obj.replace('_', ' ')} {prep} {rec}"
        return TabletopTask(obj, rec, text, np.array([self.objects.index(obj), self.receptacles.index(rec)], np.int64))

    def build(self, state: ArmState, frame: PerceptionFrame | None, task: TabletopTask) -> np.ndarray:
        o = np.zeros(self.obs_dim, dtype=np.float32)
        pos = state.tcp_pose[:3]
        yaw, _ = yaw_tilt(state.tcp_pose[3:])
        o[0:3] = pos
        o[3], o[4] = math.sin(yaw), math.cos(yaw)
        o[5] = state.gripper_opening / self.max_opening
        if frame is not None:
            for p in frame.objects:
                if p.name in self.objects:
                    s = self.obj0 + 8 * self.objects.index(p.name)
                    q = np.asarray(p.quat, dtype=np.float64)
                    o[s] = 1.0
                    o[s + 1: s + 4] = p.xyz
                    o[s + 4: s + 8] = -q if q[3] < 0 else q
            for p in frame.receptacles:
                if p.name in self.receptacles:
                    s = self.rec0 + 4 * self.receptacles.index(p.name)
                    o[s] = 1.0
                    o[s + 1: s + 4] = p.xyz
        so = self.obj0 + 8 * self.objects.index(task.obj)
        sr = self.rec0 + 4 * self.receptacles.index(task.receptacle)
        g = self.goal0
        if o[so] > 0.5:
            o[g: g + 3] = o[so + 1: so + 4] - o[0:3]
        if o[sr] > 0.5:
            o[g + 3: g + 6] = o[sr + 1: sr + 4] - o[0:3]
        d = 0.0
        if task.obj in self.yaw_objects and o[so] > 0.5:
            qx, qy, qz, qw = (float(v) for v in o[so + 4: so + 8])
            d = math.atan2(2 * (qx * qy + qz * qw), 1 - 2 * (qy * qy + qz * qz)) - yaw
        o[g + 6], o[g + 7] = math.sin(2 * d), math.cos(2 * d)
        return o
