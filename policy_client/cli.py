"""Command line of the policy side: ``python -m skillmemo.policy_client <command>``.

Commands::

    train         --demos PATH --out CKPT  [every ModelConfig and TrainConfig field as a flag]
    build-memory  --ckpt CKPT --demos PATH (--connect ENDPOINT | --data DIR)  [MemoryBuildConfig flags]
    info          --ckpt CKPT

Flags are generated from the config dataclasses (``--n-experts 5``, ``--no-task-in-encoder``,
``--task-vocab 6,4``) with their help texts, so the CLI and the configs never drift apart.
``train`` takes obs/action sizes, the task vocabulary and the task names from the demonstrations
unless given.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from typing import Any

from skillmemo.protocol.session import add_zenoh_args

from .config import MemoryBuildConfig, ModelConfig, TrainConfig


def _parse_tuple(s: str) -> tuple[int, ...]:
    return tuple(int(x) for x in s.split(",") if x.strip())


def _parse_nullable_float(s: str) -> float | None:
    return None if s.lower() in ("none", "null", "") else float(s)


def add_config_flags(ap: argparse.ArgumentParser, cls: type, title: str) -> None:
    """One flag per dataclass field, default None (= keep the dataclass default)."""
    g = ap.add_argument_group(title)
    for f in dataclasses.fields(cls):
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        helptext = f"{f.metadata.get('help', '')} (default {default!r})".replace("%", "%%")
        if isinstance(default, bool):
            g.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=None, help=helptext)
        elif isinstance(default, tuple):
            g.add_argument(flag, dest=f.name, type=_parse_tuple, default=None, help=helptext, metavar="A,B")
        elif f.metadata.get("nullable"):
            g.add_argument(flag, dest=f.name, type=_parse_nullable_float, default=None, help=helptext)
        else:
            typ = float if (isinstance(default, float) or f.metadata.get("float")) else type(default)
            choices = f.metadata.get("choices")
            g.add_argument(flag, dest=f.name, type=typ, default=None, choices=choices, help=helptext)


def config_from_args(cls: type, args: argparse.Namespace, **overrides: Any):
    kw = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if getattr(args, f.name, None) is not None}
    for k, v in overrides.items():
        kw.setdefault(k, v)
    return cls(**kw)


def cmd_train(args: argparse.Namespace) -> int:
    from dataclasses import fields

    from .checkpoint import save_checkpoint
    from .trainer import train_policy

    # the ModelConfig fields given as flags; obs/action sizes and the task vocabulary not given come from the demos
    model_fields = {f.name: getattr(args, f.name) for f in fields(ModelConfig) if getattr(args, f.name, None) is not None}
    tc = config_from_args(TrainConfig, args)
    res, ds = train_policy(args.demos, model_fields, tc)
    fs = save_checkpoint(args.out, res.policy, tc, ds.task_names, extra={"history": res.history, "demos": str(args.demos)})
    print(json.dumps({"checkpoint": str(args.out), "feature_space": fs, "episodes": len(ds.episodes), "samples": len(ds),
                      "seconds": round(res.seconds, 2), "samples_per_s": round(res.samples_per_s, 1),
                      "final": res.history[-1] if res.history else None}))
    return 0


def _memory(args: argparse.Namespace):
    if args.connect or args.config:
        from skillmemo.protocol.client import MemoryClient
        from skillmemo.protocol.session import zenoh_args_from

        return MemoryClient(zenoh_args=zenoh_args_from(args), timeout=args.timeout)
    from skillmemo.memory_server.local import LocalMemory

    return LocalMemory(args.data)


def cmd_build_memory(args: argparse.Namespace) -> int:
    from .checkpoint import load_checkpoint
    from .memory import build_memory

    policy, meta = load_checkpoint(args.ckpt)
    cfg = config_from_args(MemoryBuildConfig, args, segment_len=meta.model_config.horizon)
    with _memory(args) as mem:
        rep = build_memory(policy, args.demos, mem, cfg)
        stats = mem.stats(rep.bank.name)
    print(json.dumps({"bank": rep.bank.to_wire(), "inserted": len(rep.ids), "segments": rep.n_segments,
                      "episodes": rep.n_episodes, "seconds": round(rep.seconds, 2), "entries": stats.get("entries")}))
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from .checkpoint import load_checkpoint

    policy, meta = load_checkpoint(args.ckpt)
    print(json.dumps({"feature_space": meta.feature_space, "model_config": meta.model_config.to_dict(),
                      "train_config": meta.train_config.to_dict() if meta.train_config else None,
                      "task_names": meta.task_names, "params": sum(p.numel() for p in policy.parameters())}, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m skillmemo.policy_client", description="SkillMemo policy side")
    ap.add_argument("-v", "--verbose", action="store_true", help="log at INFO")
    sub = ap.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train an EGTS diffusion policy on demonstrations")
    t.add_argument("--demos", required=True, help="MCAP file or directory of recorded episodes")
    t.add_argument("--out", required=True, help="checkpoint path to write")
    add_config_flags(t, ModelConfig, "model (ModelConfig)")
    add_config_flags(t, TrainConfig, "training (TrainConfig)")
    t.set_defaults(fn=cmd_train)

    b = sub.add_parser("build-memory", help="insert the skill segments of demonstrations into a bank")
    b.add_argument("--ckpt", required=True)
    b.add_argument("--demos", required=True)
    b.add_argument("--data", default=None, help="in-process durable bank directory (when neither --connect nor --config)")
    # the same Zenoh flags as skillmemo-memd and skillmemo-mem: --connect, --mode, --listen, --config
    add_zenoh_args(b, default_mode="client")
    b.add_argument("--timeout", type=float, default=10.0, help="per-call memory deadline in seconds")
    add_config_flags(b, MemoryBuildConfig, "memory building (MemoryBuildConfig)")
    b.set_defaults(fn=cmd_build_memory)

    i = sub.add_parser("info", help="print a checkpoint's config and feature-space id")
    i.add_argument("--ckpt", required=True)
    i.set_defaults(fn=cmd_info)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from skillmemo.protocol.errors import MemoryRejected, MemoryUnavailable

    try:
        return args.fn(args)
    except (ValueError, MemoryRejected, MemoryUnavailable) as e:  # bad config/input, refused or absent memory
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
