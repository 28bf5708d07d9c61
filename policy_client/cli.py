"""Command line of the policy side: ``skillmemo-policy <command>`` (or ``python -m skillmemo.policy_client``).

Commands::

    train         --demos PATH --out CKPT  [every ModelConfig and TrainConfig field as a flag]
    build-memory  --ckpt CKPT --demos PATH (--memory SPEC | --connect ENDPOINT | --data DIR)  [MemoryBuildConfig flags]
    info          --ckpt CKPT
    precheck      --ckpt CKPT --demos PATH [--unseen-demos PATH] --out P.json  [MemoryBuildConfig flags, fusion flags]

Flags are generated from the config dataclasses (``--n-experts 5``, ``--no-task-in-encoder``,
``--task-vocab 6,4``) with their help texts, so the CLI and the configs never drift apart.
``train`` takes obs/action sizes, the task vocabulary and the task names from the demonstrations
unless given.

Example (recorded demos in demos/, memd on the default endpoint)::

    skillmemo-policy train --demos demos --out run/policy.pt --steps 2000 --n-experts 5
    skillmemo-policy build-memory --ckpt run/policy.pt --demos demos --connect tcp/127.0.0.1:7447 --bank skills
    skillmemo-policy info --ckpt run/policy.pt
    skillmemo-policy precheck --ckpt run/policy.pt --demos demos --unseen-demos demos-unseen --out run/precheck.json

Exit status: 0 on success, 1 when the memory refused a request, 2 on bad usage or a bad value
(a flag, a config field, a missing file), 3 when no memory server answered.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

from skillmemo.protocol.config import add_config_flags, config_from_args
from skillmemo.client.session import add_zenoh_args

from .config import MemoryBuildConfig, ModelConfig, TrainConfig


def cmd_train(args: argparse.Namespace) -> int:
    from dataclasses import fields

    from .checkpoint import save_checkpoint
    from .placement import resolve_device
    from .train_state import default_state_path, read_state
    from .trainer import train_policy

    # the ModelConfig fields given as flags; obs/action sizes and the task vocabulary not given come from the demos
    model_fields = {f.name: getattr(args, f.name) for f in fields(ModelConfig) if getattr(args, f.name, None) is not None}
    tc = config_from_args(TrainConfig, args)
    state = args.state or default_state_path(args.out)
    if args.restart and os.path.exists(state):
        os.unlink(state)
    dev = resolve_device(tc.device)  # a GPU this machine lacks is refused here, before the demos load
    if os.path.exists(state):
        read_state(state)  # a corrupt or foreign file is refused before anything else is said or loaded
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"skillmemo-policy train: device {dev}" + (" (auto)" if tc.device == "auto" else "")
              + (f", resuming from {state}" if os.path.exists(state) else ""), file=sys.stderr, flush=True)
    res, ds = train_policy(args.demos, model_fields, tc, state_path=state)
    if int(os.environ.get("RANK", "0")) != 0:  # torchrun: rank 0 writes the checkpoint and the summary
        return 0
    fs = save_checkpoint(args.out, res.policy, tc, ds.task_names, extra={"history": res.history, "demos": str(args.demos)})
    print(json.dumps({"checkpoint": str(args.out), "state": str(state), "feature_space": fs, "episodes": len(ds.episodes),
                      "samples": len(ds), "step": res.step, "resumed_from": res.resumed_from, "device": res.device,
                      "world_size": res.world_size, "seconds": round(res.seconds, 2),
                      "samples_per_s": round(res.samples_per_s, 1), "final": res.history[-1] if res.history else None}))
    return 0


def memory_spec(args: argparse.Namespace) -> str:
    """The :func:`~skillmemo.client.factory.open_memory` spec the flags name: ``--memory SPEC``,
    or its shorthands ``--data DIR`` (``local:DIR``), ``--connect EP`` (``zenoh:EP``, repeatable)
    and ``--config FILE`` (``zenoh:FILE``); none of them is ``local`` (RAM only)."""
    given = [f for f, v in (("--memory", args.memory), ("--data", args.data), ("--connect", args.connect),
                            ("--config", args.config)) if v]
    if len(given) > 1:
        raise ValueError(f"give one of --memory, --data, --connect, --config (got {' and '.join(given)}); "
                         "put endpoints and security in the Zenoh config file")
    if args.listen:
        raise ValueError(f"--listen {args.listen} does not apply to build-memory, a client of the memory; "
                         "use a Zenoh config file (--config) for a listening peer")
    if args.memory:
        return args.memory
    if args.data:
        return f"local:{args.data}"
    if args.connect:
        return "zenoh:" + ",".join(args.connect)
    if args.config:
        return f"zenoh:{args.config}"
    return "local"


def _memory(args: argparse.Namespace):
    from skillmemo.client.factory import open_memory

    spec = memory_spec(args)
    mode = args.mode if spec.startswith("zenoh:") or spec.endswith(".json5") else None
    if args.mode and mode is None:
        raise ValueError(f"--mode {args.mode} applies only to a remote memory, not to {spec!r}")
    return open_memory(spec, timeout=args.timeout, mode=mode)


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


def cmd_precheck(args: argparse.Namespace) -> int:
    from .checkpoint import load_checkpoint
    from .diagnostics import precheck

    for flag, path in (("--demos", args.demos), ("--unseen-demos", args.unseen_demos)):
        if path is not None and not os.path.exists(path):
            raise FileNotFoundError(f"{flag} {path}: no such file or directory")
    policy, meta = load_checkpoint(args.ckpt)
    build = config_from_args(MemoryBuildConfig, args, segment_len=meta.model_config.horizon)
    rep = precheck(policy, args.demos, args.unseen_demos, build, lam=args.lam, delta=args.retrieve_delta, top_n=args.top_n,
                   align=args.align, align_offset=args.align_offset, holdout=args.holdout, n_sensitivity=args.samples,
                   n_boot=args.n_boot, seed=args.seed)
    rep = {"checkpoint": str(args.ckpt), "feature_space": meta.feature_space, "model_config": meta.model_config.to_dict(),
           "train_config": meta.train_config.to_dict() if meta.train_config else None, **rep}
    out = os.fspath(args.out)
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    tmp = f"{out}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(rep, f, indent=1)
    os.replace(tmp, out)
    p3 = rep["P3"].get("unseen", rep["P3"]["held"])
    print(json.dumps({"out": out, "P0_held": rep["P0"]["held"], "P1_mi_task_fraction": rep["P1"]["held"]["mi_task_fraction"],
                      "P2_swap_over_noise": rep["P2"]["swap_over_noise"], "P2_memory_over_noise": rep["P2"]["memory_over_noise"],
                      "P3_diff": p3["diff"], "P3_passes": p3["passes"], "seconds": rep["seconds"]}))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="skillmemo-policy", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-v", "--verbose", action="store_true", help="log at INFO")
    sub = ap.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train an EGTS diffusion policy on demonstrations")
    t.add_argument("--demos", required=True, help="MCAP file or directory of recorded episodes")
    t.add_argument("--out", required=True, help="checkpoint path to write")
    t.add_argument("--state", default=None, help="resumable training-state file (default: OUT's name with .state.pt); "
                   "if it exists the run resumes from it, refused in one line when it is corrupt or from another config")
    t.add_argument("--restart", action="store_true", help="delete the training state first and train from step 0")
    add_config_flags(t, ModelConfig, "model (ModelConfig)",
                     default_text={"obs_dim": "inferred from the demos", "action_dim": "inferred from the demos",
                                   "task_vocab": "inferred from the demos' tokens"})
    add_config_flags(t, TrainConfig, "training (TrainConfig)")
    t.set_defaults(fn=cmd_train)

    b = sub.add_parser("build-memory", help="insert the skill segments of demonstrations into a bank")
    b.add_argument("--ckpt", required=True)
    b.add_argument("--demos", required=True)
    b.add_argument("--memory", default=None, metavar="SPEC",
                   help="the memory to build into: local, local:DIR, zenoh:tcp/HOST:PORT or zenoh:FILE.json5 "
                        "(default local, RAM only; --data/--connect/--config are shorthands)")
    b.add_argument("--data", default=None, help="in-process durable bank directory (= --memory local:DIR)")
    # the same Zenoh flags as skillmemo-memd and skillmemo-mem: --connect, --mode, --config
    add_zenoh_args(b, default_mode="client")
    b.add_argument("--timeout", type=float, default=10.0, help="per-call memory deadline in seconds")
    add_config_flags(b, MemoryBuildConfig, "memory building (MemoryBuildConfig)")
    b.set_defaults(fn=cmd_build_memory)

    i = sub.add_parser("info", help="print a checkpoint's config and feature-space id")
    i.add_argument("--ckpt", required=True)
    i.set_defaults(fn=cmd_info)

    pc = sub.add_parser("precheck", help="offline pre-checks P0-P3 of a checkpoint on demos (diagnostics.py), to JSON")
    pc.add_argument("--ckpt", required=True)
    pc.add_argument("--demos", required=True, help="the training demos (seen tasks): held-out part for P0-P2, bank for P3")
    pc.add_argument("--unseen-demos", default=None, help="expert demos of unseen pairs (P1 and P3 on unseen pairs)")
    pc.add_argument("--out", required=True, help="JSON file to write")
    pc.add_argument("--lam", type=float, default=0.5, help="lambda of the fusion (default 0.5)")
    pc.add_argument("--retrieve-delta", type=float, default=-1.0, help="reliability threshold of the retrievals (default -1: fuse all)")
    pc.add_argument("--top-n", type=int, default=4, help="entries per retrieval (default 4)")
    pc.add_argument("--align", choices=("resample", "index"), default="resample", help="FusionConfig.align (default resample)")
    pc.add_argument("--align-offset", type=int, default=0, help="FusionConfig.align_offset (default 0)")
    pc.add_argument("--holdout", type=float, default=0.2, help="fraction of each task's demos held out (default 0.2)")
    pc.add_argument("--samples", type=int, default=256, help="chunks sampled for P2 (default 256)")
    pc.add_argument("--n-boot", type=int, default=1000, help="bootstrap resamples per interval (default 1000)")
    pc.add_argument("--seed", type=int, default=0, help="seed of samples, noise and bootstrap (default 0)")
    add_config_flags(pc, MemoryBuildConfig, "the P2/P3 banks (MemoryBuildConfig)")
    pc.set_defaults(fn=cmd_precheck)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from skillmemo.protocol.errors import MemoryRejected, MemoryUnavailable

    try:
        return args.fn(args)
    except MemoryRejected as e:  # the memory refused the request
        print(f"skillmemo-policy: refused: {e}", file=sys.stderr)
        return 1
    except MemoryUnavailable as e:
        print(f"skillmemo-policy: {e} (is skillmemo-memd running and reachable?)", file=sys.stderr)
        return 3
    except (ValueError, FileNotFoundError) as e:  # a bad flag value, config field or path
        print(f"skillmemo-policy: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
