"""Pre-check study: small models, offline P0-P3 (``policy_client.diagnostics``), no rollouts.

    skillmemo-study prechecks --work runs/prechecks --out results/prechecks
    skillmemo-study prechecks --work runs/prechecks --out results/prechecks --variants base,dp --layouts paper

Every :class:`PrecheckStudyConfig` field is a flag (``skillmemo-study prechecks --help``).

One command, resumable: it collects the smoke-scale demos when missing (comp1's training tasks
and, on other train seeds, comp1's unseen pairs), trains each variant once (a checkpoint that
exists is kept), and runs the pre-checks of each (variant, memory layout) whose JSON does not
exist yet; then it writes ``summary.json`` and ``summary.md`` from all the JSONs.  One
training at a time, one torch thread.

Variants (the small model of every run: latent 64, channels 32, 2 blocks, 2000 steps)::

    base          the current default objective (lb, z-loss, PID synergy)
    ri-var-0.03   + route_info="variational", weight 0.03 (warm-up 300 steps, ramp 200)
    ri-var-0.1    + the same at weight 0.1
    ri-plug-0.1   + route_info="plugin", weight 0.1, capped at 0.5 bits per slot
    lever-ri      task_path="router" (the gate as the lever) + ri-var-0.1
    ri-plug-0.1-s1   ri-plug-0.1 with training seed 1 (is a pass robust?)
    lever-plug    task_path="router" + ri-plug-0.1
    pid-heads-0.1 pid_estimator="heads" at pid_weight 0.1 (the paper's synergy term with a gradient)
    base-allobs, lever-plug-allobs   the same on demos with goal_features="all" (99-d, no task selection)
    ri-var-0.3, ri-plug-0.03, ri-plug-0.3   the rest of the weight sweeps (3 values each)
    base-6k, base-allobs-6k   base and base-allobs at 6000 steps (P0 with a larger budget)
    dp            the plain Diffusion Policy baseline (N = 1, no gate losses), for P0

Memory layouts of the P2/P3 banks (no retraining: the bank is built from the checkpoint)::

    paper         key=mean, value=step0, stride=L, align=resample (the study's bank)
    aligned       key=start, value=chunk, stride=4 (overlapping), align=index
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skillmemo.protocol.config import Config, add_config_flags, config_error, opt

from ..common import parse_study

log = logging.getLogger("skillmemo.prechecks")

SMALL = {"latent_dim": 64, "channels": 32, "n_blocks": 2, "encoder_hidden": 128, "expert_hidden": 64, "router_hidden": 64,
         "moe_after_block": 0}
RI = {"route_info_start": 300, "route_info_ramp": 200}
PLUG = {"route_info": "plugin", "route_info_weight": 0.1, "route_info_cap": 0.5, **RI}
# name: (ModelConfig fields, TrainConfig fields, observation: TabletopConfig.goal_features of the demos)
VARIANTS: dict[str, tuple[dict, dict, str]] = {
    "base": ({}, {}, "task"),
    "ri-var-0.03": ({}, {"route_info": "variational", "route_info_weight": 0.03, **RI}, "task"),
    "ri-var-0.1": ({}, {"route_info": "variational", "route_info_weight": 0.1, **RI}, "task"),
    "ri-plug-0.1": ({}, PLUG, "task"),
    "lever-ri": ({"task_path": "router"}, {"route_info": "variational", "route_info_weight": 0.1, **RI}, "task"),
    "ri-plug-0.1-s1": ({}, {**PLUG, "seed": 1}, "task"),
    "lever-plug": ({"task_path": "router"}, PLUG, "task"),
    "pid-heads-0.1": ({}, {"pid_estimator": "heads", "pid_weight": 0.1}, "task"),
    "base-allobs": ({}, {}, "all"),
    "lever-plug-allobs": ({"task_path": "router"}, PLUG, "all"),
    # the weight sweeps (>= 3 values each) and a larger budget (P0 at 3x the steps)
    "ri-var-0.3": ({}, {"route_info": "variational", "route_info_weight": 0.3, **RI}, "task"),
    "ri-plug-0.03": ({}, {**PLUG, "route_info_weight": 0.03}, "task"),
    "ri-plug-0.3": ({}, {**PLUG, "route_info_weight": 0.3}, "task"),
    "base-6k": ({}, {"steps": 6000}, "task"),
    "base-allobs-6k": ({}, {"steps": 6000}, "all"),
    "dp": ({"n_experts": 1}, {"lb_weight": 0.0, "z_weight": 0.0, "pid_weight": 0.0}, "task"),  # P0's baseline (no gate)
}
LAYOUTS: dict[str, tuple[dict, dict]] = {
    "paper": ({}, {"align": "resample"}),
    "aligned": ({"key": "start", "value": "chunk", "stride": 4}, {"align": "index"}),
}
UNSEEN = "strawberry->plate,lemon->bowl"  # comp1's unseen pairs (sim_bridge.tasks.SPLITS)


@dataclass
class PrecheckStudyConfig(Config):
    """The pre-check study's choices; every field is a flag of ``skillmemo-study prechecks``."""

    variants: tuple = opt(tuple(VARIANTS), "model variants to train and check (of VARIANTS)", of="str", min_len=1)
    layouts: tuple = opt(tuple(LAYOUTS), "memory layouts of the P2/P3 banks (of LAYOUTS)", of="str", min_len=1)
    steps: int = opt(2000, "optimiser steps per model", min=1)
    episodes: int = opt(20, "demos per task when collecting", min=1)
    seed: int = opt(0, "training seed", min=0)

    def __post_init__(self):
        super().__post_init__()
        for name, known in (("variants", VARIANTS), ("layouts", LAYOUTS)):
            bad = [n for n in getattr(self, name) if n not in known]
            if bad:
                raise config_error(self, name, f"names {bad[0]!r}, not one of {tuple(known)}")


def collect(work: Path, episodes: int, obs: str = "task") -> tuple[Path, Path]:
    """The comp1 training demos and the unseen-pair demos (train seeds from 500), with the observation ``obs``."""
    sfx = "" if obs == "task" else f"-{obs}"
    demos, unseen = work / f"demos-comp1{sfx}", work / f"demos-comp1-unseen{sfx}"
    for out, tasks, offset in ((demos, "comp1:train", 0), (unseen, UNSEEN, 500)):
        if not (out / "collect.json").exists():
            subprocess.run([sys.executable, "-m", "skillmemo.sim_bridge.cli", "collect", "--tasks", tasks, "--episodes", str(episodes),
                            "--seed-offset", str(offset), "--out", str(out), "--env", f"goal_features={obs}", "--quiet"], check=True)
    return demos, unseen


def train_checkpoint(ckpt: Path, name: str, demos: Path, model: dict, train: dict, steps: int, seed: int) -> Path:
    """Train one small model on ``demos`` (one thread, no progress bar) and save it to ``ckpt``:
    ModelConfig fields ``model``, TrainConfig fields ``train`` on top of steps and seed."""
    from skillmemo.policy_client.checkpoint import save_checkpoint
    from skillmemo.policy_client.config import TrainConfig
    from skillmemo.policy_client.trainer import train_policy

    ckpt.parent.mkdir(parents=True, exist_ok=True)
    tc = TrainConfig(**{"steps": steps, "seed": seed, "progress": False, "num_threads": 1, "log_every": 100, **train})
    # with checkpoint_every, a stopped run resumes from the state file (kept beside the checkpoint)
    res, ds = train_policy(str(demos), model, tc, state_path=ckpt.with_suffix(".state.pt") if tc.checkpoint_every else None)
    save_checkpoint(ckpt, res.policy, tc, ds.task_names, extra={"history": res.history, "seconds": res.seconds})
    log.info("trained %s in %.0fs (final mse %.4f)", name, res.seconds, res.history[-1]["mse"])
    return ckpt


def train(name: str, demos: Path, work: Path, steps: int, seed: int) -> Path:
    ckpt = work / "ckpt" / f"{name}.pt"
    if ckpt.exists():
        return ckpt
    model, tr, _ = VARIANTS[name]
    return train_checkpoint(ckpt, name, demos, {**SMALL, **model}, tr, steps, seed)


def check(name: str, layout: str, ckpt: Path, demos: Path, unseen: Path, out: Path, seed: int) -> Path:
    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.policy_client.config import MemoryBuildConfig
    from skillmemo.policy_client.diagnostics import precheck

    path = out / f"{name}__{layout}.json"
    if path.exists():
        return path
    policy, meta = load_checkpoint(ckpt)
    build, fusion = LAYOUTS[layout]
    rep = precheck(policy, str(demos), str(unseen), MemoryBuildConfig(segment_len=policy.cfg.horizon, **build), seed=seed, **fusion)
    hist = meta.extra.get("history", [])
    rep = {"variant": name, "layout": layout, "model": VARIANTS[name][0], "train": VARIANTS[name][1], "obs": VARIANTS[name][2],
           "train_seconds": meta.extra.get("seconds"), "final_train": hist[-1] if hist else None, **rep}
    out.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".tmp-{os.getpid()}")
    tmp.write_text(json.dumps(rep, indent=1))
    os.replace(tmp, path)
    return path


def gradient_probe(demos: Path, work: Path, out: Path, seed: int) -> Path:
    """Router gradient norm of each auxiliary term alone (weight 1), on one batch of 256, at init and
    at the trained ``base`` checkpoint: is task-independent routing a stationary set of L_PID?"""
    import torch

    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.policy_client.dataset import EpisodeDataset
    from skillmemo.policy_client.pid import pid_synergy_loss
    from skillmemo.policy_client.routing import SlotHeads, route_info_loss
    from skillmemo.policy_client.trainer import build_policy, model_config_for

    path = out / "router_gradients.json"
    if path.exists():
        return path
    ds = EpisodeDataset(str(demos), 2, 16)
    b = ds.batch(np.random.default_rng(seed).integers(0, len(ds), 256))
    obs, tok, task = (torch.from_numpy(b[k]) for k in ("obs", "tokens", "task"))
    init = build_policy(model_config_for(ds, SMALL), ds, seed)
    policies = {"init": init}
    if (work / "ckpt" / "base.pt").exists():
        policies["trained_base"] = load_checkpoint(work / "ckpt" / "base.pt")[0]
    rep = {}
    for where, pol in policies.items():
        torch.manual_seed(seed)
        heads = SlotHeads(pol.cfg.n_experts, pol.cfg.task_vocab)
        terms = {
            "pid": lambda g: pid_synergy_loss(g.probs, task, ds.n_tasks),
            "lb": lambda g: pol.moe.aux_losses(g)["lb"],
            "route_info_plugin": lambda g: route_info_loss("plugin", g.probs, tok, pol.cfg.task_vocab)[0],
            "route_info_variational": lambda g: route_info_loss("variational", g.probs, tok, pol.cfg.task_vocab, heads)[0],
        }
        rep[where] = {}
        for name, fn in terms.items():
            pol.zero_grad(set_to_none=True)
            with torch.enable_grad():
                fn(pol.plan(obs, tok).gate).backward()
            grads = [p.grad.norm() ** 2 for p in pol.moe.router.parameters() if p.grad is not None]
            rep[where][name] = float(torch.stack(grads).sum().sqrt()) if grads else 0.0
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"batch": 256, "router_grad_norm": rep}, indent=1))
    return path


def _ci(d: dict, f: str = "{:.3f}") -> str:
    return f"{f.format(d['mean'])} [{f.format(d['lo'])}, {f.format(d['hi'])}]"


def summarise(out: Path) -> dict:
    rows = []
    for p in sorted(out.glob("*__*.json")):
        r = json.loads(p.read_text())
        u = r["P3"].get("unseen", {})
        rows.append({"variant": r["variant"], "layout": r["layout"], "P0_held": r["P0"]["held"], "P0_unseen": r["P0"].get("unseen"),
                     "P1_held_mi_task": r["P1"]["held"]["mi_top1_task_bits"], "P1_held_h_task": r["P1"]["held"]["task_entropy_bits"]["mean"],
                     "P1_held_mi_progress": r["P1"]["held"]["mi_top1_progress_bits"],
                     "P1_unseen_mi_task": r["P1"].get("unseen", {}).get("mi_top1_task_bits"),
                     "P2_d_noise": r["P2"]["d_noise"], "P2_d_swap": r["P2"]["d_swap"], "P2_d_memory": r["P2"]["d_memory"],
                     "P3_held_diff": r["P3"]["held"]["diff"], "P3_unseen_diff": u.get("diff"), "P3_unseen_passes": u.get("passes"),
                     "P3_unseen_weight_l1": u.get("weight_l1"), "train_seconds": r.get("train_seconds")})
    summary = {"rows": rows, "written": time.strftime("%Y-%m-%d %H:%M:%S")}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    lines = ["| variant | memory | P0 held | P0 unseen | P1 I(top1;task) held (H) | P1 unseen | P1 I(top1;progress) | "
             "P2 d noise | d swap | d memory | P3 held: with - without | P3 unseen: with - without | passes |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for w in rows:
        lines.append(f"| {w['variant']} | {w['layout']} | {_ci(w['P0_held'])} | {_ci(w['P0_unseen'])} | "
                     f"{_ci(w['P1_held_mi_task'], '{:.2f}')} ({w['P1_held_h_task']:.2f}) | {_ci(w['P1_unseen_mi_task'], '{:.2f}')} | "
                     f"{_ci(w['P1_held_mi_progress'], '{:.2f}')} | {_ci(w['P2_d_noise'])} | {_ci(w['P2_d_swap'])} | "
                     f"{_ci(w['P2_d_memory'])} | {_ci(w['P3_held_diff'], '{:+.4f}')} | {_ci(w['P3_unseen_diff'], '{:+.4f}')} | "
                     f"{'yes' if w['P3_unseen_passes'] else 'no'} |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    return summary


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="skillmemo-study prechecks", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="runs/prechecks", help="demos and checkpoints (default runs/prechecks)")
    ap.add_argument("--out", default="results/prechecks", help="the small JSON results (default results/prechecks)")
    add_config_flags(ap, PrecheckStudyConfig, "the study (PrecheckStudyConfig)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args, cfg = parse_study(build_parser(), PrecheckStudyConfig, argv)
    if cfg is None:
        return 2
    import torch

    torch.set_num_threads(1)
    names, layouts = list(cfg.variants), list(cfg.layouts)
    work, out = Path(args.work), Path(args.out)
    for name in names:
        demos, unseen = collect(work, cfg.episodes, VARIANTS[name][2])
        ckpt = train(name, demos, work, cfg.steps, cfg.seed)
        for lay in layouts:
            t0 = time.perf_counter()
            check(name, lay, ckpt, demos, unseen, out, cfg.seed)
            log.info("precheck %s / %s: %.0fs", name, lay, time.perf_counter() - t0)
        summarise(out)
    gradient_probe(collect(work, cfg.episodes)[0], work, out, cfg.seed)
    print((out / "summary.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
