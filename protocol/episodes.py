"""Demonstration episodes and their recording format (MCAP), shared by sim_bridge and policy_client.

An episode is the time-aligned record a policy learns from::

    t:        0      1      2     ...   T-1
    obs[t]    o0     o1     o2          o_{T-1}      observed before acting at step t
    action[t] a0     a1     a2          a_{T-1}      commanded after obs[t]

Tasks are carried both as a string ("put strawberry in bowl") and as *task tokens*: a small
int vector, one token per slot of the instruction (for sim_bridge: [object, receptacle]).  A
policy that embeds each slot separately can represent an unseen combination of known slots,
which is what compositional generalisation needs; a single task id could not.

numpy only; no torch, no pybullet.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

RECORDING_FORMAT = "skillmemo.episode"
RECORDING_VERSION = 1


@dataclass
class Episode:
    obs: np.ndarray  # (T, D_obs) float32
    action: np.ndarray  # (T, D_act) float32
    task: str
    task_tokens: np.ndarray  # (K,) int64
    success: bool
    timestamps: np.ndarray  # (T,) float64, seconds since the episode started
    episode_id: str = ""
    meta: dict[str, Any] = field(default_factory=dict)  # JSON-serialisable: seed, env, obs/action names, control_hz

    def __post_init__(self):
        self.obs = np.asarray(self.obs, dtype=np.float32)
        self.action = np.asarray(self.action, dtype=np.float32)
        self.task_tokens = np.asarray(self.task_tokens, dtype=np.int64).reshape(-1)
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        if self.obs.ndim != 2 or self.action.ndim != 2:
            raise ValueError(f"episode obs {self.obs.shape} and action {self.action.shape} must be 2-D (T, D)")
        T = self.obs.shape[0]
        if self.action.shape[0] != T or self.timestamps.shape[0] != T:
            raise ValueError(
                f"episode length mismatch: obs {T}, action {self.action.shape[0]}, timestamps {self.timestamps.shape[0]}"
            )
        if not (np.isfinite(self.obs).all() and np.isfinite(self.action).all()):
            raise ValueError(f"episode {self.episode_id!r} has NaN or Inf in obs or action")

    def __len__(self) -> int:
        return int(self.obs.shape[0])


# --------------------------------------------------------------------------------------------
# MCAP recording format
#
# One file holds any number of episodes.  Per episode, in write order:
#
#   /skillmemo/episode   one header message (JSON, schema ``skillmemo.EpisodeHeader``):
#                        index in file, episode_id, task, task_tokens, success, length T,
#                        obs_dim, action_dim, meta
#   /skillmemo/step      T messages (JSON, schema ``skillmemo.EpisodeStep``): index, step k,
#                        t (seconds since the episode start), obs (D_obs floats), action (D_act)
#
# Log times are nanoseconds: episode start + t.  Each episode starts after the previous one
# ended, so a generic viewer (Foxglove, ``mcap cat``) plays a file as one monotonic timeline.
# float32 values round-trip exactly (a float32 printed as a double is exact).  The header's
# ``length`` lets the reader detect missing steps; a missing MCAP footer means a truncated file.
# --------------------------------------------------------------------------------------------

import json as _json
import os as _os
import time as _time
from pathlib import Path as _Path

EPISODE_TOPIC = "/skillmemo/episode"
STEP_TOPIC = "/skillmemo/step"
MCAP_PROFILE = "skillmemo"

EPISODE_HEADER_SCHEMA = {
    "title": "skillmemo.EpisodeHeader",
    "type": "object",
    "properties": {
        "format": {"type": "string", "const": RECORDING_FORMAT},
        "version": {"type": "integer"},
        "index": {"type": "integer", "description": "episode index within this file"},
        "episode_id": {"type": "string"},
        "task": {"type": "string"},
        "task_tokens": {"type": "array", "items": {"type": "integer"}},
        "success": {"type": "boolean"},
        "length": {"type": "integer", "description": "number of steps T"},
        "obs_dim": {"type": "integer"},
        "action_dim": {"type": "integer"},
        "meta": {"type": "object"},
    },
    "required": ["format", "version", "index", "episode_id", "task", "task_tokens", "success", "length", "obs_dim", "action_dim"],
}
EPISODE_STEP_SCHEMA = {
    "title": "skillmemo.EpisodeStep",
    "type": "object",
    "properties": {
        "index": {"type": "integer", "description": "episode index within this file"},
        "step": {"type": "integer"},
        "t": {"type": "number", "description": "seconds since the episode started"},
        "obs": {"type": "array", "items": {"type": "number"}},
        "action": {"type": "array", "items": {"type": "number"}},
    },
    "required": ["index", "step", "t", "obs", "action"],
}


class EpisodeFormatError(ValueError):
    """A recording is not a readable SkillMemo episode file (garbage, truncated, wrong schema)."""


def jsonable(v: Any, strict: bool = False) -> Any:
    """``v`` as JSON data: dict keys to str, tuples and arrays to lists, numpy scalars to Python.

    ``strict`` (telemetry, see :mod:`.rollout`): NaN and Inf become None and anything else that is
    not JSON becomes its ``str``, so the result is strict JSON; otherwise they are left as they are.
    """
    if isinstance(v, dict):
        return {str(k): jsonable(x, strict) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [jsonable(x, strict) for x in v]
    if isinstance(v, np.ndarray):
        return jsonable(v.tolist(), strict)
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        v = v.item()
    if not strict:
        return v
    if isinstance(v, float) and not np.isfinite(v):
        return None
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return str(v)


class EpisodeWriter:
    """Write episodes to one MCAP file: ``with EpisodeWriter(path) as w: w.write(ep)``.

    The file is written as ``PATH.partial`` and renamed to ``PATH`` by :meth:`close`, so a file
    under its final name is always complete: an interrupted writer (an exception in the ``with``
    block, Ctrl-C, a killed process) leaves no cut-off MCAP for a reader of the folder to trip on.
    Leaving the ``with`` block by an exception discards the partial file.
    """

    def __init__(self, path: "str | _os.PathLike", compression: str = "zstd"):
        from mcap.writer import CompressionType, Writer

        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise ValueError(f"compression={compression!r} is not one of {sorted(comp)}")
        self.path = _Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(self.path.name + ".partial")
        self._f = open(self._tmp, "wb")
        self._w = Writer(self._f, compression=comp[compression])
        self._w.start(profile=MCAP_PROFILE, library=f"skillmemo/{RECORDING_FORMAT}.v{RECORDING_VERSION}")
        hs = self._w.register_schema("skillmemo.EpisodeHeader", "jsonschema", _json.dumps(EPISODE_HEADER_SCHEMA).encode())
        ss = self._w.register_schema("skillmemo.EpisodeStep", "jsonschema", _json.dumps(EPISODE_STEP_SCHEMA).encode())
        self._hc = self._w.register_channel(EPISODE_TOPIC, "json", hs)
        self._sc = self._w.register_channel(STEP_TOPIC, "json", ss)
        self._w.add_metadata("skillmemo", {"format": RECORDING_FORMAT, "version": str(RECORDING_VERSION)})
        self._next_ns = _time.time_ns()
        self.count = 0
        self._closed = False

    def write(self, episode: Episode) -> None:
        if self._closed:
            raise ValueError(f"EpisodeWriter({self.path}) is closed")
        if not isinstance(episode, Episode):
            raise TypeError(f"expected an Episode, got {type(episode).__name__}")
        T = len(episode)
        start = max(self._next_ns, _time.time_ns())
        header = {
            "format": RECORDING_FORMAT,
            "version": RECORDING_VERSION,
            "index": self.count,
            "episode_id": episode.episode_id,
            "task": episode.task,
            "task_tokens": episode.task_tokens.tolist(),
            "success": bool(episode.success),
            "length": T,
            "obs_dim": int(episode.obs.shape[1]),
            "action_dim": int(episode.action.shape[1]),
            "meta": jsonable(episode.meta),
        }
        self._w.add_message(self._hc, start, _json.dumps(header).encode(), start, self.count)
        obs, act, ts = episode.obs.tolist(), episode.action.tolist(), episode.timestamps.tolist()
        last = start
        for k in range(T):
            t_ns = start + max(0, int(round(ts[k] * 1e9)))
            last = max(last, t_ns)
            msg = {"index": self.count, "step": k, "t": ts[k], "obs": obs[k], "action": act[k]}
            self._w.add_message(self._sc, last, _json.dumps(msg, separators=(",", ":")).encode(), last, k)
        self._next_ns = last + 1_000_000  # the next episode starts 1 ms after this one ended
        self.count += 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """An MCAP metadata record ``name`` (string to string) in this file; :func:`read_metadata`
        reads it back.  Written with the file, so it is under the final name only if the file is."""
        if self._closed:
            raise ValueError(f"EpisodeWriter({self.path}) is closed")
        self._w.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def close(self) -> None:
        """Finish the file and move it to its final name."""
        if not self._closed:
            self._closed = True
            try:
                self._w.finish()
            finally:
                self._f.close()
            _os.replace(self._tmp, self.path)

    def discard(self) -> None:
        """Drop what was written: nothing appears under the final name."""
        if not self._closed:
            self._closed = True
            self._f.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "EpisodeWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.discard()


def write_episodes(path: "str | _os.PathLike", episodes) -> int:
    """Write ``episodes`` to one MCAP file; returns how many were written."""
    with EpisodeWriter(path) as w:
        for ep in episodes:
            w.write(ep)
        return w.count


def _episode_files(path: "str | _os.PathLike") -> list[_Path]:
    p = _Path(path)
    if p.is_dir():
        files = sorted(p.glob("*.mcap"))
        if not files:
            raise EpisodeFormatError(f"{p}: directory holds no .mcap files")
        return files
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such episode file or directory")
    return [p]


def _iter_file(path: _Path):
    from mcap.records import Channel, Footer, Message, Schema
    from mcap.stream_reader import StreamReader

    channels: dict[int, str] = {}
    headers: dict[int, dict] = {}
    steps: dict[int, list] = {}
    order: list[int] = []
    saw_footer = False
    try:
        with open(path, "rb") as f:
            for rec in StreamReader(f, validate_crcs=True).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    topic = channels.get(rec.channel_id)
                    if topic == EPISODE_TOPIC:
                        h = _json.loads(rec.data)
                        if h.get("format") != RECORDING_FORMAT or int(h.get("version", -1)) > RECORDING_VERSION:
                            raise EpisodeFormatError(f"{path}: episode header has format {h.get('format')!r} version {h.get('version')!r}")
                        headers[int(h["index"])] = h
                        steps[int(h["index"])] = []
                        order.append(int(h["index"]))
                    elif topic == STEP_TOPIC:
                        m = _json.loads(rec.data)
                        idx = int(m["index"])
                        if idx not in steps:
                            raise EpisodeFormatError(f"{path}: step message for episode {idx} before its header")
                        steps[idx].append(m)
                elif isinstance(rec, Footer):
                    saw_footer = True
                elif isinstance(rec, Schema):
                    pass
    except EpisodeFormatError:
        raise
    except Exception as e:  # mcap raises several types for garbage and truncation
        raise EpisodeFormatError(f"{path}: not a readable MCAP episode file ({type(e).__name__}: {e})") from e
    if not saw_footer:
        raise EpisodeFormatError(f"{path}: truncated MCAP file (no footer); was the writer closed?")
    if not headers:
        raise EpisodeFormatError(f"{path}: MCAP file holds no {EPISODE_TOPIC} messages")
    for idx in order:
        h = headers[idx]
        st = sorted(steps[idx], key=lambda m: m["step"])
        if len(st) != h["length"]:
            raise EpisodeFormatError(f"{path}: episode {idx} ({h['episode_id']!r}) has {len(st)} steps, header says {h['length']}")
        try:
            obs = np.asarray([m["obs"] for m in st], dtype=np.float32).reshape(len(st), h["obs_dim"])
            act = np.asarray([m["action"] for m in st], dtype=np.float32).reshape(len(st), h["action_dim"])
            ep = Episode(obs=obs, action=act, task=h["task"], task_tokens=np.asarray(h["task_tokens"], dtype=np.int64),
                         success=bool(h["success"]), timestamps=np.asarray([m["t"] for m in st], dtype=np.float64),
                         episode_id=h["episode_id"], meta=h.get("meta") or {})
        except (KeyError, ValueError, TypeError) as e:
            raise EpisodeFormatError(f"{path}: episode {idx} ({h.get('episode_id')!r}) is malformed: {e}") from e
        yield ep


def read_metadata(path: "str | _os.PathLike") -> dict[str, dict[str, str]]:
    """The metadata records of one MCAP episode file by name (``"skillmemo"``: its format and
    version, and whatever :meth:`EpisodeWriter.add_metadata` added); :class:`EpisodeFormatError`
    if the file is not a readable MCAP file."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    except OSError:
        raise
    except Exception as e:  # mcap raises several types for garbage and truncation
        raise EpisodeFormatError(f"{path}: not a readable MCAP episode file ({type(e).__name__}: {e})") from e


def iter_episodes(path: "str | _os.PathLike"):
    """Yield the episodes of an MCAP file, or of every ``*.mcap`` in a directory (sorted by name)."""
    for f in _episode_files(path):
        yield from _iter_file(f)


def read_episodes(path: "str | _os.PathLike") -> list[Episode]:
    """All episodes of an MCAP file or a directory of them; :class:`EpisodeFormatError` if unreadable."""
    return list(iter_episodes(path))
