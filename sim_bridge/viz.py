"""Rerun (``.rrd``) recordings of episodes: the robot, the objects, and what the policy did.

Entity layout, one subtree per recorded episode ``<ep>`` (e.g. ``strawberry-bowl/0``)::

    <ep>/world/robot         arm as a line strip through the link origins (live runs only)
    <ep>/world/tcp           TCP point, with <ep>/world/tcp_trail
    <ep>/world/objects/<o>   oriented box per present object
    <ep>/world/receptacles/<r>  rim and base circles
    <ep>/policy/gates/expert_<i>  gate weight of expert i per step        (telemetry "gates")
    <ep>/policy/memory/similarity mean retrieval similarity per step      (telemetry "similarity")
    <ep>/policy/weights/expert_<i>  top-k combine weight of expert i       (telemetry "weights")
    <ep>/policy/memory/reliable   1 when the memory passed the check      (telemetry "reliable")
    <ep>/policy/memory/used       1 when fused gates were applied         (telemetry "memory_used")
    <ep>/policy/action/<name>     the 5 action components
    <ep>/task/success             the success predicate per step

Timelines: ``step`` (control steps) and ``sim_time`` (seconds).  A default blueprint opens one tab
per episode (scene, gates, memory signals, actions).  Open with ``rerun FILE.rrd``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .env import ACTION_NAMES, OBJ_OFFSET, OBJ_STRIDE, REC_OFFSET, REC_STRIDE
from .scene import OBJECT_SPECS, RECEPTACLE_SPECS
from .tasks import OBJECTS, RECEPTACLES


def _half_size(name: str) -> tuple[float, float, float]:
    s = OBJECT_SPECS[name]
    if s.shape == "sphere":
        r = s.size[0]
        return (r, r, r)
    if s.shape == "capsule_x":
        return (s.size[0] + s.size[1] / 2, s.size[0], s.size[0])
    if s.shape == "cylinder_x":
        return (s.size[1] / 2, s.size[0], s.size[0])
    if s.shape == "cylinder_z":
        return (s.size[0], s.size[0], s.size[1] / 2)
    return tuple(s.size)


def _rgb(rgba) -> list[int]:
    return [int(255 * c) for c in rgba[:3]]


def _circle(x, y, z, r, n=32) -> np.ndarray:
    a = np.linspace(0, 2 * math.pi, n + 1)
    return np.stack([x + r * np.cos(a), y + r * np.sin(a), np.full_like(a, z)], axis=1)


class RerunRecorder:
    """Write episodes into one ``.rrd`` file; use :meth:`begin_episode` / :meth:`end_episode`."""

    def __init__(self, path: "str | Path", application_id: str = "skillmemo_sim"):
        import rerun as rr

        self.rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(application_id)
        self.rec.save(str(self.path))
        self._prefix = ""
        self._trail: list = []
        self._env = None
        self._hz = 10.0
        self._episodes: list[str] = []

    def begin_episode(self, name: str, env=None, task=None, control_hz: float | None = None):
        """Start episode ``name``; returns an ``on_step`` callback for :func:`.rollout.run_episode`."""
        self._prefix = name.strip("/")
        self._episodes.append(self._prefix)
        self._trail = []
        self._env = env
        self._hz = float(control_hz or (env.control_hz if env is not None else 10.0))
        if task is not None:
            self.rec.log(f"{self._prefix}/task", self.rr.TextDocument(getattr(task, "text", str(task))), static=True)
        return self.log_step

    def log_step(self, k: int, obs, action, telemetry=None, step_result=None) -> None:
        rr, rec, p = self.rr, self.rec, self._prefix
        obs = np.asarray(obs, dtype=np.float64)
        rec.set_time("step", sequence=int(k))
        rec.set_time("sim_time", duration=float(k) / self._hz)
        self._log_scene(obs)
        if self._env is not None and self._env.layout is not None:
            poses = self._env.body_poses()
            pts = [poses[f"robot/{i}"][0] for i in range(7)]  # base .. wrist_3
            pts.append(obs[0:3])
            rec.log(f"{p}/world/robot", rr.LineStrips3D([np.asarray(pts)], radii=0.02, colors=[[150, 160, 170]]))
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        for name, v in zip(ACTION_NAMES, a):
            rec.log(f"{p}/policy/action/{name}", rr.Scalars(float(v)))
        tel = telemetry or {}
        for key in ("gates", "weights"):
            if tel.get(key) is not None:
                g = np.asarray([np.nan if v is None else v for v in np.ravel(tel[key])], dtype=np.float64)
                for i, v in enumerate(g):
                    if np.isfinite(v):
                        rec.log(f"{p}/policy/{key}/expert_{i}", rr.Scalars(float(v)))
        if tel.get("similarity") is not None:
            rec.log(f"{p}/policy/memory/similarity", rr.Scalars(float(tel["similarity"])))
        if tel.get("reliable") is not None:
            rec.log(f"{p}/policy/memory/reliable", rr.Scalars(float(bool(tel["reliable"]))))
        if tel.get("memory_used") is not None:
            rec.log(f"{p}/policy/memory/used", rr.Scalars(float(bool(tel["memory_used"]))))
        if tel.get("phase") is not None:
            rec.log(f"{p}/policy/phase", rr.Scalars(float(tel["phase"])))
        if step_result is not None:
            rec.log(f"{p}/task/success", rr.Scalars(float(step_result.success)))

    def _log_scene(self, obs: np.ndarray) -> None:
        rr, rec, p = self.rr, self.rec, self._prefix
        tcp = obs[0:3]
        self._trail.append(tcp.copy())
        opening = float(obs[5]) * 0.085
        yaw = math.atan2(obs[3], obs[4])
        rec.log(f"{p}/world/tcp", rr.Points3D([tcp], radii=0.008, colors=[[30, 30, 30]]))
        rec.log(f"{p}/world/gripper", rr.Boxes3D(centers=[tcp + [0, 0, 0.03]], half_sizes=[[0.01, opening / 2 + 0.012, 0.03]],
                                                 quaternions=[[0, 0, math.sin(yaw / 2), math.cos(yaw / 2)]], colors=[[40, 40, 40]]))
        if len(self._trail) > 1:
            rec.log(f"{p}/world/tcp_trail", rr.LineStrips3D([np.asarray(self._trail)], radii=0.002, colors=[[90, 90, 200]]))
        for i, name in enumerate(OBJECTS):
            s = OBJ_OFFSET + i * OBJ_STRIDE
            if obs[s] < 0.5:
                continue
            rec.log(f"{p}/world/objects/{name}", rr.Boxes3D(centers=[obs[s + 1 : s + 4]], half_sizes=[_half_size(name)],
                                                           quaternions=[obs[s + 4 : s + 8]], colors=[_rgb(OBJECT_SPECS[name].rgba)],
                                                           labels=[name], fill_mode="solid"))
        for i, name in enumerate(RECEPTACLES):
            s = REC_OFFSET + i * REC_STRIDE
            if obs[s] < 0.5:
                continue
            spec = RECEPTACLE_SPECS[name]
            x, y = obs[s + 1], obs[s + 2]
            strips = [_circle(x, y, 0.001, spec.radius)]
            if spec.wall_height > 0:
                strips.append(_circle(x, y, spec.wall_height, spec.radius))
            rec.log(f"{p}/world/receptacles/{name}", rr.LineStrips3D(strips, radii=0.003, colors=[_rgb(spec.rgba)], labels=[name]))

    def end_episode(self, success: bool) -> None:
        self.rec.log(f"{self._prefix}/outcome", self.rr.TextLog("success" if success else "failure"))
        self._env = None

    def log_episode(self, episode, name: str | None = None) -> None:
        """Log a recorded :class:`Episode` (from MCAP): scene from its obs, telemetry from its meta."""
        tel = episode.meta.get("telemetry") or []
        self.begin_episode(name or episode.episode_id or "episode", None, episode.task, episode.meta.get("control_hz", 10.0))
        for k in range(len(episode)):
            self.log_step(k, episode.obs[k], episode.action[k], tel[k] if k < len(tel) else None)
        self.end_episode(bool(episode.success))

    def _blueprint(self):
        """One tab per episode: the 3D scene beside the gates, the memory signals and the actions."""
        import rerun.blueprint as rrb

        tabs = []
        for ep in self._episodes[:50]:  # the viewer gets slow with hundreds of tabs
            tabs.append(
                rrb.Horizontal(
                    rrb.Spatial3DView(origin=f"/{ep}/world", name="scene"),
                    rrb.Vertical(
                        rrb.TimeSeriesView(origin=f"/{ep}/policy/gates", name="gates per expert"),
                        rrb.TimeSeriesView(origin=f"/{ep}/policy/memory", name="memory: similarity, reliable, used"),
                        rrb.TimeSeriesView(origin=f"/{ep}/policy/action", name="action"),
                    ),
                    name=ep,
                )
            )
        return rrb.Blueprint(rrb.Tabs(*tabs)) if tabs else None

    def close(self) -> None:
        try:
            bp = self._blueprint()
            if bp is not None:
                self.rec.send_blueprint(bp)
            self.rec.flush()
        finally:
            self.rec.disconnect()


def episodes_to_rrd(episodes, path: "str | Path", application_id: str = "skillmemo_view") -> Path:
    """Write recorded episodes into one ``.rrd`` (``skillmemo-sim view``)."""
    r = RerunRecorder(path, application_id)
    try:
        for i, ep in enumerate(episodes):
            r.log_episode(ep, name=f"{i:03d}_{(ep.episode_id or 'episode').replace('/', '_').replace('>', '')}")
    finally:
        r.close()
    return Path(path)
