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

Writes (the end-of-episode feedback and inserts, :class:`RobotWrites`) are not held to the
per-chunk retrieval deadline: each attempt has ``--write-timeout`` seconds, and one that got
no answer is sent again up to ``--write-retries`` times with the same request id, which memd
counts once (``Memory.insert`` and ``Memory.feedback`` are exactly once per request id).  Each
log line carries the episode's retried and undelivered writes, and the robot's last line sums
them: ``robot-1: 20 episodes (7 successful) in robot-1.jsonl; writes: 27 delivered (1 after a
retry), 0 undelivered`` (with its retrievals, see below).

``--async-planning`` plans the next chunk in a thread while the current one executes
(:class:`~skillmemo.robot_bridge.planner.AsyncPlanner`; every step's observation still reaches
the policy's history and its lifelong insert); it is off by default, as the study's tabletop
figures were measured with planning inside ``act()``.

The last line is the robot's summary: episodes and successes, its retrievals by status and its
writes, ``robot-1: 20 episodes (7 successful) in robot-1.jsonl; retrievals: 230 ok, 4 late;
writes: 27 delivered (1 after a retry), 0 undelivered``.  Ctrl-C or SIGTERM (``kill PID``, or
the study stopping its fleet) stops it within the current episode: it prints the same summary
of the finished episodes, which stay in ``--log``, and a line saying how to run the rest (exit
status 130 for Ctrl-C, 143 for SIGTERM).  Signals go to one handler
(``robot_bridge.signals.StopOnce``): the first stops the run, the later ones are counted and
never interrupt the shutdown, which stops the arm before anything else.

Every fault of the robot ends the run the same way, the summary and then one line naming it,
with its exit status: 2 bad usage or a bad value (an unknown ``--env-arg`` or ``arm_args`` key,
a missing extra), 3 no server (the arm's controller unreachable; memd unreachable leaves the
robot running without memory), 4 the arm faulted (a protective or emergency stop still set at
reset, the control script not running or never starting, a silent controller).  Each log line
records why its episode ended (``ended``: the reason, the safety fault, and the servo loop's
rate, jitter p99, overruns, commands sent, refused and clipped).

Where the checkpoint and the bank come from: ``skillmemo-policy train`` writes an EGTS
checkpoint and ``skillmemo-policy build-memory --ckpt egts.pt --demos DEMOS --bank fleet``
creates the bank from demonstrations (``skillmemo-sim collect`` records them), both against
the memd the robots use; ``skillmemo-study`` does all of it (its checkpoints are under
``OUT/ckpt``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
import uuid
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from skillmemo.protocol.config import ArgumentParser, Config, config_from_args, opt, os_error_text
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable
from skillmemo.protocol.interface import Memory
from skillmemo.client.session import zenoh_args_from
from skillmemo.robot_bridge.faults import EXIT_ARM_FAULT, EXIT_NO_SERVER, EXIT_USAGE, ArmFault, EnvFault
from skillmemo.robot_bridge.ur_rtde import RobotConnectionError

from .layout import FleetEpisode

log = logging.getLogger("skillmemo.robot")


# A fleet robot grows the shared memory and reports outcomes unless told otherwise.
ROBOT_FUSION_DEFAULTS = {"insert_on_success": True, "report_feedback": True}

# memd's answers that mean "not done, send it again": dropped from its queue after the deadline,
# or refused while it shuts down (a restarted memd takes the retry)
RETRYABLE = (ErrorCode.EXPIRED, ErrorCode.CLOSED)


@dataclass
class RobotWrites(Config):
    """How a robot delivers its end-of-episode writes (feedback and inserts)."""

    write_timeout_s: float = opt(2.0, "deadline of each attempt of an end-of-episode write (feedback, insert) and of "
                                 "the bank lookup before an insert, seconds; retrievals keep --deadline-s", gt=0.0,
                                 max=600.0, flag="--write-timeout")
    write_retries: int = opt(3, "times a write that got no answer is sent again, with the same request id "
                             "(memd counts it once)", min=0, max=100)


class RetriedWrites(Memory):
    """A memory whose writes (``insert``, ``feedback``) are retried with the same request id until
    one attempt is answered, and counted: ``delivered``, ``retried`` (delivered after a retry)
    and ``undelivered`` (no answer after every retry), per operation.  ``list_banks`` (the
    insert's bank lookup) is retried alike; every other call goes to ``memory`` as it is.

    A refusal is an answer: it is raised at once, except memd's ``expired`` and ``closed``
    (not done: sent again)."""

    def __init__(self, memory: Memory, cfg: RobotWrites, sleep: Callable[[float], None] = time.sleep):
        self.memory, self.cfg, self._sleep = memory, cfg, sleep
        self.remote = memory.remote
        self.delivered: Counter = Counter()
        self.retried: Counter = Counter()
        self.undelivered: Counter = Counter()

    def _deliver(self, op: str, call: Callable[[float], object], timeout: float | None):
        t = self.cfg.write_timeout_s if timeout is None else timeout
        for attempt in range(self.cfg.write_retries + 1):
            try:
                out = call(t)
            except MemoryUnavailable as exc:
                why = str(exc)
            except MemoryRejected as exc:
                if exc.code not in RETRYABLE:
                    raise
                why = str(exc)
            else:
                self.delivered[op] += 1
                if attempt:
                    self.retried[op] += 1
                return out
            if attempt < self.cfg.write_retries:
                log.warning("%s: attempt %d of %d not delivered (%s); sending it again", op, attempt + 1,
                            self.cfg.write_retries + 1, why)
                self._sleep(min(0.05 * 2 ** attempt, 1.0))
        self.undelivered[op] += 1
        raise MemoryUnavailable(f"{op} not delivered after {self.cfg.write_retries + 1} attempts of "
                                f"{t:g} s (--write-timeout, --write-retries): {why}")

    def insert(self, bank, keys, values, provenance, feature_space, *, request_id: str | None = None,
               timeout: float | None = None) -> list[int]:
        rid = request_id or uuid.uuid4().hex  # one id for every attempt: memd stores the entries once
        return self._deliver("insert", lambda t: self.memory.insert(bank, keys, values, provenance, feature_space,
                                                                    request_id=rid, timeout=t), timeout)

    def feedback(self, bank, ids, success, *, request_id: str | None = None, timeout: float | None = None) -> int:
        rid = request_id or uuid.uuid4().hex  # one id for every attempt: memd counts the outcome once
        return self._deliver("feedback", lambda t: self.memory.feedback(bank, ids, success, request_id=rid, timeout=t), timeout)

    def list_banks(self, *, timeout: float | None = None):
        return self._deliver("list_banks", lambda t: self.memory.list_banks(timeout=t), timeout)

    def summary(self) -> str:
        d, r, u = (sum(c[op] for op in ("insert", "feedback")) for c in (self.delivered, self.retried, self.undelivered))
        return f"writes: {d} delivered ({r} after a retry), {u} undelivered"

    # everything else as the wrapped memory does it
    def create_bank(self, schema, exist_ok=False, *, timeout=None):
        return self.memory.create_bank(schema, exist_ok, timeout=timeout)

    def retrieve(self, bank, queries, top_n, feature_space, delta=None, *, timeout=None):
        return self.memory.retrieve(bank, queries, top_n, feature_space, delta, timeout=timeout)

    def retrieve_many(self, requests, *, timeout=None):
        return self.memory.retrieve_many(requests, timeout=timeout)

    def prune(self, bank, criteria, dry_run=False, *, timeout=None):
        return self.memory.prune(bank, criteria, dry_run, timeout=timeout)

    def delete(self, bank, ids, *, timeout=None):
        return self.memory.delete(bank, ids, timeout=timeout)

    def stats(self, bank=None, *, timeout=None):
        return self.memory.stats(bank, timeout=timeout)

    def entries(self, bank, offset=0, limit=100, with_arrays=False, *, timeout=None):
        return self.memory.entries(bank, offset, limit, with_arrays, timeout=timeout)

    def entry(self, bank, entry_id, *, timeout=None):
        return self.memory.entry(bank, entry_id, timeout=timeout)

    def close(self) -> None:
        self.memory.close()


def _ended(env, success: bool) -> dict:
    """Why an episode ended, from the env's last step info (UR5eEnv) or its success alone."""
    info = getattr(env, "last_info", None) or {}

    def num(x):
        return None if x is None or (isinstance(x, float) and not np.isfinite(x)) else x

    out = {"why": info.get("end") or ("success" if success else "done"), "safety": info.get("safety"),
           "stale_s": num(info.get("stale"))}
    servo = info.get("servo")
    if servo:
        out.update({k: num(servo.get(k)) for k in ("rate_hz", "jitter_ms_p99", "overruns", "sent", "refused",
                                                    "holds", "outside_limits", "stop_taken", "step_overruns")})
    filt = info.get("filter")
    if filt:
        out["filter"] = {k: int(v) for k, v in filt.items() if k != "steps" and v}
    return out


def build_parser() -> argparse.ArgumentParser:
    from skillmemo.protocol.config import add_config_flags
    from skillmemo.policy_client.config import FusionConfig
    from skillmemo.client.session import DEFAULT_ENDPOINT, add_zenoh_args

    ap = ArgumentParser(prog="skillmemo-robot", description=__doc__,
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
    ap.add_argument("--async-planning", action=argparse.BooleanOptionalAction, default=False,
                    help="plan the next chunk in a thread while the current one executes (robot_bridge AsyncPlanner; "
                         "a late chunk holds the arm, counted as late_steps in the log). Default off: the study's "
                         "tabletop figures were measured with synchronous planning inside act(); a real-time env "
                         "such as ur5e wants it on")
    add_config_flags(ap, FusionConfig, "memory fusion (FusionConfig; a robot inserts its successes and reports outcomes)",
                     default_text={k: f"{v} for a robot" for k, v in ROBOT_FUSION_DEFAULTS.items()})
    add_config_flags(ap, RobotWrites, "end-of-episode writes (RobotWrites)")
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


def robot_summary(robot_id: str, episodes: int, successes: int, log_path: Path, retrievals: Counter,
                  mem: RetriedWrites) -> str:
    """The robot's summary line: ``robot-1: 20 episodes (7 successful) in robot-1.jsonl;
    retrievals: 230 ok, 4 late; writes: 27 delivered (1 after a retry), 0 undelivered``
    (``retrievals`` counts the chunks' memory statuses summed over the episodes in the log, so
    the line and the log agree; an unfinished episode's retrievals are said apart)."""
    got = ", ".join(f"{n} {status}" for status, n in sorted(retrievals.items(), key=lambda kv: (-kv[1], kv[0])) if n) or "none"
    return f"{robot_id}: {episodes} episodes ({successes} successful) in {log_path}; retrievals: {got}; {mem.summary()}"


def main(argv=None) -> int:
    from skillmemo.robot_bridge.signals import StopOnce

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        fusion = fusion_from_args(args)
        writes = config_from_args(RobotWrites, args)
        tasks, split = tasks_from_args(args)
        zargs = zenoh_args_from(args)
    except (ValueError, json.JSONDecodeError) as e:
        ap.error(str(e))
    stop = StopOnce()  # Ctrl-C and SIGTERM stop it alike: the summary, then 130 / 143
    try:
        with stop:
            return run(args, fusion, writes, tasks, split, zargs, stop)
    except KeyboardInterrupt:  # during start-up (imports, checkpoint): nothing was run
        print(f"{ap.prog}: {stop.what} before the first episode; nothing written", file=sys.stderr)
        return stop.status
    except MemoryRejected as e:  # the bank does not fit this checkpoint, or does not exist
        print(f"{ap.prog}: refused: {e} (--bank names the bank; skillmemo-mem banks lists them)", file=sys.stderr)
        return 1
    except ValueError as e:  # the checkpoint
        print(f"{ap.prog}: error: {e}", file=sys.stderr)
        return 2
    except ImportError as e:  # torch (the policy extra) or another part not installed
        print(f"{ap.prog}: error: {e} (skillmemo-robot runs the policy: pip install 'skillmemo[policy]', or "
              "'skillmemo[robot]' for a real arm, which includes it)", file=sys.stderr)
        return 2
    except OSError as e:  # the checkpoint is missing, the log path is a directory or not writable
        print(f"{ap.prog}: error: {os_error_text(e)}", file=sys.stderr)
        return 2


def run(args, fusion, writes: RobotWrites, tasks, split, zargs, stop) -> int:
    """The robot's episodes; ``stop`` (a :class:`~skillmemo.sim_bridge.workers.StopSignals`) says
    which signal stopped it."""
    import torch
    from tqdm import tqdm

    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.policy_client.runtime import SkillMemoPolicy
    from skillmemo.client.client import MemoryClient
    from skillmemo.protocol.contracts import parse_factory_args
    from skillmemo.protocol.rollout import run_episode
    from skillmemo.robot_bridge.planner import AsyncPlanner
    from skillmemo.sim_bridge.policy_api import load_env
    from skillmemo.sim_bridge.tasks import seeds_for

    torch.set_num_threads(1)
    seeds = seeds_for("test", args.episodes, offset=args.seed_offset)
    log_path = Path(args.log)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    policy, _ = load_checkpoint(args.ckpt)  # ValueError for a file that is not a checkpoint
    # retrievals pass their own --deadline-s; the writes and the bank lookups take this default
    mem = RetriedWrites(MemoryClient(zenoh_args=zargs, timeout=writes.write_timeout_s), writes)
    robot = SkillMemoPolicy(policy, mem, fusion, owns_memory=True)
    # what the loop drives: the policy itself, or the planner that plans its chunks ahead (and owns it)
    ctl = AsyncPlanner(robot, owns_policy=True) if args.async_planning else robot
    done = successes = 0
    logged = Counter()  # the retrieval statuses of the episodes written to the log
    env = None
    status = 0

    def fault_line(what: str, err: BaseException, code: int) -> int:
        rest = args.episodes - done
        where = f"in episode {done + 1} of {args.episodes}" if env is not None else "before the first episode"
        print(f"\n{robot_summary(fusion.robot_id, done, successes, log_path, logged, mem)}", file=sys.stderr)
        print(f"{fusion.robot_id}: {what}: {err} ({where}; exit {code}); {done} finished episodes kept in {log_path}"
              + (f"; run the other {rest} with --seed-offset {args.seed_offset + done} --episodes {rest}" if done else ""),
              file=sys.stderr)
        return code

    try:
        try:
            env = load_env(args.env_factory, **parse_factory_args(args.env_arg, what="--env-arg"))
        except ValueError as e:  # load_env reports a factory's error as a ValueError: an arm's own fault keeps its status
            if isinstance(e.__cause__, (ArmFault, EnvFault)):
                raise e.__cause__ from None
            raise
        except TypeError as e:  # a factory that does not take a key
            raise ValueError(f"--env-arg: {e}") from None
        with open(log_path, "a") as f:
            for i in tqdm(range(args.episodes), desc=fusion.robot_id, unit="ep"):
                task = tasks[i % len(tasks)]
                env.set_task(task)
                n_lat = len(robot.latencies_s)
                before = dict(robot.counters)
                retried, undelivered = sum(mem.retried.values()), sum(mem.undelivered.values())
                late = ctl.counters["late"] if args.async_planning else None
                r = run_episode(env, ctl, seeds[i], policy_name=fusion.robot_id, episode_id=f"{fusion.robot_id}-{i}")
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
                    writes_retried=sum(mem.retried.values()) - retried,
                    writes_undelivered=sum(mem.undelivered.values()) - undelivered,
                    planning="async" if args.async_planning else "sync",
                    late_steps=ctl.counters["late"] - late if args.async_planning else None,
                    ended=_ended(env, bool(r.success)),
                )
                f.write(json.dumps(rec.to_json()) + "\n")
                f.flush()
                logged.update(rec.status)
                done += 1
                successes += bool(r.success)
        stop.hold()  # the episodes are done: from here a signal is recorded, never raised
    except KeyboardInterrupt:  # the first signal (StopOnce raises once; the later ones never interrupt the clean-up)
        stop.hold()
        rest = args.episodes - done
        unlogged = sum(robot.counters.values()) - sum(logged.values())  # the unfinished episode's chunks
        print(f"\n{robot_summary(fusion.robot_id, done, successes, log_path, logged, mem)}", file=sys.stderr)
        print(f"{fusion.robot_id}: {stop.what} in episode {done + 1} of {args.episodes}; {done} finished episodes "
              f"kept in {log_path} (the unfinished one's {unlogged} retrieval{'s' * (unlogged != 1)} not); "
              f"{mem.summary()}; run the other {rest} with the same flags and "
              f"--seed-offset {args.seed_offset + done} --episodes {rest}", file=sys.stderr)
        status = stop.status
    except (ArmFault, EnvFault) as e:
        stop.hold()
        status = fault_line("arm fault", e, EXIT_ARM_FAULT)
    except RobotConnectionError as e:
        stop.hold()
        status = fault_line("no connection to the arm", e, EXIT_NO_SERVER)
    except (ValueError, ImportError) as e:  # an unknown env or arm key, a bad value, a missing extra
        stop.hold()
        status = fault_line("error", e, EXIT_USAGE)
    finally:
        stop.hold()  # (once more for the paths above that did not get to it: release is never needed, the run ends)
        try:
            if env is not None:
                env.close()  # the arm first
        finally:
            ctl.close()
    if status:
        return status
    print(robot_summary(fusion.robot_id, done, successes, log_path, logged, mem), file=sys.stderr)
    return stop.status if stop.signum else 0


if __name__ == "__main__":
    sys.exit(main())
