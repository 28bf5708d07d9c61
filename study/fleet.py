"""One simulated robot of a lifelong fleet: its own process and robot id, one shared memd.

Each robot runs episodes of a split's tasks with memory-fused gating, inserts the segments of
its successful episodes into the shared bank, reports the outcome against the entries it used,
and appends one JSON line per episode to ``--log`` (success, inserts, memory status counts, the
retrieval round trips it saw).  The Zenoh flags are the same as memd's and skillmemo-mem's, so
a fleet deployment passes ``--config robot.json5`` (client mode, TLS, user/password).

Example (memd running on the default endpoint, a trained EGTS checkpoint at egts.pt)::

    skillmemo-robot --robot-id robot-1 --ckpt egts.pt --bank fleet \\
        --split comp1 --episodes 20 --log robot-1.jsonl --lam 0.5 --top-n 4
    skillmemo-robot --robot-id robot-2 --ckpt egts.pt --bank fleet \\
        --tasks "strawberry->plate,lemon->bowl" --episodes 20 --log robot-2.jsonl

``--tasks`` runs those pairs instead of a split's eval tasks (e.g. pairs no split holds); their
log ``group`` is then "seen"/"unseen" only if ``--split`` is given too, else "".

The memory fusion is one :class:`~skillmemo.policy_client.config.FusionConfig`: every field is a
flag (``--lam``, ``--delta``, ``--top-n``, ``--deadline-s``, ``--no-insert-on-success`` ...), and
``--fusion-json`` hands over a whole one (what the study does), with the flags on top.  A robot
inserts its successful episodes and reports outcomes unless told otherwise.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from .layout import FleetEpisode


# A fleet robot grows the shared memory and reports outcomes unless told otherwise.
ROBOT_FUSION_DEFAULTS = {"insert_on_success": True, "report_feedback": True}


def build_parser() -> argparse.ArgumentParser:
    from skillmemo.protocol.config import add_config_flags
    from skillmemo.policy_client.config import FusionConfig
    from skillmemo.protocol.session import DEFAULT_ENDPOINT, add_zenoh_args

    ap = argparse.ArgumentParser(prog="skillmemo-robot", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", required=True, help="EGTS policy checkpoint")
    ap.add_argument("--split", default=None, help="run this split's eval tasks, round robin (default comp1, unless --tasks)")
    ap.add_argument("--tasks", default=None, metavar="A->B,...",
                    help="comma list of object->receptacle pairs to run instead of the split's eval tasks, round robin")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed-offset", type=int, default=0, help="first test seed index (give each robot its own)")
    ap.add_argument("--log", required=True, help="JSON lines, one per episode")
    ap.add_argument("--env-factory", default=None, metavar="SPEC",
                    help="environment: 'package.module:factory' or an entry point of skillmemo.envs, e.g. 'ur5e' "
                         "(default tabletop)")
    ap.add_argument("--env-arg", action="append", metavar="KEY=VALUE", help="argument for the env factory, JSON-parsed (repeatable)")
    ap.add_argument("--fusion-json", default=None, metavar="JSON",
                    help="a whole FusionConfig as a JSON object (FusionConfig.to_dict()); the flags below go on top")
    add_config_flags(ap, FusionConfig, "memory fusion (FusionConfig; --bank and --robot-id are required)")
    add_zenoh_args(ap, default_mode="client", default_connect=[DEFAULT_ENDPOINT])
    return ap


def fusion_from_args(args: argparse.Namespace):
    """The robot's FusionConfig: robot defaults, then --fusion-json, then explicit flags."""
    from skillmemo.protocol.config import config_from_args
    from skillmemo.policy_client.config import FusionConfig

    base = dict(ROBOT_FUSION_DEFAULTS)
    if args.fusion_json:
        given = json.loads(args.fusion_json)
        if not isinstance(given, dict):
            raise ValueError(f"--fusion-json must be a JSON object, got {type(given).__name__}")
        FusionConfig.from_dict({**base, **given})  # validated whole; unknown fields and bad values refused here
        base.update(given)
    for name in ("bank", "robot_id"):
        if not hasattr(args, name) and name not in base:
            raise ValueError(f"give --{name.replace('_', '-')} (or put it in --fusion-json)")
    return config_from_args(FusionConfig, args, **base)


def tasks_from_args(args: argparse.Namespace) -> tuple[list, "object | None"]:
    """The robot's tasks and the split that names their group (None: no group): ``--tasks`` if
    given, else the eval tasks of ``--split`` (default comp1).  Bad names raise ValueError."""
    from skillmemo.sim_bridge.tasks import get_split, parse_task

    split = get_split(args.split or "comp1") if args.split or not args.tasks else None
    if not args.tasks:
        return list(split.eval_tasks), split
    names = [t.strip() for t in args.tasks.split(",") if t.strip()]
    if not names:
        raise ValueError(f"--tasks {args.tasks!r} names no task")
    tasks = [parse_task(t) for t in names]
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"--tasks {args.tasks!r} repeats a task")
    return tasks, split


def main(argv=None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        fusion = fusion_from_args(args)
        tasks, split = tasks_from_args(args)
    except (ValueError, json.JSONDecodeError) as e:
        ap.error(str(e))
    import torch
    from tqdm import tqdm

    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.policy_client.runtime import SkillMemoPolicy
    from skillmemo.protocol.client import MemoryClient
    from skillmemo.protocol.session import zenoh_args_from
    from skillmemo.protocol.contracts import parse_factory_args
    from skillmemo.protocol.rollout import run_episode
    from skillmemo.sim_bridge.policy_api import load_env
    from skillmemo.sim_bridge.tasks import seeds_for

    torch.set_num_threads(1)
    seeds = seeds_for("test", args.episodes, offset=args.seed_offset)
    mem = MemoryClient(zenoh_args=zenoh_args_from(args), timeout=max(fusion.deadline_s, 0.05))
    policy, _ = load_checkpoint(args.ckpt)
    robot = SkillMemoPolicy(policy, mem, fusion, owns_memory=True)
    env = load_env(args.env_factory, **parse_factory_args(args.env_arg, what="--env-arg"))
    log_path = Path(args.log)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(log_path, "a") as f:
            for i in tqdm(range(args.episodes), desc=fusion.robot_id, unit="ep"):
                task = tasks[i % len(tasks)]
                env.set_task(task)
                n_lat = len(robot.latencies_s)
                before = dict(robot.counters)
                r = run_episode(env, robot, seeds[i], policy_name=fusion.robot_id, episode_id=f"{fusion.robot_id}-{i}")
                lat = np.asarray(list(robot.latencies_s)[n_lat:], dtype=np.float64) * 1e3
                end = r.end or {}
                group = "" if split is None else ("seen" if split.is_seen(task) else "unseen")
                rec = FleetEpisode(
                    robot=fusion.robot_id, episode=i, task=task.short, group=group,
                    seed=seeds[i], success=bool(r.success), steps=r.steps, t_end=time.time(),
                    inserted=len(end.get("inserted") or []), feedback=end.get("feedback"),
                    status={k: int(v - before.get(k, 0)) for k, v in robot.counters.items() if v - before.get(k, 0)},
                    latency_ms_p50=float(np.median(lat)) if lat.size else None,
                    latency_ms_p99=float(np.percentile(lat, 99)) if lat.size else None,
                )
                f.write(json.dumps(rec.to_json()) + "\n")
                f.flush()
    finally:
        robot.close()
        env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
