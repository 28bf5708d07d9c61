"""Demonstration collection, written as MCAP (one file per task), from any environment and demonstrator.

By default the environment is the tabletop and the demonstrator the scripted expert; any other
pair plugs in as factories (see :mod:`.policy_api`): ``env_factory(**env_args)`` builds the
environment, ``demonstrator(env, **demonstrator_args)`` the policy that demonstrates in it.

Seeds come from ``TRAIN_SEEDS``: the i-th attempt of every task uses ``seed_offset + i``.  Only
successful episodes are kept (the expert succeeds on all but a handful of layouts); attempts
continue on the next seeds until ``episodes_per_task`` demos exist or
``max_attempts_factor * episodes_per_task`` attempts were spent.  A task where no attempt
succeeded gets no file (a file with no episode would fail every reader of the folder) and is
listed in ``CollectStats.empty``; a rerun tries it again.  A demonstrator with a
``seed(seq)`` method is reseeded before every attempt with ``[seed, *task_tokens]``, so each
demo is fixed by its task and seed.  Each file loads back with
:func:`skillmemo.protocol.episodes.read_episodes`, as does the whole output directory.

Files are ``<object>-<receptacle>.mcap`` for the tabletop and ``<task name>.mcap`` (made
file-name safe) for another environment.

Resuming: a task's file is written as ``NAME.partial`` and renamed when the task is done
(:class:`~skillmemo.protocol.episodes.EpisodeWriter`), and it carries a ``skillmemo.collect``
metadata record: the request that made it (task, episodes per task, seed offset, noise, attempt
budget, environment and demonstrator with their arguments, recording version) and what it
kept.  A task whose final file exists with the same request is finished: a rerun reuses it
and records only the rest.  A file made by another request (say another ``--episodes`` or
``--noise``), or with no such record, is refused by name before anything is collected, unless
``overwrite`` records every task anew.  Code is not part of the request: after changing the
expert or the environment, collect anew.  An interrupted run (Ctrl-C, SIGTERM, an error)
removes the ``.partial`` files of its tasks, the workers' too (a worker stopped by its pool
cannot), and a run removes a ``.partial`` left by a killed one.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from skillmemo.protocol.contracts import FactorySpec
from skillmemo.protocol.episodes import RECORDING_VERSION, EpisodeFormatError, EpisodeWriter, jsonable, read_metadata
from skillmemo.protocol.rollout import run_episode

from .workers import portable, spawn_pool
from .policy_api import DEFAULT_DEMONSTRATOR, EnvSpec, check_call, demonstrator_factory, factory_name, load_demonstrator, task_file_stem
from .tasks import TRAIN_SEEDS, Task, check_seeds, parse_task


COLLECT_RECORD = "skillmemo.collect"  # the metadata record of a collected task's file (module docstring)


@dataclass
class CollectStats:
    files: dict[str, str] = field(default_factory=dict)  # task short -> file path (not for a task in `empty`)
    kept: dict[str, int] = field(default_factory=dict)
    attempts: dict[str, int] = field(default_factory=dict)
    steps: int = 0
    wall_time: float = 0.0
    reused: list[str] = field(default_factory=list)  # tasks whose finished file was kept, not recorded again
    empty: list[str] = field(default_factory=list)  # tasks where no attempt succeeded: no file written

    def to_json(self) -> dict:
        return {"files": self.files, "kept": self.kept, "attempts": self.attempts, "steps": self.steps, "wall_time": self.wall_time,
                "reused": self.reused, "empty": self.empty}


def task_filename(task: "Task | str") -> str:
    if isinstance(task, Task):
        return f"{task.obj}-{task.receptacle}.mcap"
    return f"{task_file_stem(task)}.mcap"


@dataclass(frozen=True)
class _Job:
    task: "Task | str"  # a tabletop Task, or a task name for env.set_task
    episodes_per_task: int
    out: Path
    seed_offset: int
    noise: float
    env: EnvSpec
    demonstrator: "str | FactorySpec | Callable[..., Any] | None"  # None: the scripted expert
    demonstrator_args: dict
    max_attempts: int
    dart: float = 0.0  # std of the noise on the executed (not the recorded) action dims dart_dims
    dart_dims: tuple = (0, 1, 2)
    detour: float = 0.0  # fraction of demos with one recovery detour (see _detour)


def _factory_id(factory, default: str) -> dict:
    return {"name": factory_name(factory, default), "kwargs": factory.kwargs if isinstance(factory, FactorySpec) else {}}


def _request(job: _Job) -> dict:
    """What fixes a task's file (the module docstring), as JSON data."""
    task = job.task
    req = {"task": task.short if isinstance(task, Task) else str(task), "episodes": job.episodes_per_task,
           "seed_offset": job.seed_offset, "noise": job.noise, "max_attempts": job.max_attempts,
           "env": _factory_id(job.env.factory, "tabletop"), "env_settings": job.env.settings,
           "demonstrator": _factory_id(job.demonstrator, "expert"), "demonstrator_args": job.demonstrator_args,
           "recording_version": RECORDING_VERSION}
    if job.dart:  # only when on, so that the files recorded before DART existed keep their request
        req["dart"] = {"std": job.dart, "dims": list(job.dart_dims)}
    if job.detour:  # likewise
        req["detour"] = job.detour
    return json.loads(json.dumps(jsonable(req, strict=True), sort_keys=True))  # tuples as lists, as read back


def _finished(job: _Job) -> "tuple[str, int, int, int] | None":
    """(path, kept, attempts, steps) of the task's final file if it was recorded for this very
    request; None if there is none.  ValueError naming the file and what differs otherwise."""
    path = job.out / task_filename(job.task)
    if not path.exists():
        return None
    redo = "remove it, collect into another folder, or record it anew with overwrite (skillmemo-sim collect --overwrite)"
    try:
        record = read_metadata(path).get(COLLECT_RECORD)
    except EpisodeFormatError as e:
        raise ValueError(f"{e}; {redo}") from e
    if record is None:
        raise ValueError(f"{path} exists but was not recorded by this collect (no {COLLECT_RECORD} record); {redo}")
    want = _request(job)
    try:
        got = json.loads(record["request"])
        counts = int(record["kept"]), int(record["attempts"]), int(record["steps"])
    except (KeyError, ValueError) as e:
        raise ValueError(f"{path}: its {COLLECT_RECORD} record is malformed ({e}); {redo}") from e
    if got != want:
        diff = ", ".join(f"{k} {got.get(k)!r} (asked {want.get(k)!r})" for k in sorted(set(got) | set(want)) if got.get(k) != want.get(k))
        raise ValueError(f"{path} holds another collection: {diff}; {redo}")
    return (str(path), *counts)


def _demonstrator_args(job: _Job) -> dict:
    return {"noise": job.noise, **job.demonstrator_args} if job.demonstrator is None else dict(job.demonstrator_args)


def _build_demonstrator(job: _Job, env):
    return load_demonstrator(job.demonstrator, env, **_demonstrator_args(job))


def _check_factories(job: _Job) -> None:
    """Raise FactoryFailed now if the env or the demonstrator factory cannot take its arguments
    (the parent's cheap check before its workers each build them)."""
    job.env.check()
    name, make, preset = demonstrator_factory(job.demonstrator)
    check_call("demonstrator", name, make, None, **{**preset, **_demonstrator_args(job)})


class _NoDemos(Exception):
    """No attempt succeeded: the task's partial file is discarded (a file with no episode is not one a reader takes)."""


def _dart(job: _Job, seed: list[int]):
    """The executed action of a DART demo: Gaussian noise of std ``job.dart`` on ``job.dart_dims``,
    clipped to [-1, 1] (the normalised action range), from an rng fixed by the task and seed."""
    rng = np.random.default_rng([*seed, 0xDA27])
    dims = list(job.dart_dims)

    def perturb(a: np.ndarray) -> np.ndarray:
        out = np.array(a, dtype=np.float32, copy=True)
        out[dims] = np.clip(out[dims] + rng.normal(0.0, job.dart, len(dims)), -1.0, 1.0)
        return out

    return perturb


DETOUR_START = (1, 10)  # control steps: a detour starts in this range (inclusive), before the expert grasps
DETOUR_LEN = (2, 6)  # control steps a detour lasts (inclusive)


def _detour(job: _Job, seed: list[int]):
    """``(perturb, span)`` for one demo: with probability ``job.detour`` the env executes, for a few
    steps early in the episode, a detour instead of the demonstrator's action, then the
    demonstrator takes over again and recovers; ``span`` is ``[start, end)`` of the detour once it
    happened (empty otherwise).  Two kinds, the mistakes a learned policy makes on the way to a
    grasp: ``dive`` (down at full speed with little of the xy move, so the hand reaches the grasp
    height off the object) and ``drift`` (a random xy push at the demonstrator's height); in 30% of
    detours the gripper also closes over their last two steps (a grasp on nothing).  The episode
    records the demonstrator's own action at every step, and :class:`EpisodeDataset` trains on no
    window whose actions overlap the detour (``meta["detour"]``), so the policy learns the recovery
    from the states a detour leaves, never the detour itself: a DART for chunked policies."""
    rng = np.random.default_rng([*seed, 0xDE70])
    span: list[int] = []
    if rng.random() >= job.detour:
        return None, span
    start = int(rng.integers(DETOUR_START[0], DETOUR_START[1] + 1))
    end = start + int(rng.integers(DETOUR_LEN[0], DETOUR_LEN[1] + 1))
    dive = bool(rng.random() < 0.5)
    scale = float(rng.uniform(0.0, 0.3)) if dive else float(rng.uniform(0.3, 1.0))
    ang = float(rng.uniform(0.0, 2 * np.pi))
    close = bool(rng.random() < 0.3)
    step = [0]

    def perturb(a: np.ndarray) -> np.ndarray:
        k = step[0]
        step[0] += 1
        if not start <= k < end:
            return a
        if not span:
            span.extend([start, end])
        out = np.array(a, dtype=np.float32, copy=True)
        if dive:
            out[0:2] *= scale
            out[2] = -1.0
        else:
            out[0:2] = scale * np.cos(ang), scale * np.sin(ang)
        if close and k >= end - 2:
            out[4] = 1.0
        return out

    return perturb, span


def _perturbation(job: _Job, seed: list[int]):
    """The executed-action perturbation of one demo (DART noise, a detour, or None) and the detour's span."""
    perturb, span = _detour(job, seed) if job.detour else (None, [])
    if job.dart:
        noisy = _dart(job, seed)
        perturb = noisy if perturb is None else (lambda a, p=perturb: noisy(p(a)))
    return perturb, span


def _collect_task(job: _Job, bar=None) -> tuple[str | None, int, int, int]:
    """Collect one task's file; returns (path, kept, attempts, control steps), path None if no
    attempt succeeded (then no file is written)."""
    task = job.task
    name = task.short if isinstance(task, Task) else str(task)
    env = job.env.build(task)
    path = job.out / task_filename(task)
    kept = attempts = steps = 0
    try:
        demo = _build_demonstrator(job, env)
        reseed = getattr(demo, "seed", None)
        policy_name = "expert" if job.demonstrator is None else factory_name(job.demonstrator, "expert")
        with EpisodeWriter(path) as w:
            while kept < job.episodes_per_task and attempts < job.max_attempts:
                seed = TRAIN_SEEDS.start + job.seed_offset + attempts
                attempts += 1
                if callable(reseed):  # noise depends on (task, seed) only
                    reseed([seed, *(int(t) for t in env.task_tokens)])
                perturb, span = _perturbation(job, [seed, *(int(t) for t in env.task_tokens)])
                r = run_episode(env, demo, seed, policy_name=policy_name, perturb=perturb)
                steps += r.steps
                if r.success:
                    r.episode.episode_id = f"{name}/train{seed}"
                    if job.demonstrator is None:
                        r.episode.meta["expert_noise"] = job.noise
                    if job.dart:
                        r.episode.meta["dart"] = {"std": job.dart, "dims": list(job.dart_dims)}
                    if span:
                        r.episode.meta["detour"] = list(span)
                    w.write(r.episode)
                    kept += 1
                    if bar is not None:
                        bar.update(1)
                if bar is not None:
                    bar.set_postfix_str(f"{name} kept {kept}/{attempts}")
            if kept == 0:
                raise _NoDemos
            w.add_metadata(COLLECT_RECORD, {"request": json.dumps(_request(job), sort_keys=True), "kept": str(kept),
                                            "attempts": str(attempts), "steps": str(steps)})
    except _NoDemos:
        return None, kept, attempts, steps
    finally:
        env.close()
    return str(path), kept, attempts, steps


def _collect_in_worker(job: _Job) -> tuple[str | None, int, int, int]:
    try:
        return _collect_task(job)
    except Exception as exc:
        raise portable(exc) from None


def collect_demos(
    tasks: "list[Task | str] | None",
    episodes_per_task: int,
    out_dir: "str | Path",
    *,
    seed_offset: int = 0,
    noise: float = 0.0,
    env_overrides: dict[str, Any] | None = None,
    env_factory: "str | FactorySpec | Callable[..., Any] | None" = None,
    env_args: dict[str, Any] | None = None,
    demonstrator: "str | FactorySpec | Callable[..., Any] | None" = None,
    demonstrator_args: dict[str, Any] | None = None,
    max_attempts_factor: float = 1.5,
    progress: bool = True,
    workers: int = 1,
    overwrite: bool = False,
    dart: float = 0.0,
    dart_dims: "tuple[int, ...]" = (0, 1, 2),
    detour: float = 0.0,
) -> CollectStats:
    """Collect demos for each task into ``out_dir`` (one MCAP file per task, see the module docstring).

    ``env_factory`` (a ``module:factory`` spec, a :class:`FactorySpec` or a callable; ``None`` is
    the tabletop, whose ``env_overrides`` are TabletopConfig fields) is called as
    ``env_factory(**env_args)``; ``tasks`` are then names for its ``set_task`` (``None``: the
    env's own task).  ``demonstrator`` (``None``: the scripted expert with action noise
    ``noise``) is called as ``demonstrator(env, **demonstrator_args)``.

    ``dart`` > 0 records DART-style demos (Laskey et al. 2017): the env executes the
    demonstrator's action with Gaussian noise of that std on the action dims ``dart_dims`` (the
    tabletop's dx, dy, dz by default), and the episode records the clean action, the demonstrator's
    correction from the perturbed state, as the label (``noise`` instead perturbs the label itself).
    ``detour`` in (0, 1] gives that fraction of the demos one recovery detour early in the episode
    (see :func:`_detour`): the windows a policy trains on start only from the states it leaves.

    ``workers > 1`` collects that many tasks at once in separate processes (the factories must
    then be specs or module-level callables); the files are the same as a serial run's.

    A task whose finished file was recorded for the same request is kept, not collected again
    (``CollectStats.reused``); a file of another request raises ValueError before anything is
    collected, unless ``overwrite`` (record every task anew).  A task where no attempt succeeded
    gets no file and is named in ``CollectStats.empty``.  See the module docstring.

    Example (tabletop; about 10 s)::

        from skillmemo.sim_bridge.collect import collect_demos
        stats = collect_demos(["lemon->bowl"], 2, "/tmp/demos", progress=False)
    """
    from tqdm import tqdm

    if episodes_per_task < 1:
        raise ValueError(f"episodes_per_task={episodes_per_task} must be >= 1")
    if workers < 1:
        raise ValueError(f"workers={workers} must be >= 1")
    if demonstrator in ("expert", DEFAULT_DEMONSTRATOR):
        demonstrator = None  # the scripted expert by name is the default
    if demonstrator is not None and noise:
        raise ValueError(f"noise={noise} is the scripted expert's; give a custom demonstrator its noise in demonstrator_args")
    env_spec = EnvSpec(env_factory, dict(env_args or {}), dict(env_overrides or {}))
    if env_spec.is_tabletop:
        if tasks is None:
            raise ValueError("tasks: give the tabletop tasks to collect")
        task_list: list = [parse_task(t) for t in tasks]
    else:
        task_list = list(tasks) if tasks is not None else [None]
        if None in task_list:  # the env's own task
            probe = env_spec.build()
            try:
                task_list = [probe.task if t is None else str(t) for t in task_list]
            finally:
                probe.close()
        task_list = [str(t) for t in task_list]
    if len(set(map(task_filename, task_list))) != len(task_list):
        raise ValueError(f"tasks {[str(t) for t in task_list]} repeat (or map to the same file name)")
    max_attempts = max(episodes_per_task + 1, int(episodes_per_task * max_attempts_factor))
    check_seeds("train", [seed_offset, seed_offset + max_attempts - 1])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stats = CollectStats()
    t0 = time.perf_counter()
    if dart < 0 or not all(isinstance(d, int) and d >= 0 for d in dart_dims):
        raise ValueError(f"dart={dart} must be >= 0 and dart_dims={dart_dims} action indices")
    if not 0.0 <= detour <= 1.0:
        raise ValueError(f"detour={detour} must be a fraction in [0, 1]")
    jobs = [_Job(t, episodes_per_task, out, seed_offset, noise, env_spec, demonstrator, dict(demonstrator_args or {}),
                 max_attempts, float(dart), tuple(dart_dims), float(detour)) for t in task_list]
    finished = {} if overwrite else {i: f for i, job in enumerate(jobs) if (f := _finished(job)) is not None}  # all checked first
    todo = [job for i, job in enumerate(jobs) if i not in finished]
    partials = [out / (task_filename(job.task) + ".partial") for job in jobs]
    for p in partials:  # left by a killed run: nothing finishes them
        p.unlink(missing_ok=True)
    try:
        if not todo:
            recorded = []
        elif workers == 1:
            bar = tqdm(total=len(todo) * episodes_per_task, desc="collect", unit="demo", disable=not progress)
            try:
                recorded = [_collect_task(job, bar=bar) for job in todo]
            finally:
                bar.close()
        else:
            _check_factories(todo[0])  # said once, here, rather than by every worker
            # the workers leave Ctrl-C to this process, whose pool terminates them: no traceback from each
            with spawn_pool(min(workers, len(todo))) as pool:
                recorded = list(tqdm(pool.imap(_collect_in_worker, todo), total=len(todo), desc="collect", unit="task",
                                     disable=not progress))
    finally:  # a finished task's file has its final name; after Ctrl-C, SIGTERM or an error the pool is down
        for p in partials:  # and its workers' files are cut off
            p.unlink(missing_ok=True)
    it = iter(recorded)
    done = [finished[i] if i in finished else next(it) for i in range(len(jobs))]
    for i, (task, (path, kept, attempts, steps)) in enumerate(zip(task_list, done)):
        name = task.short if isinstance(task, Task) else task
        if i in finished:
            stats.reused.append(name)
        if path is None:
            stats.empty.append(name)
        else:
            stats.files[name] = path
        stats.kept[name] = kept
        stats.attempts[name] = attempts
        stats.steps += steps
    stats.wall_time = time.perf_counter() - t0
    (out / "collect.json").write_text(json.dumps(stats.to_json(), indent=2))
    return stats
