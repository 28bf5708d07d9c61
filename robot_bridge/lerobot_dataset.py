"""LeRobotDataset v3.0 in and out: SkillMemo demos to the format `lerobot-record` writes, and back.

A LeRobotDataset v3.0 (lerobot 0.6) is a folder of parquet files and JSON metadata::

    meta/info.json                            codebase_version "v3.0", fps, robot_type, features,
                                              totals, path templates, splits
    meta/stats.json                           per feature: min, max, mean, std, count, q01..q99
    meta/tasks.parquet                        task (the pandas index, a string) -> task_index
    meta/episodes/chunk-000/file-000.parquet  one row per episode: episode_index, tasks, length,
                                              dataset_from_index / dataset_to_index, where its
                                              frames are, its per-feature stats
    data/chunk-000/file-000.parquet           one row per frame: observation.state (D_obs,),
                                              action (D_act,), timestamp, frame_index,
                                              episode_index, index, task_index

How a SkillMemo episode maps onto it, frame t of episode e::

    observation.state[t] = Episode.obs[t]          (float32, names = meta["obs_names"])
    action[t]            = Episode.action[t]       (float32, names = meta["action_names"])
    timestamp[t]         = Episode.timestamps[t]   (seconds since the episode start)
    task                 = Episode.task            (the instruction text)
    fps                  = meta["control_hz"]      (all episodes must agree)

SkillMemo's own per-episode facts ride as extra columns of the episodes table, which lerobot
keeps and ignores: ``skillmemo/success``, ``skillmemo/seed``, ``skillmemo/task_tokens``,
``skillmemo/episode_id``. A dataset recorded by lerobot has none of them, so
:func:`import_lerobot` needs the task-to-token map explicitly, and takes success from
``skillmemo/success``, else from a ``next.success`` frame column (its last frame), else from
``assume_success``.

Only pyarrow is needed (the ``lerobot`` extra); lerobot itself is not (it needs Python >= 3.12
and its own torch). ``tests/robot_bridge/test_lerobot_dataset.py`` checks both directions
against a dataset written by lerobot 0.6.1, kept as a fixture.

Example (runs as is)::

    import tempfile, numpy as np
    from skillmemo.protocol.episodes import Episode
    ep = Episode(np.zeros((3, 4)), np.ones((3, 2)), "pick", [0], True, np.arange(3) / 10, "e0",
                 {"control_hz": 10.0, "seed": 7})
    root = tempfile.mkdtemp() + "/ds"
    export_lerobot([ep], root)
    back = import_lerobot(root, {"pick": [0]})
    assert back[0].task == "pick" and back[0].success and back[0].meta["seed"] == 7
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from skillmemo.protocol.episodes import Episode

CODEBASE_VERSION = "v3.0"
CHUNK_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
STATE, ACTION = "observation.state", "action"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
FRAME_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


class LeRobotFormatError(ValueError):
    """The folder is not a LeRobotDataset this code reads; the message says what is wrong."""


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:  # pragma: no cover - the extra is missing
        raise ImportError("LeRobot datasets need pyarrow: pip install 'skillmemo[lerobot]'") from e
    return pa, pq


def _stats(x: np.ndarray) -> dict[str, list]:
    """lerobot's per-feature statistics of x (N, D): min, max, mean, std, count, q01..q99."""
    x = np.asarray(x, np.float64).reshape(len(x), -1)  # (N, D)
    out = {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(), "std": x.std(0).tolist(),
           "count": [int(len(x))]}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(x, q, axis=0).tolist()
    return out


def _hf_features(d_obs: int, d_act: int) -> str:
    """The ``huggingface`` schema metadata lerobot writes into its data files (datasets Features)."""
    def vec(n):
        return {"feature": {"dtype": "float32", "_type": "Value"}, "length": n, "_type": "List"}

    feats = {STATE: vec(d_obs), ACTION: vec(d_act), "timestamp": {"dtype": "float32", "_type": "Value"},
             **{k: {"dtype": "int64", "_type": "Value"} for k in FRAME_COLUMNS[1:]}}
    return json.dumps({"info": {"features": feats}})


def _pandas_index_meta() -> str:
    """The ``pandas`` schema metadata of tasks.parquet: the ``task`` column is the index."""
    col = {"field_name": None, "pandas_type": "unicode", "numpy_type": "object", "metadata": None}
    return json.dumps({
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
                    {**col, "name": "task", "field_name": "task"}],
        "creator": {"library": "skillmemo"}, "pandas_version": "2.2.0"})


def export_lerobot(episodes: Sequence[Episode], root: str | os.PathLike, fps: float | None = None,
                   robot_type: str = "ur5e") -> dict:
    """Write ``episodes`` as a LeRobotDataset v3.0 at ``root`` (a new folder); returns its info.

    ``fps`` defaults to the episodes' ``meta["control_hz"]``, which must agree. The folder is
    written beside ``root`` and renamed into place, so a failed export leaves nothing behind.
    """
    pa, pq = _pa()
    eps = list(episodes)
    if not eps:
        raise ValueError("export_lerobot: no episodes to export")
    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root} exists; export writes a new dataset folder")
    d_obs, d_act = eps[0].obs.shape[1], eps[0].action.shape[1]
    odd = [e.episode_id for e in eps if (e.obs.shape[1], e.action.shape[1]) != (d_obs, d_act)]
    if odd:
        raise ValueError(f"export_lerobot: episodes {odd[:5]} have other obs/action sizes than ({d_obs}, {d_act})")
    if fps is None:
        rates = {float(e.meta.get("control_hz", 0) or 0) for e in eps}
        if len(rates) != 1 or 0.0 in rates:
            raise ValueError(f"export_lerobot: the episodes' meta['control_hz'] are {sorted(rates)}; give fps= explicitly")
        fps = rates.pop()
    if float(fps) != int(fps):
        raise ValueError(f"export_lerobot: fps={fps} must be a whole number for lerobot")
    fps = int(fps)
    tasks = sorted({e.task for e in eps})
    task_index = {t: i for i, t in enumerate(tasks)}

    lengths = np.array([len(e) for e in eps])
    ends = np.cumsum(lengths)
    starts = ends - lengths
    ep_idx = np.repeat(np.arange(len(eps)), lengths)  # (N,)
    frame = {
        STATE: np.concatenate([e.obs for e in eps]).astype(np.float32),  # (N, D_obs)
        ACTION: np.concatenate([e.action for e in eps]).astype(np.float32),  # (N, D_act)
        "timestamp": np.concatenate([e.timestamps for e in eps]).astype(np.float32),  # (N,)
        "frame_index": np.concatenate([np.arange(n) for n in lengths]).astype(np.int64),
        "episode_index": ep_idx.astype(np.int64),
        "index": np.arange(int(ends[-1]), dtype=np.int64),
        "task_index": np.repeat([task_index[e.task] for e in eps], lengths).astype(np.int64),
    }

    def fixed(x):  # (N, D) float32 -> fixed_size_list<float>[D]
        return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1), pa.float32()), x.shape[1])

    data = pa.table({STATE: fixed(frame[STATE]), ACTION: fixed(frame[ACTION]),
                     **{k: pa.array(frame[k]) for k in FRAME_COLUMNS}})
    data = data.replace_schema_metadata({"huggingface": _hf_features(d_obs, d_act)})

    names = {STATE: eps[0].meta.get("obs_names"), ACTION: eps[0].meta.get("action_names")}
    features = {
        STATE: {"dtype": "float32", "shape": [d_obs], "names": list(names[STATE]) if names[STATE] else None},
        ACTION: {"dtype": "float32", "shape": [d_act], "names": list(names[ACTION]) if names[ACTION] else None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        **{k: {"dtype": "int64", "shape": [1], "names": None} for k in FRAME_COLUMNS[1:]},
    }
    stats_all = {k: _stats(frame[k]) for k in features}
    rows: dict[str, list] = {"episode_index": list(range(len(eps))), "tasks": [[e.task] for e in eps],
                             "length": lengths.tolist(), "data/chunk_index": [0] * len(eps), "data/file_index": [0] * len(eps),
                             "dataset_from_index": starts.tolist(), "dataset_to_index": ends.tolist()}
    for k in features:
        per = [_stats(frame[k][s:t]) for s, t in zip(starts, ends)]
        for stat in per[0]:
            rows[f"stats/{k}/{stat}"] = [p[stat] for p in per]
    rows["meta/episodes/chunk_index"] = [0] * len(eps)
    rows["meta/episodes/file_index"] = [0] * len(eps)
    rows["skillmemo/success"] = [bool(e.success) for e in eps]
    rows["skillmemo/seed"] = [int(e.meta["seed"]) if e.meta.get("seed") is not None else None for e in eps]
    rows["skillmemo/task_tokens"] = [e.task_tokens.astype(np.int64).tolist() for e in eps]
    rows["skillmemo/episode_id"] = [e.episode_id for e in eps]
    episodes_t = pa.table(rows)

    tasks_t = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
    tasks_t = tasks_t.replace_schema_metadata({"pandas": _pandas_index_meta()})
    info = {
        "codebase_version": CODEBASE_VERSION, "fps": fps, "features": features,
        "total_episodes": len(eps), "total_frames": int(ends[-1]), "total_tasks": len(tasks),
        "chunks_size": CHUNK_SIZE, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
        "data_path": DATA_PATH, "video_path": None, "robot_type": robot_type, "splits": {"train": f"0:{len(eps)}"},
    }

    tmp = root.with_name(f".{root.name}.partial-{os.getpid()}")
    try:
        for rel in ("data/chunk-000", "meta/episodes/chunk-000"):
            (tmp / rel).mkdir(parents=True)
        pq.write_table(data, tmp / DATA_PATH.format(chunk_index=0, file_index=0))
        pq.write_table(episodes_t, tmp / EPISODES_PATH.format(chunk_index=0, file_index=0))
        pq.write_table(tasks_t, tmp / "meta" / "tasks.parquet")
        (tmp / "meta" / "stats.json").write_text(json.dumps(stats_all, indent=4))
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4))
        os.rename(tmp, root)
    except BaseException:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return info


def _read_info(root: Path) -> dict:
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise LeRobotFormatError(f"{root}: no meta/info.json, so not a LeRobotDataset folder")
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise LeRobotFormatError(f"{path}: not valid JSON ({e})") from None
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise LeRobotFormatError(f"{root}: codebase_version {info.get('codebase_version')!r}; this reads {CODEBASE_VERSION} "
                                 "(convert older datasets with lerobot's convert_dataset_v21_to_v30)")
    return info


def import_lerobot(root: str | os.PathLike, task_tokens: Mapping[str, Sequence[int]], state_key: str = STATE,
                   action_key: str = ACTION, assume_success: bool = True) -> list[Episode]:
    """Read a LeRobotDataset v3.0 folder into :class:`Episode` s.

    ``task_tokens`` maps every task text of the dataset to its tokens (the policy's task
    conditioning); a task missing from it is refused by name. ``state_key`` / ``action_key``
    name the frame features used as observation and action (both 1-D float vectors).
    """
    pa, pq = _pa()
    root = Path(root)
    info = _read_info(root)
    feats = info.get("features", {})
    for key in (state_key, action_key):
        f = feats.get(key)
        if f is None:
            raise LeRobotFormatError(f"{root}: no feature {key!r}; it has {sorted(feats)}")
        if len(f.get("shape", [])) != 1:
            raise LeRobotFormatError(f"{root}: feature {key!r} has shape {f.get('shape')}; a 1-D vector is needed")
    tasks_t = pq.read_table(root / "meta" / "tasks.parquet").to_pydict()
    task_of = dict(zip(tasks_t["task_index"], tasks_t["task"]))
    missing = sorted(set(task_of.values()) - set(task_tokens))
    if missing:
        raise ValueError(f"{root}: tasks {missing} have no tokens in the task-to-token map (it has {sorted(task_tokens)}); "
                         "add them, e.g. {\"" + missing[0] + "\": [0]}")
    k = {len(v) for v in task_tokens.values()}
    if len(k) != 1:
        raise ValueError(f"task_tokens: every task needs the same number of token slots, got {sorted(k)}")

    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise LeRobotFormatError(f"{root}: no data/chunk-*/file-*.parquet files")
    cols = [state_key, action_key, "timestamp", "frame_index", "episode_index", "task_index"]
    extra = "next.success" if "next.success" in feats else None
    data = pa.concat_tables([pq.read_table(f, columns=cols + ([extra] if extra else [])) for f in files])
    ep_files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    ep_meta: dict[int, dict] = {}
    for f in ep_files:
        for row in pq.read_table(f).to_pylist():
            ep_meta[int(row["episode_index"])] = row

    def col(name, dtype):
        c = data.column(name).combine_chunks()
        if pa.types.is_fixed_size_list(c.type) or pa.types.is_list(c.type):
            return np.asarray(c.flatten().to_numpy(zero_copy_only=False), dtype).reshape(len(c), -1)
        return np.asarray(c.to_numpy(zero_copy_only=False), dtype)

    obs, act = col(state_key, np.float32), col(action_key, np.float32)  # (N, D_obs), (N, D_act)
    ts, fi, ei, ti = col("timestamp", np.float64), col("frame_index", np.int64), col("episode_index", np.int64), col("task_index", np.int64)
    succ_col = col(extra, bool) if extra else None
    out: list[Episode] = []
    for e in np.unique(ei):
        rows = np.flatnonzero(ei == e)
        rows = rows[np.argsort(fi[rows], kind="stable")]
        task = task_of[int(ti[rows[0]])]
        m = ep_meta.get(int(e), {})
        if m.get("skillmemo/success") is not None:
            success, source = bool(m["skillmemo/success"]), "skillmemo/success"
        elif succ_col is not None:
            success, source = bool(succ_col[rows[-1]]), "next.success"
        else:
            success, source = bool(assume_success), "assumed"
        meta: dict[str, Any] = {"control_hz": float(info["fps"]), "lerobot_episode_index": int(e), "success_source": source,
                                "robot_type": info.get("robot_type"), "source": str(root)}
        names = (feats[state_key].get("names"), feats[action_key].get("names"))
        if isinstance(names[0], list):
            meta["obs_names"] = names[0]
        if isinstance(names[1], list):
            meta["action_names"] = names[1]
        if m.get("skillmemo/seed") is not None:
            meta["seed"] = int(m["skillmemo/seed"])
        recorded = m.get("skillmemo/task_tokens")
        tok = list(task_tokens[task])
        if recorded is not None and list(recorded) != tok:
            raise ValueError(f"episode {int(e)} of {root}: task {task!r} was recorded with tokens {list(recorded)}, "
                             f"the map gives {tok}")
        out.append(Episode(obs[rows], act[rows], task, tok, success, ts[rows] - ts[rows[0]],
                           m.get("skillmemo/episode_id") or f"lerobot-{int(e)}", meta))
    return out
