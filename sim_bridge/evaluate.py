"""Evaluation harness: K episodes per task on held-out seeds, success rates with 95% Wilson intervals.

Any environment: the tabletop by default, or ``env_factory(**env_args)`` (see :mod:`.policy_api`),
whose tasks are the names its ``set_task`` accepts (splits and .rrd recordings are the tabletop's).

Seeds: episode i of every task uses seed ``SEED_RANGES[seeds].start + seed_offset + i``, by
default from ``TEST_SEEDS`` (see :mod:`.tasks`), so methods and tasks meet the same layouts.
The harness refuses training seeds unless asked (``allow_train_seeds``).

Outputs: an :class:`EvalReport` with a per-task table (``to_markdown()``, ``to_json()``);
optionally every episode to an MCAP file and the first ``rrd_episodes`` per task to a Rerun
``.rrd`` (robot, objects, TCP trail, gate weights of each expert, retrieval similarity and
reliability from the policy's telemetry).
"""

from __future__ import annotations

import json
import weakref
import math
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import numpy as np

from skillmemo.protocol.episodes import EpisodeWriter

from skillmemo.protocol.contracts import FactorySpec
from skillmemo.protocol.rollout import run_episode

from .policy_api import EnvSpec, Policy, check_call, load_policy, policy_factory, select_task
from .tasks import SEED_RANGES, Task, get_split, parse_task
from .workers import portable, spawn_pool


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (``(0, 1)`` when ``n == 0``)."""
    if n <= 0:
        return 0.0, 1.0
    if not (0 <= successes <= n):
        raise ValueError(f"successes={successes} not in [0, n={n}]")
    ph = successes / n
    den = 1 + z * z / n
    centre = (ph + z * z / (2 * n)) / den
    half = z * math.sqrt(ph * (1 - ph) / n + z * z / (4 * n * n)) / den
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


# Below this share of chunks with memory fused, a memory arm's success rate is mostly the policy's
# own: the report and eval.md say so next to it ("not a measurement of memory").
LOW_FUSED_SHARE = 0.5


def fused_share(memories: list[dict]) -> dict | None:
    """Of the chunks whose memory was queried (``chunk_memory_stats`` records), the share where
    memory was fused, and why the others were not: ``{"chunks", "fused", "share", "status",
    "low"}``; None when memory was off (or never queried) in all of them."""
    mems = [m for m in memories if m and m.get("chunks") and set(m.get("status", {})) - {"off"}]
    if not mems:
        return None
    n = sum(m["chunks"] for m in mems)
    fused = round(sum(m["used_fraction"] * m["chunks"] for m in mems))
    status: dict[str, int] = {}
    for m in mems:
        for k, v in m["status"].items():
            status[k] = status.get(k, 0) + v
    return {"chunks": n, "fused": fused, "share": fused / n, "status": status, "low": fused / n < LOW_FUSED_SHARE}


def fused_note(f: dict | None) -> str:
    """``fused_share``'s figure for a table cell: "93% of 120", with the flag when low."""
    if f is None:
        return "-"
    why = ", ".join(f"{k} {100 * v / f['chunks']:.0f}%" for k, v in sorted(f["status"].items(), key=lambda kv: -kv[1])
                    if k != "ok")
    s = f"{100 * f['share']:.0f}% of {f['chunks']}"
    return f"**{s}: not a measurement of memory** ({why})" if f["low"] else s


@dataclass
class TaskResult:
    task: str  # short name, e.g. "strawberry->bowl"
    instruction: str
    group: str  # "seen", "unseen" or "" (no split given)
    episodes: int
    successes: int
    rate: float
    ci_low: float
    ci_high: float
    mean_steps: float
    mean_wall_time: float  # s per episode
    seeds: list[int] = field(default_factory=list)
    failed_seeds: list[int] = field(default_factory=list)
    memory: dict[str, Any] = field(default_factory=dict)  # per-chunk memory telemetry, see chunk_memory_stats

    def outcomes(self) -> dict[int, bool]:
        """Layout seed -> success, for every episode of this task."""
        failed = set(self.failed_seeds)
        return {sd: sd not in failed for sd in self.seeds}


@dataclass
class EvalReport:
    """What :func:`evaluate` returns and writes (``to_json``); :meth:`from_json` reads it back."""

    policy: str
    split: str
    seed_range: str
    seed_offset: int
    tasks: list[TaskResult]
    wall_time: float
    env_overrides: dict[str, Any] = field(default_factory=dict)
    reused_from: str | None = None  # a result copied from another evaluation of the same runs (the study's ablation)

    @classmethod
    def from_json(cls, d: dict) -> "EvalReport":
        """The inverse of :meth:`to_json` (``summary`` is derived from the tasks and not read)."""
        if not isinstance(d, dict) or not isinstance(d.get("tasks"), list):
            raise ValueError("an evaluation result is a JSON object with a list of tasks")
        d = {k: v for k, v in d.items() if k != "summary"}
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"EvalReport: unknown fields {sorted(unknown)}")
        try:
            tasks = [TaskResult(**t) for t in d.pop("tasks")]
            return cls(tasks=tasks, **d)
        except TypeError as e:
            raise ValueError(f"EvalReport: {e}") from None

    def group_summary(self) -> dict[str, dict]:
        out = {}
        groups = sorted({t.group for t in self.tasks} - {""}) + ["all"]
        for g in groups:
            rows = [t for t in self.tasks if g == "all" or t.group == g]
            n = sum(r.episodes for r in rows)
            s = sum(r.successes for r in rows)
            lo, hi = wilson_interval(s, n)
            out[g] = {"episodes": n, "successes": s, "rate": s / n if n else 0.0, "ci_low": lo, "ci_high": hi}
        return out

    def to_json(self) -> dict:
        d = asdict(self)
        if d["reused_from"] is None:
            del d["reused_from"]
        d["summary"] = self.group_summary()
        return d

    def to_markdown(self) -> str:
        lines = [
            f"Policy `{self.policy}`, split `{self.split or '-'}`, seeds `{self.seed_range}` from offset {self.seed_offset}, "
            f"success rate with 95% Wilson interval.",
            "",
            "| task | group | episodes | successes | success rate | 95% CI | memory fused (of chunks) | mean steps |",
            "|---|---|---:|---:|---:|---|---|---:|",
        ]
        for t in self.tasks:
            lines.append(
                f"| {t.task} | {t.group or '-'} | {t.episodes} | {t.successes} | {100 * t.rate:.1f}% | "
                f"[{100 * t.ci_low:.1f}, {100 * t.ci_high:.1f}] | {fused_note(fused_share([t.memory]))} | {t.mean_steps:.1f} |"
            )
        for g, s in self.group_summary().items():
            f = fused_share([t.memory for t in self.tasks if g == "all" or t.group == g])
            lines.append(
                f"| **{g}** | | {s['episodes']} | {s['successes']} | {100 * s['rate']:.1f}% | "
                f"[{100 * s['ci_low']:.1f}, {100 * s['ci_high']:.1f}] | {fused_note(f)} | |"
            )
        f = fused_share([t.memory for t in self.tasks])
        if f is not None and f["low"]:
            lines += ["", f"Memory was fused in only {100 * f['share']:.0f}% of the {f['chunks']} chunks it was queried for "
                          f"(under {100 * LOW_FUSED_SHARE:.0f}%): this success rate is mostly the policy's own, not a "
                          f"measurement of memory."]
        return "\n".join(lines) + "\n"

    def save(self, out_dir: "str | Path", stem: str = "eval") -> tuple[Path, Path]:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        jp, mp = out / f"{stem}.json", out / f"{stem}.md"
        jp.write_text(json.dumps(self.to_json(), indent=2))
        mp.write_text(self.to_markdown())
        return jp, mp


@dataclass(frozen=True)
class PolicySpec:
    """A policy by name, rebuilt in each worker process: ``load_policy(spec, **kwargs)``."""

    spec: str
    kwargs: dict = field(default_factory=dict)

    def build(self) -> Policy:
        return load_policy(self.spec, **self.kwargs)

    def check(self) -> None:
        """Raise :class:`~.policy_api.FactoryFailed` now if the factory cannot take these arguments
        (the parent's cheap check before its workers each build the policy)."""
        check_call("policy", self.spec, policy_factory(self.spec), **self.kwargs)


_WORKER: dict[str, Any] = {}


def _worker_init(policy_spec: PolicySpec, env_spec: EnvSpec) -> None:
    from multiprocessing.util import Finalize

    from threadpoolctl import threadpool_limits

    _WORKER["limits"] = threadpool_limits(limits=1)  # one core per worker, BLAS included
    Finalize(None, _worker_close, exitpriority=10)  # runs when the pool closes this worker
    try:
        _WORKER["env"] = env_spec.build()
        _WORKER["policy"] = policy_spec.build()
    except Exception as exc:  # raised by the first job: an initializer that raises is re-run by the pool forever
        _WORKER["failed"] = portable(exc)
        return
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def _worker_close() -> None:
    pol = _WORKER.pop("policy", None)
    if pol is not None and hasattr(pol, "close"):
        pol.close()
    env = _WORKER.pop("env", None)
    if env is not None:
        env.close()


def chunk_memory_stats(telemetries: "list[list[dict]]") -> dict[str, Any]:
    """Per-chunk memory statistics over episodes' step telemetry (empty for a policy without memory).

    A chunk is counted once, at its first step: ``status`` counts (ok, unreliable, late, error,
    off), the fraction of chunks whose gate memory changed, the mean retrieved similarity, and the
    median chunk planning time (model + retrieval + fusion), in ms.
    """
    status: dict[str, int] = {}
    used = n = 0
    sims, ms = [], []
    for tel in telemetries:
        last = None
        for t in tel:
            c = t.get("chunk")
            if c is None or c == last or "memory_status" not in t:
                continue
            last = c
            n += 1
            status[t["memory_status"]] = status.get(t["memory_status"], 0) + 1
            used += bool(t.get("memory_used"))
            if t.get("similarity") is not None:
                sims.append(float(t["similarity"]))
            if t.get("chunk_ms") is not None:
                ms.append(float(t["chunk_ms"]))
    if not n:
        return {}
    return {"chunks": n, "status": status, "used_fraction": used / n,
            "mean_similarity": float(np.mean(sims)) if sims else None,
            "chunk_ms_p50": float(np.median(ms)) if ms else None}


def _worker_run(job):
    task_name, seed, policy_name = job
    if "failed" in _WORKER:  # the policy or env did not build in this worker: the parent ends the run
        raise _WORKER["failed"]
    env, policy = _WORKER["env"], _WORKER["policy"]
    try:
        select_task(env, task_name)
        return run_episode(env, policy, seed, policy_name=policy_name)
    except Exception as exc:
        raise portable(exc) from None


def _kept_worker_init() -> None:
    from threadpoolctl import threadpool_limits

    _WORKER["limits"] = threadpool_limits(limits=1)  # one core per worker, BLAS included
    from multiprocessing.util import Finalize

    Finalize(None, _worker_close, exitpriority=10)


def _kept_worker_run(job):
    """An episode in a kept worker: the env is rebuilt only when its spec changes, the policy once
    per :func:`evaluate` call (``call``), as a fresh pool would."""
    try:
        return _kept_episode(*job)
    except Exception as exc:
        raise portable(exc) from None


def _kept_episode(call, policy_spec, env_spec, task_name, seed, policy_name):
    if _WORKER.get("env_spec") != env_spec:
        env = _WORKER.pop("env", None)
        if env is not None:
            env.close()
        _WORKER["env"], _WORKER["env_spec"] = env_spec.build(), env_spec
    if _WORKER.get("call") != call:
        pol = _WORKER.pop("policy", None)
        if pol is not None and hasattr(pol, "close"):
            pol.close()
        _WORKER["policy"], _WORKER["call"] = policy_spec.build(), call
        torch = sys.modules.get("torch")
        if torch is not None:
            torch.set_num_threads(1)
    select_task(_WORKER["env"], task_name)
    return run_episode(_WORKER["env"], _WORKER["policy"], seed, policy_name=policy_name)


_KEPT: "weakref.WeakSet[EvalWorkers]" = weakref.WeakSet()  # open kept pools, for terminate_kept_workers


def terminate_kept_workers() -> None:
    """Terminate every open :class:`EvalWorkers` of this process (Ctrl-C / SIGTERM handlers)."""
    for w in list(_KEPT):
        w.terminate()


class EvalWorkers:
    """``n`` spawned evaluation processes kept across :func:`evaluate` calls (``workers=EvalWorkers(2)``).

    A fresh pool per call pays each worker's start-up again (Python, torch and pybullet imports,
    the scene), which at a few episodes per call is most of an evaluation's time on a loaded
    machine.  Kept workers pay it once; each call still gets its own policy in every worker,
    built from its PolicySpec and closed when the next call starts, so results are those of a
    fresh pool.  Close it (or use ``with``) when done.

        with EvalWorkers(2) as w:
            a = evaluate(PolicySpec("expert"), split="comp1", episodes=2, workers=w)
            b = evaluate(PolicySpec("expert"), split="comp2", episodes=2, workers=w)
    """

    def __init__(self, n: int):
        if n < 2:
            raise ValueError(f"EvalWorkers(n={n}): kept workers are for n >= 2 (n = 1 runs in this process)")
        self.n = n
        self.calls = 0
        self.pool = spawn_pool(n, _kept_worker_init)  # workers that leave Ctrl-C to this process
        _KEPT.add(self)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.close()  # workers close their policy and env on the way out
            self.pool.join()
            self.pool = None

    def terminate(self) -> None:
        """Stop the workers now, running jobs included (an interrupted run). A pool whose workers
        were terminated one by one would start new ones in their place."""
        if self.pool is not None:
            pool, self.pool = self.pool, None
            pool.terminate()

    def __enter__(self) -> "EvalWorkers":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def evaluate(
    policy: "Policy | PolicySpec",
    tasks: "list[Task | str] | None" = None,
    *,
    split: str = "",
    episodes: int = 20,
    seeds: str = "test",
    seed_offset: int = 0,
    policy_name: str = "",
    env_overrides: dict[str, Any] | None = None,
    env_factory: "str | FactorySpec | Callable[..., Any] | None" = None,
    env_args: dict[str, Any] | None = None,
    mcap_path: "str | Path | None" = None,
    rrd_path: "str | Path | None" = None,
    rrd_episodes: int = 1,
    allow_train_seeds: bool = False,
    progress: bool = True,
    workers: "int | EvalWorkers" = 1,
    on_episode: Callable[..., Any] | None = None,
) -> EvalReport:
    """Run ``policy`` for ``episodes`` episodes on each task; see the module docstring.

    ``workers > 1`` runs episodes in that many processes (``spawn``), each with its own env and
    its own policy built from a :class:`PolicySpec` (required then), one thread each.  Results
    are identical to a serial run for a stateless policy, since each episode is fixed by its
    seed; a policy that learns across episodes (lifelong memory) sees the episodes in another
    order, as a fleet of robots would.  The .rrd of a parallel run shows the gripper, not the
    arm links, which only the live env knows.  ``workers`` may also be an :class:`EvalWorkers`,
    processes kept across calls (their start-up paid once).

    ``env_factory`` (a ``module:factory`` spec, a :class:`FactorySpec` or a callable; ``None`` is
    the tabletop with TabletopConfig ``env_overrides``) is called as ``env_factory(**env_args)``;
    ``tasks`` are then names for its ``set_task`` (``None``: the env's own task), ``split`` must
    be empty and ``rrd_path`` unset.  ``EvalReport.env_overrides`` records the env's settings.
    """
    from tqdm import tqdm

    if seeds not in SEED_RANGES:
        raise ValueError(f"seeds={seeds!r} is not one of {sorted(SEED_RANGES)}")
    if seeds == "train" and not allow_train_seeds:
        raise ValueError("evaluating on training seeds: pass allow_train_seeds=True if you really mean it")
    if episodes < 1:
        raise ValueError(f"episodes={episodes} must be >= 1")
    kept = workers if isinstance(workers, EvalWorkers) else None
    if kept is not None:
        if kept.pool is None:
            raise ValueError("workers: this EvalWorkers is closed")
        workers = kept.n
    if workers < 1:
        raise ValueError(f"workers={workers} must be >= 1")
    if workers > 1 and not isinstance(policy, PolicySpec):
        raise ValueError("workers > 1 needs the policy as a PolicySpec, so each worker can build its own")
    env_spec = EnvSpec(env_factory, dict(env_args or {}), dict(env_overrides or {}))
    if workers > 1:  # said once, here, rather than by every worker
        policy.check()
        env_spec.check()
    sp = get_split(split) if split else None
    if env_spec.is_tabletop:
        task_list: list = [parse_task(t) for t in (tasks if tasks is not None else (sp.eval_tasks if sp else []))]
    else:
        if split:
            raise ValueError(f"split={split!r}: splits are the tabletop's; environment {env_spec.name!r} takes tasks")
        if rrd_path:
            raise ValueError(f"rrd_path: .rrd recordings show the tabletop scene; environment {env_spec.name!r} has none")
        task_list = [str(t) for t in tasks] if tasks is not None else []
        if tasks is None:
            probe = env_spec.build()
            try:
                task_list = [probe.task]
            finally:
                probe.close()
    if not task_list:
        raise ValueError("no tasks to evaluate: give tasks or a split")
    if len(set(task_list)) != len(task_list):
        raise ValueError(f"tasks {[str(t) for t in task_list]} repeat")
    rng = SEED_RANGES[seeds]
    seed_list = list(rng[seed_offset : seed_offset + episodes])
    if len(seed_list) < episodes:
        raise ValueError(f"seed_offset={seed_offset} + episodes={episodes} leaves the {seeds} range")
    writer = EpisodeWriter(mcap_path) if mcap_path else None
    viz = None
    if rrd_path:
        from .viz import RerunRecorder

        viz = RerunRecorder(rrd_path, application_id="skillmemo_eval")
    t_start = time.perf_counter()
    bar = tqdm(total=len(task_list) * episodes, desc=f"eval {policy_name or 'policy'}", disable=not progress, unit="ep")
    outcomes: dict[Any, list] = {t: [] for t in task_list}  # Task (tabletop) or task name -> episodes
    instruction: dict[Any, str] = {t: t.text for t in task_list if isinstance(t, Task)}
    env = pool = built = None
    finished = False
    try:
        if workers == 1:
            pol = built = policy.build() if isinstance(policy, PolicySpec) else None
            pol = pol if pol is not None else policy
            env = env_spec.build(task_list[0])

            def results():
                for task in task_list:
                    select_task(env, task)
                    for i, seed in enumerate(seed_list):
                        live = viz is not None and i < rrd_episodes
                        on_step = viz.begin_episode(f"{task.obj}-{task.receptacle}/{i}", env, task) if live else None
                        r = run_episode(env, pol, seed, policy_name=policy_name, on_step=on_step)
                        if live:
                            viz.end_episode(r.success)
                        yield task, i, seed, r
        else:
            jobs = [(t, i, s) for t in task_list for i, s in enumerate(seed_list)]
            names = [(t.short if isinstance(t, Task) else t, s, policy_name) for t, _i, s in jobs]
            if kept is not None:
                kept.calls += 1
                run_in, args = kept.pool, [(kept.calls, policy, env_spec, *a) for a in names]
                fn = _kept_worker_run
            else:
                pool = run_in = spawn_pool(workers, _worker_init, (policy, env_spec))
                fn, args = _worker_run, names

            def results():
                it = run_in.imap(fn, args)
                for (task, i, seed), r in zip(jobs, it):
                    if viz is not None and i < rrd_episodes:
                        viz.log_episode(r.episode, name=f"{task.obj}-{task.receptacle}/{i}")
                    yield task, i, seed, r

        for task, i, seed, r in results():
            group = ("seen" if sp.is_seen(task) else "unseen") if sp and sp.test_unseen else ""
            outcomes[task].append((seed, r.success, r.steps, r.wall_time, r.telemetry))
            instruction.setdefault(task, r.episode.task)
            if writer is not None:
                r.episode.meta["group"] = group
                writer.write(r.episode)
            if on_episode is not None:
                on_episode(task, seed, r)
            bar.update(1)
            bar.set_postfix_str(f"{_task_name(task)} {sum(o[1] for o in outcomes[task])}/{i + 1}")
        finished = True
    finally:
        bar.close()
        if pool is not None:
            if finished:
                pool.close()  # workers close their policy and env on the way out
            else:
                pool.terminate()
            pool.join()
        if writer is not None:
            writer.close()
        if viz is not None:
            viz.close()
        if env is not None:
            env.close()
        if built is not None and hasattr(built, "close"):
            built.close()  # a policy this call built, this call closes
    res: list[TaskResult] = []
    for task in task_list:
        o = outcomes[task]
        succ = sum(x[1] for x in o)
        lo, hi = wilson_interval(succ, len(o))
        group = ("seen" if sp.is_seen(task) else "unseen") if sp and sp.test_unseen else ""
        res.append(TaskResult(_task_name(task), instruction[task], group, len(o), succ, succ / len(o), lo, hi,
                              float(np.mean([x[2] for x in o])), float(np.mean([x[3] for x in o])),
                              [x[0] for x in o], [x[0] for x in o if not x[1]], chunk_memory_stats([x[4] for x in o])))
    return EvalReport(policy_name, split, seeds, seed_offset, res, time.perf_counter() - t_start, env_spec.settings)


def _task_name(task: "Task | str") -> str:
    return task.short if isinstance(task, Task) else str(task)
