"""``skillmemo-sim``: collect demonstrations, evaluate a policy, view recordings (pybullet UR5e suite).

Example (runs as is, in about a minute on two cores)::

    skillmemo-sim collect --tasks comp1:train --episodes 5 --out /tmp/demos
    skillmemo-sim eval --policy expert --split comp1 --episodes 5 --out /tmp/eval --mcap --rrd
    skillmemo-sim view /tmp/eval/episodes.mcap --rrd /tmp/eval/view.rrd

(Before the console script is registered: ``python -m skillmemo.sim_bridge.cli ...``.)

Tasks are given as a split name (``single``, ``comp1``, ``comp2``, ``all_pairs``: its eval tasks),
``<split>:train`` (its training tasks), or a comma list such as ``"strawberry->plate,lemon->bowl"``.
Seeds: ``collect`` uses the train range, ``eval`` the test range unless ``--seeds val``.
A learned policy plugs into ``eval`` as ``--policy package.module:factory`` with
``--policy-arg key=value`` pairs passed to the factory (see ``sim_bridge/policy_api.py``).
Environment settings (``TabletopConfig``) can be overridden with ``--env key=value``.

Any other environment comes in through one door, for both commands::

    skillmemo-sim collect --env-factory my_pkg.envs:make_env --env-arg n_targets=3 \
        --demonstrator my_pkg.envs:make_demonstrator --tasks "target 0,target 1" --episodes 20 --out demos
    skillmemo-sim eval --env-factory my_pkg.envs:make_env --env-arg n_targets=3 \
        --policy skillmemo.policy_client.runtime:load_policy --policy-arg ckpt=run.pt --tasks "target 0" --out ev

``--env-factory`` is ``package.module:factory`` or an entry point of group ``skillmemo.envs``
(default ``tabletop``), called with the ``--env-arg key=value`` pairs (JSON-parsed, like
``--policy-arg``); ``--demonstrator`` (default ``expert``) is called as ``factory(env, **args)``
with the ``--demonstrator-arg`` pairs.  For another environment ``--tasks`` are the names its
``set_task`` accepts (default: its own task), ``--split``, ``--env`` and ``--rrd`` are the
tabletop's, and seeds are the same train/val/test ranges.

Exit status: 0 on success; 1 when the policy's memory refused a request, or no collection attempt
of a task succeeded; 2 on bad usage or a bad value, a plug-in factory (policy, environment or
demonstrator) that fails included, in this process or in a worker: one line naming the factory
and its error (``policy 'pkg.mod:make' failed: TypeError: ...``), and the workers are stopped; 3
when no memd answered.  Ctrl-C or SIGTERM stops a command with one line and status 130 / 143.  ``collect`` then keeps
the tasks it finished and removes its cut-off ``.partial`` files; the same command again reuses
every task whose file that request finished and records the rest (``--overwrite``: all anew).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import fields
from pathlib import Path

from .tasks import SPLITS, resolve_tasks


def _env_overrides(pairs: list[str] | None) -> dict:
    from .env import TabletopConfig

    types = {f.name: f.type for f in fields(TabletopConfig)}
    out = {}
    for item in pairs or []:
        if "=" not in item:
            raise ValueError(f"--env {item!r}: expected key=value")
        k, v = (s.strip() for s in item.split("=", 1))
        if k not in types:
            raise ValueError(f"--env {k!r}: not a TabletopConfig field; fields: {sorted(types)}")
        t = str(types[k])
        if "bool" in t:
            out[k] = v.lower() in ("1", "true", "yes", "on")
        elif "int" in t:
            out[k] = int(v)
        elif "float" in t:
            out[k] = float(v)
        else:
            out[k] = v
    return out


def _env_choice(args) -> tuple[str | None, dict, dict]:
    """(env factory or None for the tabletop, --env-arg kwargs, --env TabletopConfig overrides)."""
    from skillmemo.protocol.contracts import parse_factory_args

    from .policy_api import EnvSpec

    spec = EnvSpec(args.env_factory, parse_factory_args(args.env_arg, what="--env-arg"))
    if not spec.is_tabletop and args.env:
        raise ValueError(f"--env {args.env[0]!r}: --env overrides TabletopConfig; for {spec.name!r} use --env-arg key=value")
    return spec.factory, spec.kwargs, (_env_overrides(args.env) if spec.is_tabletop else {})


def _tasks(args, tabletop: bool):
    if tabletop:
        return resolve_tasks(args.tasks) if args.tasks else None
    return [t.strip() for t in args.tasks.split(",") if t.strip()] if args.tasks else None


def cmd_collect(args) -> int:
    from skillmemo.protocol.contracts import parse_factory_args

    from .collect import collect_demos

    factory, env_args, overrides = _env_choice(args)
    tasks = _tasks(args, factory is None)
    if factory is None and tasks is None:
        tasks = resolve_tasks("single")
    stats = collect_demos(tasks, args.episodes, args.out, seed_offset=args.seed_offset, noise=args.noise, dart=args.dart,
                          detour=args.detour,
                          env_overrides=overrides, env_factory=factory, env_args=env_args,
                          demonstrator=args.demonstrator,
                          demonstrator_args=parse_factory_args(args.demonstrator_arg, what="--demonstrator-arg"),
                          progress=not args.quiet, workers=args.workers, overwrite=args.overwrite)
    for t in stats.kept:
        again = " (finished before, kept)" if t in stats.reused else ""
        where = f"-> {stats.files[t]}" if t in stats.files else "-> no file written"
        print(f"{t:22s} kept {stats.kept[t]:4d} of {stats.attempts[t]:4d} attempts {where}{again}")
    reused = f" ({len(stats.reused)} of {len(stats.kept)} tasks finished before)" if stats.reused else ""
    print(f"{sum(stats.kept.values())} demos{reused}, {stats.steps} control steps, {stats.wall_time:.1f} s")
    if stats.empty:
        print(f"skillmemo-sim collect: error: no attempt succeeded for {len(stats.empty)} of {len(stats.kept)} tasks "
              f"({', '.join(stats.empty)}), so they have no file (a rerun tries them again); check that the "
              "demonstrator succeeds in that env (the scripted expert: a lower --noise)", file=sys.stderr)
        return 1
    return 0


def cmd_eval(args) -> int:
    from .evaluate import evaluate
    from .policy_api import load_policy, parse_policy_args

    factory, env_args, overrides = _env_choice(args)
    pargs = parse_policy_args(args.policy_arg)
    if args.policy == "expert" and factory is None:
        from .env import TabletopConfig

        cfg = TabletopConfig(**{**overrides, **env_args})
        pargs.setdefault("max_dpos", cfg.max_dpos)
        pargs.setdefault("max_dyaw", cfg.max_dyaw)
    if args.workers > 1:
        from .evaluate import PolicySpec

        policy = PolicySpec(args.policy, pargs)  # each worker builds its own
    else:
        policy = load_policy(args.policy, **pargs)
    split = args.split or ""
    tasks = _tasks(args, factory is None)
    if factory is None and tasks is None and not split:
        raise ValueError("eval: give --split or --tasks")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        rep = evaluate(
            policy, tasks, split=split, episodes=args.episodes, seeds=args.seeds, seed_offset=args.seed_offset,
            policy_name=args.name or args.policy, env_overrides=overrides, env_factory=factory, env_args=env_args,
            mcap_path=out / "episodes.mcap" if args.mcap else None,
            rrd_path=out / "episodes.rrd" if args.rrd else None, rrd_episodes=args.rrd_episodes,
            progress=not args.quiet, workers=args.workers,
        )
    finally:
        if hasattr(policy, "close"):
            policy.close()
    jp, mp = rep.save(out)
    print(rep.to_markdown())
    print(f"wrote {jp} and {mp}" + (f", {out / 'episodes.mcap'}" if args.mcap else "") + (f", {out / 'episodes.rrd'}" if args.rrd else ""))
    return 0


def cmd_view(args) -> int:
    from skillmemo.protocol.episodes import iter_episodes

    eps = []
    for ep in iter_episodes(args.path):
        if args.task and ep.meta.get("task_short") != args.task and ep.task != args.task:
            continue
        eps.append(ep)
        if args.limit and len(eps) >= args.limit:
            break
    print(f"{'episode':34s} {'task':28s} {'steps':>5s}  success")
    for ep in eps:
        print(f"{ep.episode_id[:34]:34s} {ep.task[:28]:28s} {len(ep):5d}  {ep.success}")
    n = len(eps)
    s = sum(e.success for e in eps)
    print(f"{n} episodes, {s} successful")
    if n and not args.no_rrd:
        from .viz import episodes_to_rrd

        src = Path(args.path)
        rrd = Path(args.rrd) if args.rrd else (src.with_suffix(".rrd") if src.is_file() else src / "episodes.rrd")
        episodes_to_rrd(eps, rrd)
        print(f"wrote {rrd}  (open with: rerun {rrd})")
        if args.spawn:
            import subprocess

            subprocess.Popen(["rerun", str(rrd)])
    return 0


def _add_env_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env-factory", default=None, metavar="SPEC",
                   help="'tabletop' (default), 'package.module:factory' or an entry point of group skillmemo.envs")
    p.add_argument("--env-arg", action="append", metavar="KEY=VALUE", help="argument for the env factory, JSON-parsed (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    from skillmemo.protocol.config import ArgumentParser

    ap = ArgumentParser(prog="skillmemo-sim", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    c = sub.add_parser("collect", help="scripted-expert demonstrations to MCAP (train seeds)")
    c.add_argument("--tasks", default=None, help=f"tabletop: split ({', '.join(SPLITS)}; default single), '<split>:train' "
                   "or 'a->b,c->d'; another env: comma list of its task names (default: its own task)")
    c.add_argument("--episodes", type=int, default=50, help="successful demos per task")
    c.add_argument("--out", required=True, help="output directory; one <object>-<receptacle>.mcap per task")
    c.add_argument("--seed-offset", type=int, default=0, help="first train seed to use")
    c.add_argument("--noise", type=float, default=0.0, help="std of action noise added by the expert (diversity; the "
                   "recorded label is the noisy action)")
    c.add_argument("--dart", type=float, default=0.0, help="DART demos: std of noise on the executed dx, dy, dz only; the "
                   "recorded label is the demonstrator's clean action from the perturbed state (default 0: off)")
    c.add_argument("--detour", type=float, default=0.0, help="fraction of demos with one recovery detour early on (a dive "
                   "or a drift off the object, sometimes a grasp on nothing); training skips the windows that overlap it, "
                   "so a policy learns the recovery (default 0: off)")
    c.add_argument("--env", action="append", metavar="KEY=VALUE", help="TabletopConfig override (repeatable)")
    _add_env_flags(c)
    c.add_argument("--demonstrator", default=None, metavar="SPEC",
                   help="'expert' (default) or 'package.module:factory', called as factory(env, **demonstrator args)")
    c.add_argument("--demonstrator-arg", action="append", metavar="KEY=VALUE", help="argument for the demonstrator factory (repeatable)")
    c.add_argument("--workers", type=int, default=1, help="tasks collected at once in separate processes")
    c.add_argument("--overwrite", action="store_true",
                   help="record every task anew; by default a task whose file a run of the same request finished is "
                        "kept, and a file of another request (episodes, seed offset, noise, env ...) is refused")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(fn=cmd_collect)

    e = sub.add_parser("eval", help="success rates with 95%% CIs on held-out seeds")
    e.add_argument("--policy", default="expert", help="'expert' or 'package.module:factory'")
    e.add_argument("--policy-arg", action="append", metavar="KEY=VALUE", help="argument for the policy factory (repeatable)")
    e.add_argument("--name", default="", help="policy name in the report")
    e.add_argument("--split", choices=sorted(SPLITS), help="evaluate the split's seen and unseen tasks")
    e.add_argument("--tasks", help="explicit tasks instead of (or restricting) a split; another env: its task names")
    e.add_argument("--episodes", type=int, default=20, help="episodes per task (K)")
    e.add_argument("--seeds", default="test", choices=["val", "test"], help="seed range")
    e.add_argument("--seed-offset", type=int, default=0, help="offset into the seed range")
    e.add_argument("--out", required=True, help="output directory for eval.json / eval.md")
    e.add_argument("--mcap", action="store_true", help="record every episode to OUT/episodes.mcap")
    e.add_argument("--rrd", action="store_true", help="record to OUT/episodes.rrd (Rerun)")
    e.add_argument("--rrd-episodes", type=int, default=1, help="episodes per task to put in the .rrd")
    e.add_argument("--env", action="append", metavar="KEY=VALUE", help="TabletopConfig override (repeatable)")
    _add_env_flags(e)
    e.add_argument("--workers", type=int, default=1, help="episodes in this many processes (one thread each)")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.set_defaults(fn=cmd_eval)

    v = sub.add_parser("view", help="summarise an episode MCAP (file or directory) and convert it to .rrd")
    v.add_argument("path", help="episode .mcap file or a directory of them")
    v.add_argument("--rrd", help="output .rrd (default: next to the input)")
    v.add_argument("--task", help="only episodes of this task ('lemon->bowl' or the instruction)")
    v.add_argument("--limit", type=int, default=0, help="at most this many episodes (0: all)")
    v.add_argument("--no-rrd", action="store_true", help="only print the summary")
    v.add_argument("--spawn", action="store_true", help="open the Rerun viewer on the result (needs a display)")
    v.set_defaults(fn=cmd_view)

    return ap


def main(argv: list[str] | None = None) -> int:
    from skillmemo.protocol.config import os_error_text

    from .workers import StopSignals
    from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable

    args = build_parser().parse_args(argv)
    stop = StopSignals()  # SIGTERM stops it as Ctrl-C does: clean-up, one line, 143
    try:
        with stop:
            return int(args.fn(args) or 0)
    except ValueError as e:
        print(f"skillmemo-sim {args.cmd}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # --out is a file or under one, not writable, a missing input ...
        print(f"skillmemo-sim {args.cmd}: error: {os_error_text(e)}", file=sys.stderr)
        return 2
    except MemoryRejected as e:  # the policy's memory refused it: a bank that does not exist or does not fit
        hint = ""
        if e.code in (ErrorCode.UNKNOWN_BANK, ErrorCode.FEATURE_SPACE_MISMATCH, ErrorCode.DIM_MISMATCH):
            hint = " (name the bank with --policy-arg bank=NAME; skillmemo-mem banks lists them)"
        print(f"skillmemo-sim {args.cmd}: refused: {e}{hint}", file=sys.stderr)
        return 1
    except MemoryUnavailable as e:
        print(f"skillmemo-sim {args.cmd}: {e} (is skillmemo-memd running? --policy-arg memory=zenoh:ENDPOINT names it)",
              file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        kept = {"collect": f"{getattr(args, 'out', '')} holds the tasks finished so far (the ones under way "
                           "are not kept); run the same command again: it keeps them and records the rest",
                "eval": "nothing was written (eval.json is written at the end); run the same command again"}.get(
                    args.cmd, "nothing was written")
        print(f"\nskillmemo-sim {args.cmd}: {stop.what}; {kept}", file=sys.stderr)
        return stop.status


if __name__ == "__main__":
    sys.exit(main())
