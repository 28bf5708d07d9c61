"""Demonstration collection with the scripted expert, written as MCAP (one file per task).

Seeds come from ``TRAIN_SEEDS``: the i-th attempt of every task uses ``seed_offset + i``.  Only
successful expert episodes are kept (the expert succeeds on all but a handful of layouts);
attempts continue on the next seeds until ``episodes_per_task`` demos exist or
``max_attempts_factor * episodes_per_task`` attempts were spent.  Each file loads back with
:func:`skillmemo.protocol.episodes.read_episodes`, as does the whole output directory.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from skillmemo.protocol.episodes import EpisodeWriter

from .expert import ScriptedExpert
from .rollout import run_episode
from .tasks import TRAIN_SEEDS, Task, check_seeds, parse_task


@dataclass
class CollectStats:
    files: dict[str, str] = field(default_factory=dict)  # task short -> file path
    kept: dict[str, int] = field(default_factory=dict)
    attempts: dict[str, int] = field(default_factory=dict)
    steps: int = 0
    wall_time: float = 0.0

    def to_json(self) -> dict:
        return {"files": self.files, "kept": self.kept, "attempts": self.attempts, "steps": self.steps, "wall_time": self.wall_time}


def task_filename(task: Task) -> str:
    return f"{task.obj}-{task.receptacle}.mcap"


def _collect_task(task: Task, episodes_per_task: int, out: Path, seed_offset: int, noise: float,
                  env_overrides: dict, max_attempts: int, bar=None) -> tuple[str, int, int, int]:
    """Collect one task's file; returns (path, kept, attempts, control steps)."""
    from .env import TabletopEnv

    env = TabletopEnv(task=task.short, **env_overrides)
    expert = ScriptedExpert(max_dpos=env.config.max_dpos, max_dyaw=env.config.max_dyaw, noise=noise)
    path = out / task_filename(task)
    kept = attempts = steps = 0
    try:
        with EpisodeWriter(path) as w:
            while kept < episodes_per_task and attempts < max_attempts:
                seed = TRAIN_SEEDS.start + seed_offset + attempts
                attempts += 1
                expert.seed([seed, int(task.tokens[0]), int(task.tokens[1])])  # noise depends on (task, seed) only
                r = run_episode(env, expert, seed, policy_name="expert")
                steps += r.steps
                if r.success:
                    r.episode.episode_id = f"{task.short}/train{seed}"
                    r.episode.meta["expert_noise"] = noise
                    w.write(r.episode)
                    kept += 1
                    if bar is not None:
                        bar.update(1)
                if bar is not None:
                    bar.set_postfix_str(f"{task.short} kept {kept}/{attempts}")
    finally:
        env.close()
    return str(path), kept, attempts, steps


def _collect_task_job(args):
    return _collect_task(*args)


def collect_demos(
    tasks: "list[Task | str]",
    episodes_per_task: int,
    out_dir: "str | Path",
    *,
    seed_offset: int = 0,
    noise: float = 0.0,
    env_overrides: dict[str, Any] | None = None,
    max_attempts_factor: float = 1.5,
    progress: bool = True,
    workers: int = 1,
) -> CollectStats:
    """Collect expert demos for each task into ``out_dir/<object>-<receptacle>.mcap``.

    ``workers > 1`` collects that many tasks at once in separate processes; the files are the
    same as a serial run's (each demo is fixed by its task and seed).
    """
    from tqdm import tqdm

    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task={episodes_per_task} must be >= 1")
    if workers < 1:
        raise ValueError(f"workers={workers} must be >= 1")
    task_list = [parse_task(t) for t in tasks]
    max_attempts = max(episodes_per_task + 1, int(episodes_per_task * max_attempts_factor))
    check_seeds("train", [seed_offset, seed_offset + max_attempts - 1])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    overrides = dict(env_overrides or {})
    stats = CollectStats()
    t0 = time.perf_counter()
    jobs = [(t, episodes_per_task, out, seed_offset, noise, overrides, max_attempts) for t in task_list]
    if workers == 1:
        bar = tqdm(total=len(task_list) * episodes_per_task, desc="collect", unit="demo", disable=not progress)
        try:
            done = [_collect_task(*job, bar=bar) for job in jobs]
        finally:
            bar.close()
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            done = list(tqdm(pool.imap(_collect_task_job, jobs), total=len(jobs), desc="collect", unit="task", disable=not progress))
    for task, (path, kept, attempts, steps) in zip(task_list, done):
        stats.files[task.short] = path
        stats.kept[task.short] = kept
        stats.attempts[task.short] = attempts
        stats.steps += steps
    stats.wall_time = time.perf_counter() - t0
    (out / "collect.json").write_text(json.dumps(stats.to_json(), indent=2))
    return stats
