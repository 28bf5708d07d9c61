"""The few-shot lifelong study at reduced scale: k demos of unseen pairs in memory, no retraining, test seeds.

    skillmemo-study fewshot-study --work runs/fewshot --out results/fewshot_study
    skillmemo-study fewshot-study --out results/fewshot_study --summary-only

One command, resumable (a result JSON that exists is kept; demos and checkpoints under ``--work``
are those of ``study/research/fewshot.py`` and are collected or trained only when missing):

1. Data: ``study/research/fewshot.py``'s training demos (``all_pairs`` minus the four held-out pairs
   ``HELD``, 30 per pair) and its memory pool (the first 10 demos of each held-out pair, train
   seeds from 500); the first k of each pair go into memory.
2. Models (one training seed): ``base-m`` (the medium EGTS policy, N = 5 experts) and
   ``regent-goal-m`` (the same size, retrieval-conditioned denoiser, "goal" key).
3. Arms, each ``--episodes`` TEST-seed episodes per pair (``sim_bridge.evaluate``), paired on
   the same (pair, seed)::

       none       base-m, no memory (k does not matter: run once)
       gate       base-m with in-process gate memory (SkillMemoPolicy + LocalMemory): a bank built by
                  policy_client's memory builder from the training demos + the k demos of each pair;
                  lambda, delta and top-N as --lam/--delta/--top-n (the main study's choice, which is
                  also the policy default: 0.5, 0.5, 4)
       mechanism  m-regent-goal-mixed (study/research/fewshot.py MECHANISMS): regent-goal-m conditioned on the
                  2 nearest chunks by the goal key from a bank of the training demos + the k demos
       none-own   regent-goal-m with an empty memory (the mechanism's own model alone)
       finetune   base-m fine-tuned on the k demos of each pair (--finetune-steps, lr 3e-4), no memory;
                  k = 0 is ``none`` (nothing to fine-tune on) and is not rerun
       finetune-mix  the same fine-tuning with rehearsal: the k demos of each pair replicated so that they
                  make up about half of the sampled windows, the training demos the other half (the
                  trainer samples windows uniformly and has no weighted sampler); same steps, lr, seed

4. Paired differences (Newcombe interval, exact McNemar; ``study/stats.py``): every method
   against ``none`` at the same k, the mechanism against ``none-own``, memory against
   both fine-tunings, rehearsal against naive fine-tuning; ``summary.md``, ``summary.json`` and ``success_vs_k.png`` in ``--out``.
5. A fleet run from k = 0 (``--fleet-robots`` > 0): ``skillmemo-robot`` processes on the
   held-out pairs against one real memd, a bank of capacity ``--fleet-capacity`` seeded about
   half full from the training demos only (no demo of a held-out pair), growing with the
   robots' successful segments (``study/experiment.py`` fleet_processes); ``fleet/fleet.json``.

The chosen mechanism is m-regent-goal-mixed: of the two best arms on the VALIDATION seeds
(results/fewshot/summary.md, pooled over 160 paired episodes at k = 3), it had the larger gain
against its own model without memory (+8.8 [+1.0, +16.3] against m-regent-goal's +7.5 [-0.6,
+15.5]) and against base-m (+5.0 against +3.7).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from skillmemo.protocol import defaults
from skillmemo.protocol.config import Config, add_config_flags, config_error, opt

from . import fewshot
from .. import common
from ..common import chunk_windows, parse_study, save_figure, write_json
from ..memory_check import gate_memory
from .fewshot import fewshot_data, k_demos

log = logging.getLogger("skillmemo.fewshot_study")

BASE = "base-m"  # the product's policy: the medium EGTS model (N = 5 experts)
MECHANISM = "m-regent-goal-mixed"  # chosen on the validation seeds (module docstring)
METHODS = ("none", "gate", "mechanism", "none-own", "finetune", "finetune-mix")
K_FREE = ("none", "none-own")  # arms that do not depend on k: run once
FINETUNE = ("finetune", "finetune-mix")  # fine-tuned base-m, no memory; k = 0 is ``none``
FT_LR = 3e-4  # study/research/fewshot.py finetune's learning rate
FACTORY = "skillmemo.study.research.fewshot_study:arm_policy"


@dataclass
class FewShotStudyConfig(Config):
    """The study's scale; every field is a flag of ``skillmemo-study fewshot-study``."""

    pairs: tuple = opt(fewshot.HELD, "held-out pairs to run (of study.fewshot.HELD)", of="str", min_len=1)
    ks: tuple = opt(fewshot.KS, "demos of each pair in memory (or fine-tuned on)", of="int", min=0, min_len=1)
    methods: tuple = opt(METHODS, "arms to run (none is always run: every comparison needs it)", of="str", min_len=1)
    episodes: int = opt(100, "test-seed episodes per pair per (method, k)", min=1)
    seed: int = opt(0, "the one training seed (and the sampling-noise seed)", min=0)
    force_steps: int = opt(None, "train both models this many steps instead of their own budget (tiny test runs)", kind="int",
                           min=1)
    finetune_steps: int = opt(300, "optimiser steps of the fine-tuning baseline", min=1)
    lam: float = opt(defaults.LAM, "gate memory: lambda of the fusion", min=0.0, max=1.0)
    delta: float = opt(defaults.DELTA, "gate memory: reliability threshold of the bank", min=-1.0, max=1.0)
    top_n: int = opt(defaults.TOP_N, "gate memory: entries retrieved per chunk", min=1)
    per_train: int = opt(30, "training demos per training pair (when collected)", min=1)
    per_held: int = opt(fewshot.POOL + fewshot.TEST, "demos per held-out pair (when collected; the first 10 are the pool)",
                        min=1)
    workers: int = opt(2, "evaluation processes per arm", min=1)
    fleet_robots: int = opt(2, "robot processes of the fleet run (0 = no fleet run)", min=0)
    fleet_episodes: int = opt(60, "episodes per fleet robot", min=1)
    fleet_capacity: int = opt(100, "bank capacity of the fleet run (small, so pruning happens)", min=2)

    def __post_init__(self):
        super().__post_init__()
        bad = [p for p in self.pairs if p not in fewshot.HELD]
        if bad:
            raise config_error(self, "pairs", f"names {bad[0]!r}, not a held-out pair {fewshot.HELD}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise config_error(self, "methods", f"names {bad[0]!r}, not one of {METHODS}")
        if max(self.ks) > fewshot.POOL:
            raise config_error(self, "ks", f"asks for more demos than the memory pool holds ({fewshot.POOL})")
        if max(self.ks) > self.per_held:
            raise config_error(self, "ks", f"asks for more demos than per_held={self.per_held} collects")
        if len(set(self.ks)) != len(self.ks) or len(set(self.pairs)) != len(self.pairs):
            raise ValueError(f"FewShotStudyConfig: ks={self.ks} and pairs={self.pairs} must not repeat")


class ScaleMismatch(ValueError):
    """A result file under --out was made at another scale (episodes, pairs; fine-tuning steps for a
    fine-tuned arm) than this run asks for.  A method or k that has no result file yet is not a
    scale change: its arms run and join the others (resuming with a longer ``--methods``)."""


# ---------------------------------------------------------------------------- data, models
def mix_copies(k_demos: list, train_eps: list) -> int:
    """How many times to replicate the k demos so that they make up about half of the windows
    (EpisodeDataset has one window per step, sampled uniformly): round(train windows / k windows)."""
    k_win = sum(len(e) for e in k_demos)
    if not k_win:
        raise ValueError("mix_copies: the k demos hold no step (k = 0 has nothing to fine-tune on)")
    return max(1, round(sum(len(e) for e in train_eps) / k_win))


def finetune_ckpt(work: Path, pairs: tuple, k: int, steps: int, seed: int, mix: bool = False) -> tuple[Path, float, dict]:
    """base-m fine-tuned on the k demos of each pair (the settings of study/research/fewshot.py finetune),
    saved under ``work/ckpt``; returns the checkpoint, its training seconds and its meta (kept
    beside it).  ``mix``: rehearsal, the k demos replicated (:func:`mix_copies`) among the training
    demos, so each batch is about half new pairs and half training pairs; same steps, lr and seed.

    Example::

        ck, secs, meta = finetune_ckpt(Path("runs/fewshot"), fewshot.HELD, 3, 300, 0, mix=True)
    """
    from skillmemo.policy_client.checkpoint import load_checkpoint, save_checkpoint
    from skillmemo.policy_client.config import TrainConfig
    from skillmemo.policy_client.dataset import EpisodeDataset
    from skillmemo.policy_client.trainer import Trainer

    tag = "" if tuple(pairs) == fewshot.HELD else "-" + "-".join(p.replace("->", "_") for p in pairs)
    name = "finetune-mix" if mix else "finetune"
    ckpt = work / "ckpt" / f"{name}-{BASE}-k{k}-s{steps}{tag}.pt"
    meta = ckpt.with_suffix(".json")
    if ckpt.exists() and meta.exists():
        m = json.loads(meta.read_text())
        return ckpt, m["train_seconds"], m
    policy, m = load_checkpoint(work / "ckpt" / f"{BASE}.pt")
    train_eps, pool = fewshot_data(work, pairs)
    new = k_demos(pool, k)
    info: dict = {"k_demos": len(new)}
    if mix:
        r = mix_copies(new, train_eps)
        k_win, t_win = r * sum(len(e) for e in new), sum(len(e) for e in train_eps)
        eps = new * r + train_eps
        info.update(copies=r, train_demos=len(train_eps), k_window_share=k_win / (k_win + t_win))
    else:
        eps = new
    ds = EpisodeDataset(eps, policy.cfg.obs_steps, policy.cfg.horizon)
    tc = TrainConfig(steps=steps, seed=seed, lr=FT_LR, warmup_steps=10, progress=False, num_threads=1, ema_decay=0.0,
                     pid_weight=0.0, log_every=100)
    res = Trainer(policy.train(), ds, tc).train()
    save_checkpoint(ckpt, res.policy, tc, m.task_names, extra={"finetune_of": BASE, "k": k, "seconds": res.seconds, "mix": mix})
    info = {"train_seconds": res.seconds, "k": k, "steps": steps, "lr": FT_LR, "pairs": list(pairs), "mix": mix, **info}
    write_json(meta, info)
    return ckpt, res.seconds, info


# ---------------------------------------------------------------------------- the arms' policies
def arm_policy(work: str, method: str, k: int, pairs: list, seed: int = 0, lam: float = defaults.LAM,
               delta: float = defaults.DELTA, top_n: int = defaults.TOP_N, ckpt: str | None = None):
    """The closed-loop policy of one arm, built in each evaluation worker (``PolicySpec`` factory).

    Example::

        pol = arm_policy("runs/fewshot", "gate", 3, list(fewshot.HELD))   # base-m + gate memory, k = 3
    """
    import torch

    from skillmemo.policy_client.action_memory import FewShotPolicy, Mechanism
    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.policy_client.config import FusionConfig
    from skillmemo.policy_client.runtime import SkillMemoPolicy

    torch.set_num_threads(1)
    w = Path(work)
    if method not in METHODS:
        raise ValueError(f"arm_policy method={method!r} is not one of {METHODS}")
    off = FusionConfig(use_memory=False, seed=seed, report_feedback=False)
    if method == "none":
        return SkillMemoPolicy(load_checkpoint(w / "ckpt" / f"{BASE}.pt")[0], None, off)
    if method in FINETUNE:
        if ckpt is None:
            raise ValueError(f"arm_policy method={method!r} needs ckpt= (the fine-tuned checkpoint)")
        return SkillMemoPolicy(load_checkpoint(ckpt)[0], None, off)
    model, bank, key, fields = fewshot.MECHANISMS[MECHANISM]
    if method == "none-own":
        return FewShotPolicy(load_checkpoint(w / "ckpt" / f"{model}.pt")[0], None, Mechanism(**fields), seed=seed)
    train_eps, pool = fewshot_data(w, tuple(pairs))
    eps = k_demos(pool, k) + train_eps
    if method == "mechanism":
        from skillmemo.policy_client.action_memory import ActionMemory

        policy = load_checkpoint(w / "ckpt" / f"{model}.pt")[0]
        mem = ActionMemory.from_episodes(policy, eps, key=key, dims=fewshot.goal_dims())
        return FewShotPolicy(policy, mem, Mechanism(**fields), seed=seed)
    return _gate_policy(load_checkpoint(w / "ckpt" / f"{BASE}.pt")[0], eps, seed, lam, delta, top_n)


def _gate_policy(policy, episodes: list, seed: int, lam: float, delta: float, top_n: int):
    from skillmemo.policy_client.config import FusionConfig
    from skillmemo.policy_client.runtime import SkillMemoPolicy

    if policy.cfg.n_experts < 2:
        raise ValueError(f"gate memory needs an EGTS policy with n_experts > 1 (this one has {policy.cfg.n_experts}): "
                         "with one expert the fused gate is the gate, and memory is a no-op")
    mem, _ = gate_memory(policy, episodes, delta)
    cfg = FusionConfig(bank="fewshot", lam=lam, delta=None, top_n=top_n, seed=seed, report_feedback=False)
    return SkillMemoPolicy(policy, mem, cfg, owns_memory=True)


# ---------------------------------------------------------------------------- running the arms
def arm_path(out: Path, method: str, k: int) -> Path:
    return out / "arms" / (f"{method}.json" if method in K_FREE else f"{method}-k{k}.json")


def run_arm(cfg: FewShotStudyConfig, work: Path, out: Path, method: str, k: int) -> dict:
    """One (method, k) arm on the test seeds; its JSON (per-(pair, seed) outcomes) is kept."""
    from skillmemo.sim_bridge.evaluate import PolicySpec, evaluate
    from skillmemo.sim_bridge.tasks import parse_task

    path = arm_path(out, method, k)
    if path.exists():
        r = json.loads(path.read_text())
        if r["episodes_per_pair"] != cfg.episodes or sorted(r["outcomes"]) != sorted(cfg.pairs):
            raise ScaleMismatch(f"{path} holds {r['episodes_per_pair']} episodes of {sorted(r['outcomes'])}, this run asks for "
                             f"{cfg.episodes} of {sorted(cfg.pairs)}: give another --out")
        if method in FINETUNE and r.get("finetune_steps") != cfg.finetune_steps:
            raise ScaleMismatch(f"{path} was fine-tuned {r.get('finetune_steps')} steps, this run asks for "
                                f"finetune_steps={cfg.finetune_steps}: give another --out")
        return r
    extra: dict = {}
    kw = {"work": str(work), "method": method, "k": k, "pairs": list(cfg.pairs), "seed": cfg.seed, "lam": cfg.lam,
          "delta": cfg.delta, "top_n": cfg.top_n}
    if method in FINETUNE:
        ck, secs, meta = finetune_ckpt(work, cfg.pairs, k, cfg.finetune_steps, cfg.seed, mix=method == "finetune-mix")
        kw["ckpt"] = str(ck)
        extra = {"finetune_steps": cfg.finetune_steps, "finetune_seconds": secs}
        if method == "finetune-mix":
            extra["finetune_mix"] = {x: meta[x] for x in ("copies", "train_demos", "k_demos", "k_window_share")}
    t0 = time.perf_counter()
    rep = evaluate(PolicySpec(FACTORY, kw), [parse_task(p) for p in cfg.pairs], episodes=cfg.episodes, seeds="test",
                   policy_name=method if method in K_FREE else f"{method} k={k}", progress=True, workers=cfg.workers)
    res = {"method": method, "k": None if method in K_FREE else k, "episodes_per_pair": cfg.episodes, "seeds": "test",
           "successes": sum(t.successes for t in rep.tasks), "n": sum(t.episodes for t in rep.tasks),
           "outcomes": {t.task: {str(s): bool(v) for s, v in t.outcomes().items()} for t in rep.tasks},
           "per_pair": {t.task: [t.successes, t.episodes] for t in rep.tasks},
           "memory": {t.task: t.memory for t in rep.tasks}, "wall_seconds": time.perf_counter() - t0, **extra}
    res["success"] = res["successes"] / res["n"]
    write_json(path, res)
    log.info("arm %s: %d/%d in %.0fs", path.stem, res["successes"], res["n"], res["wall_seconds"])
    return res


def insert_seconds(work: Path, pairs: tuple, ks: tuple, delta: float) -> dict:
    """Memory's "training" time: the seconds to add the k demos of each pair to a bank already
    holding the training demos (gate memory: memory builder into LocalMemory; the mechanism:
    ActionMemory keys), measured once here in-process."""
    import torch

    from skillmemo.policy_client.action_memory import ActionMemory
    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.policy_client.memory import build_memory

    torch.set_num_threads(1)
    train_eps, pool = fewshot_data(work, pairs)
    base = load_checkpoint(work / "ckpt" / f"{BASE}.pt")[0]
    own = load_checkpoint(work / "ckpt" / f"{fewshot.MECHANISMS[MECHANISM][0]}.pt")[0]
    out = {}
    mem, bc = gate_memory(base, train_eps, delta)
    try:
        for k in sorted(x for x in ks if x > 0):
            new = [e for p in pool for e in pool[p][:k]]
            t0 = time.perf_counter()
            r = build_memory(base, new, mem, bc)
            gate_s = time.perf_counter() - t0  # demos already inserted at a smaller k are skipped (idempotent build)
            t0 = time.perf_counter()
            ActionMemory.from_episodes(own, new, key="goal", dims=fewshot.goal_dims())
            out[str(k)] = {"gate_seconds": gate_s, "gate_entries_added": len(r.ids), "mechanism_seconds": time.perf_counter() - t0}
    finally:
        mem.close()
    return out


def retrieval_share(work: Path, pairs: tuple, ks: tuple) -> dict:
    """Offline, on the held-out pairs' offline test demos (study/research/fewshot.py TEST, never in memory):
    how often the mechanism's R nearest entries come from the k demos of the query's own pair,
    against their share of the mixed bank.  Does the pair's handful of demos even get retrieved?"""
    import torch

    from skillmemo.policy_client.action_memory import ActionMemory
    from skillmemo.policy_client.checkpoint import load_checkpoint

    torch.set_num_threads(1)
    _, test = fewshot.split_held(work / "demos-unseen")
    train_eps, pool = fewshot_data(work, pairs)
    own = load_checkpoint(work / "ckpt" / f"{fewshot.MECHANISMS[MECHANISM][0]}.pt")[0]
    test_eps = [e for p in pairs for e in test[p]]
    if not test_eps:
        return {}
    obs, tok = chunk_windows(own, test_eps)  # (C, To, D_obs), (C, K)
    out = {}
    for k in sorted(x for x in ks if x > 0):
        kd = k_demos(pool, k)
        mem = ActionMemory.from_episodes(own, kd + train_eps, key="goal", dims=fewshot.goal_dims())
        idx, _ = mem.retrieve(mem.query_keys(own, obs, tok), own.cfg.retrieval_cond)  # (C, R)
        own_pair = (mem.episode[idx] < len(kd)) & (mem.tokens[idx] == tok[:, None, :]).all(-1)  # (C, R) the k demos come first
        mine = mem.episode < len(kd)  # (M,) entries of the k demos (of every pair)
        own_share = (mem.tokens[mine][None] == tok[:, None, :]).all(-1).sum(1) / len(mem)  # (C,) the query's pair's share
        out[str(k)] = {"entries": len(mem), "pair_entries": int(mine.sum()) // len(pairs), "bank_share": float(own_share.mean()),
                       "retrieved_share": float(own_pair.mean()), "queries": int(len(obs))}
    return out


def run_fleet(cfg: FewShotStudyConfig, work: Path, out: Path) -> dict:
    """The fleet from k = 0: robots on the held-out pairs, a bank seeded from the training demos only."""
    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.policy_client.config import FusionConfig
    from skillmemo.protocol.episodes import read_episodes

    from ..experiment import fleet_processes, seed_half_full
    from ..layout import write_json

    path = out / "fleet" / "fleet.json"
    if path.exists():
        return json.loads(path.read_text())
    ckpt = work / "ckpt" / f"{BASE}.pt"
    L = load_checkpoint(ckpt)[0].cfg.horizon
    seed_eps = seed_half_full(read_episodes(work / "demos-train"), cfg.fleet_capacity, L)
    held = [e for e in seed_eps if e.task in {t for t in cfg.pairs}]
    if held:
        raise RuntimeError(f"the fleet's seed demos hold {len(held)} demos of held-out pairs")
    fusion = FusionConfig(bank="fewshot-fleet", lam=cfg.lam, delta=cfg.delta, top_n=cfg.top_n, seed=cfg.seed,
                          robot_id="robot", insert_on_success=True, report_feedback=True)
    memd = MemdProcess(work / "memd-fleet", log_path=work / "memd-fleet.log").start()
    t0 = time.perf_counter()
    try:
        run = fleet_processes(memd, ckpt, seed_eps, fusion=fusion, capacity=cfg.fleet_capacity, robots=cfg.fleet_robots,
                              episodes=cfg.fleet_episodes, logs=[work / "fleet" / f"robot-{i}.jsonl" for i in range(cfg.fleet_robots)],
                              task_args=["--tasks", ",".join(cfg.pairs)])
    finally:
        memd.close()
    res = {**run.to_json(), "seeded_episodes": len(seed_eps), "wall_seconds": time.perf_counter() - t0}
    write_json(path, res)
    return res


# ---------------------------------------------------------------------------- summary
def _pairs_of(a: dict, b: dict) -> list[tuple[bool, bool]]:
    """Matched (a, b) outcomes over the (pair, seed) both arms ran."""
    return [(a["outcomes"][t][s], b["outcomes"][t][s]) for t in a["outcomes"] if t in b["outcomes"]
            for s in a["outcomes"][t] if s in b["outcomes"][t]]


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def _diff(d: dict) -> str:
    if d["diff"] is None:
        return "-"
    return f"{100 * d['diff']:+.1f} [{100 * d['ci'][0]:+.1f}, {100 * d['ci'][1]:+.1f}], p = {d['p_mcnemar']:.3f}"


def load_arms(out: Path) -> dict:
    """(method, k) -> arm result; k-free arms under k = None."""
    arms = {}
    for p in sorted((out / "arms").glob("*.json")) if (out / "arms").exists() else []:
        r = json.loads(p.read_text())
        arms[(r["method"], r["k"])] = r
    return arms


def arm_at(arms: dict, method: str, k: int) -> dict | None:
    """The arm a method runs at k: k-free arms at any k, fine-tuning (either) at k = 0 is ``none``."""
    if method in K_FREE:
        return arms.get((method, None))
    if method in FINETUNE and k == 0:
        return arms.get(("none", None))
    return arms.get((method, k))


def fleet_summary(fleet: dict) -> dict:
    """Success over time (windows in finishing order), entries by origin and prunes by reason."""
    from ..layout import FleetRun

    run = FleetRun.from_json({k: v for k, v in fleet.items() if k in FleetRun.__dataclass_fields__})
    s = common.fleet_summary(run)  # the main study's summary of a fleet run, then this study's extras
    origin_over_time = []
    for w in s["windows"]:
        end = run.episodes[w["episodes"][1] - 1].t_end - run.t0
        smp = [x for x in run.samples if x["t"] <= end]
        origin_over_time.append(smp[-1]["robots"] if smp else None)
    by_task: dict = {}
    for e in run.episodes:
        by_task.setdefault(e.task, [0, 0])
        by_task[e.task][0] += int(e.success)
        by_task[e.task][1] += 1
    return {**s, "entries_by_origin": run.final.get("robots", {}), "entries_by_origin_windows": origin_over_time,
            "per_pair": by_task, "seeded_episodes": fleet.get("seeded_episodes"), "wall_seconds": fleet.get("wall_seconds")}


def summarise(cfg: FewShotStudyConfig, out: Path) -> dict:
    """summary.json and summary.md (and the plot) from every result file present."""
    from skillmemo.sim_bridge.evaluate import wilson_interval

    from ..stats import paired_difference

    arms = load_arms(out)
    none = arms.get(("none", None))
    rows, paired = {}, []
    for m in cfg.methods:
        rows[m] = {}
        for k in cfg.ks:
            a = arm_at(arms, m, k)
            if a is None:
                continue
            lo, hi = wilson_interval(a["successes"], a["n"])
            rows[m][str(k)] = {"success": a["success"], "n": a["n"], "ci": [lo, hi],
                               "ran": "k-free" if m in K_FREE else ("= none" if (m in FINETUNE and k == 0) else "own arm")}
    comps = [("gate", "none"), ("mechanism", "none"), ("finetune", "none"), ("finetune-mix", "none"), ("mechanism", "none-own"),
             ("none-own", "none"), ("gate", "finetune"), ("mechanism", "finetune"), ("gate", "finetune-mix"),
             ("mechanism", "finetune-mix"), ("finetune-mix", "finetune")]
    for a_name, b_name in comps:
        if a_name not in cfg.methods or b_name not in cfg.methods + ("none",):
            continue
        for k in cfg.ks:
            if (a_name == "none-own" and k != cfg.ks[0]) or ({a_name, b_name} & set(FINETUNE) and k == 0):
                continue  # at k = 0 a fine-tuned arm is `none`: nothing to compare
            a, b = arm_at(arms, a_name, k), arm_at(arms, b_name, k)
            if a is None or b is None:
                continue
            d = paired_difference(_pairs_of(a, b))
            paired.append({"a": a_name, "b": b_name, "k": None if a_name in K_FREE else k, **d})
    for m in ("gate", "mechanism"):  # the few-shot question itself: do the pair's demos add anything to k = 0?
        if m not in cfg.methods or 0 not in cfg.ks:
            continue
        for k in cfg.ks:
            a, b = arm_at(arms, m, k), arm_at(arms, m, 0)
            if k and a is not None and b is not None:
                paired.append({"a": m, "b": f"{m} k=0", "k": k, **paired_difference(_pairs_of(a, b))})
    fleet_p = out / "fleet" / "fleet.json"
    fleet = fleet_summary(json.loads(fleet_p.read_text())) if fleet_p.exists() else None
    costs = json.loads((out / "insert_seconds.json").read_text()) if (out / "insert_seconds.json").exists() else {}
    timing = json.loads((out / "timing.json").read_text()) if (out / "timing.json").exists() else {}
    share = json.loads((out / "retrieval_share.json").read_text()) if (out / "retrieval_share.json").exists() else {}
    s = {"config": cfg.to_dict(), "base": BASE, "mechanism": MECHANISM, "rates": rows, "paired": paired, "fleet": fleet,
         "insert_seconds": costs, "timing": timing, "retrieval_share": share,
         "finetune_seconds": {str(r["k"]): r["finetune_seconds"] for (m, _), r in arms.items() if m == "finetune"},
         "finetune_mix_seconds": {str(r["k"]): r["finetune_seconds"] for (m, _), r in arms.items() if m == "finetune-mix"},
         "finetune_mix": {str(r["k"]): r["finetune_mix"] for (m, _), r in arms.items() if m == "finetune-mix"},
         "memory": {f"{m}" + ("" if k is None else f"-k{k}"): r["memory"] for (m, k), r in arms.items()},
         "per_pair": {f"{m}" + ("" if k is None else f"-k{k}"): r["per_pair"] for (m, k), r in arms.items()}}
    write_json(out / "summary.json", s)
    png = plot(s, out / "success_vs_k.png") if rows and none is not None else None
    (out / "summary.md").write_text(to_markdown(s, png))
    return s


def plot(s: dict, path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    styles = {"none": ("k", "--"), "none-own": ("grey", ":"), "gate": ("tab:blue", "-"), "mechanism": ("tab:red", "-"),
              "finetune": ("tab:green", "-"), "finetune-mix": ("tab:olive", "-.")}
    for i, (m, row) in enumerate(s["rates"].items()):
        ks = sorted(int(k) for k in row)
        if not ks:
            continue
        y = np.array([100 * row[str(k)]["success"] for k in ks])  # (n_k,)
        lo = np.array([100 * row[str(k)]["ci"][0] for k in ks])
        hi = np.array([100 * row[str(k)]["ci"][1] for k in ks])
        x = np.arange(len(ks)) + (i - 2.5) * 0.06  # k on a categorical axis, methods dodged
        c, ls = styles.get(m, ("tab:purple", "-"))
        label = {"gate": "gate memory (base-m)", "mechanism": MECHANISM, "none": "no memory (base-m)",
                 "none-own": "regent-goal-m, no memory", "finetune": "fine-tuned on k demos",
                 "finetune-mix": "fine-tuned, k demos + training demos"}.get(m, m)
        ax.errorbar(x, y, yerr=[y - lo, hi - y], color=c, ls=ls, marker="o", capsize=3, label=label)
        ax.set_xticks(np.arange(len(ks)), [str(k) for k in ks])
    ax.set_xlabel("k demos of each held-out pair")
    ax.set_ylabel("test success, held-out pairs (%)")
    ax.set_title("few-shot study, one training seed (95% Wilson intervals)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def to_markdown(s: dict, png: Path | None) -> str:
    cfg = s["config"]
    ks = [str(k) for k in cfg["ks"]]
    L = [f"# Few-shot lifelong study (reduced scale): {len(cfg['pairs'])} held-out pairs, one training seed ({cfg['seed']})", "",
         f"Test seeds, {cfg['episodes']} episodes per pair per (method, k); policy {BASE} (N = 5 experts); "
         f"mechanism {MECHANISM}; gate memory lambda {cfg['lam']}, delta {cfg['delta']}, top-N {cfg['top_n']}; "
         f"fine-tuning {cfg['finetune_steps']} steps. Pairs: {', '.join(cfg['pairs'])}.", "",
         "Success (%) [95% Wilson], n per cell:", "",
         "| method | " + " | ".join(f"k = {k}" for k in ks) + " |", "|---|" + "---|" * len(ks)]
    for m, row in s["rates"].items():
        cells = []
        for k in ks:
            r = row.get(k)
            cells.append("-" if r is None else f"{_pct(r['success'])} [{_pct(r['ci'][0])}, {_pct(r['ci'][1])}] (n = {r['n']})"
                         + (" (= none)" if r["ran"] == "= none" else ""))
        L.append(f"| {m} | " + " | ".join(cells) + " |")
    L += ["", "k-free arms (none, none-own) ran once and are shown at every k; fine-tuning (either) at k = 0 is `none`. "
          "finetune: on the k demos only; finetune-mix: the same steps, lr and seed with rehearsal, the k demos replicated "
          "to about half of the sampled windows, the training demos the other half.", "",
          "Paired differences (points, A - B, Newcombe 95% interval, exact McNemar p), matched on (pair, test seed):", "",
          "| A | B | k | n | A - B [95%], p |", "|---|---|---|---|---|"]
    for d in s["paired"]:
        L.append(f"| {d['a']} | {d['b']} | {'-' if d['k'] is None else d['k']} | {d['n']} | {_diff(d)} |")
    mix, mix_s = s.get("finetune_mix", {}), s.get("finetune_mix_seconds", {})
    if s["finetune_seconds"] or mix_s or s["insert_seconds"]:
        L += ["", "| k | fine-tuning wall time | fine-tuning with rehearsal: wall time (k demos x copies + training demos, "
                  "k demos' share of windows) | gate memory: insert the k demos | mechanism: add the k demos |",
              "|---|---|---|---|---|"]
        for k in ks:
            if k == "0":
                continue
            ft, fm, mx = s["finetune_seconds"].get(k), mix_s.get(k), mix.get(k)
            ins = s["insert_seconds"].get(k, {})
            g, mech = ins.get("gate_seconds"), ins.get("mechanism_seconds")
            fm_cell = "-" if fm is None else (f"{fm:.1f} s ({mx['k_demos']} x {mx['copies']} + {mx['train_demos']}, "
                                             f"{100 * mx['k_window_share']:.0f}%)")
            L.append(f"| {k} | {'-' if ft is None else f'{ft:.1f} s'} | {fm_cell} | {'-' if g is None else f'{g:.2f} s'} | "
                     f"{'-' if mech is None else f'{mech:.3f} s'} |")
    if s.get("retrieval_share"):
        L += ["", "Offline, on the held-out pairs' test demos (never in memory): how often the mechanism's nearest "
                  "entries are the k demos of the query's own pair, against their share of the bank:", "",
              "| k | bank entries | entries of one pair (mean) | the query's pair's share of the bank | its share of the retrieved |", "|---|---|---|---|---|"]
        for k, r in s["retrieval_share"].items():
            L.append(f"| {k} | {r['entries']} | {r['pair_entries']} | {100 * r['bank_share']:.1f}% | {100 * r['retrieved_share']:.1f}% |")
    L += ["", "Per pair (successes / episodes):", "", "| arm | " + " | ".join(cfg["pairs"]) + " |", "|---|" + "---|" * len(cfg["pairs"])]
    for name, pp in s["per_pair"].items():
        L.append(f"| {name} | " + " | ".join(f"{pp[p][0]}/{pp[p][1]}" if p in pp else "-" for p in cfg["pairs"]) + " |")
    mem_rows = []
    for name, per in s["memory"].items():
        st: dict = {}
        sims, chunks = [], 0
        for m in per.values():
            for k2, v in (m.get("status") or {}).items():
                st[k2] = st.get(k2, 0) + v
            if m.get("mean_similarity") is not None:
                sims.append((m["mean_similarity"], m["chunks"]))
            chunks += m.get("chunks", 0)
        if st.get("ok", 0) + st.get("unreliable", 0):
            sim = sum(a * b for a, b in sims) / max(sum(b for _, b in sims), 1) if sims else None
            mem_rows.append(f"| {name} | {chunks} | {st.get('ok', 0) / chunks:.2f} | {'-' if sim is None else f'{sim:.2f}'} |")
    if mem_rows:
        L += ["", "Memory use per arm (chunks; fraction of chunks fused, i.e. reliable for gate memory; mean similarity: "
                  "gate = mean top-N cosine, mechanism = top-1 exp(-L2) of the goal key):", "",
              "| arm | chunks | used | similarity |", "|---|---|---|---|"] + mem_rows
    f = s.get("fleet")
    if f:
        L += ["", f"## Fleet from k = 0: {f['robots']} robot processes, one memd, bank capacity {f['capacity']}", "",
              f"{f['episodes']} episodes on the held-out pairs; the bank was seeded from {f['seeded_episodes']} training demos "
              f"(no demo of a held-out pair). {f['inserted']} segments inserted, {f['final_entries']} entries at the end; "
              f"prunes by reason {f['prunes']}; entries by origin at the end {f['entries_by_origin']}; reliable fraction "
              f"{f['reliable_fraction']:.2f}; memory status counts {f['status_counts']}; wall time {f['wall_seconds']:.0f} s.", "",
              "| episodes (finishing order) | success [95%] | inserted | entries after | by origin | prunes (age/unused/failure) | "
              "reliable | robot retrieval p50 |", "|---|---|---:|---:|---|---|---:|---:|"]
        for w, org in zip(f["windows"], f["entries_by_origin_windows"]):
            pr = w["prunes"] or {}
            sr = w["success"]
            rf = f"{100 * w['reliable_fraction']:.0f}%" if w["reliable_fraction"] is not None else "-"
            lat = f"{w['robot_latency_ms_p50']:.1f} ms" if w["robot_latency_ms_p50"] is not None else "-"
            orgs = ", ".join(f"{k2} {v}" for k2, v in sorted((org or {}).items()))
            L.append(f"| {w['episodes'][0]}-{w['episodes'][1] - 1} | {_pct(sr['rate'])} [{_pct(sr['ci'][0])}, {_pct(sr['ci'][1])}] | "
                     f"{w['inserted']} | {w['entries']} | {orgs} | {pr.get('age', 0)}/{pr.get('unused', 0)}/{pr.get('failure', 0)} | "
                     f"{rf} | {lat} |")
        fh, sh = f["first_half"], f["second_half"]
        L += ["", f"First half {_pct(fh['rate'])}% [{_pct(fh['ci'][0])}, {_pct(fh['ci'][1])}], second half {_pct(sh['rate'])}% "
                  f"[{_pct(sh['ci'][0])}, {_pct(sh['ci'][1])}]; per pair " +
              ", ".join(f"{p} {a}/{n}" for p, (a, n) in f["per_pair"].items()) + "."]
    if s.get("timing"):
        L += ["", "Wall time by stage (s, summed over invocations): " +
              ", ".join(f"{k} {v:.0f}" for k, v in s["timing"].get("stage_seconds", {}).items())]
    if png is not None:
        L += ["", f"![success vs k]({png.name})"]
    return "\n".join(L) + "\n"


# ---------------------------------------------------------------------------- the command
def run(cfg: FewShotStudyConfig, work: Path, out: Path) -> dict:
    """Every stage whose result is missing, then the summary; stage times go to timing.json."""
    import torch

    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    stages: dict[str, float] = {}

    def stage(name, fn):
        t = time.perf_counter()
        r = fn()
        stages[name] = stages.get(name, 0.0) + time.perf_counter() - t
        return r

    t_all, started = time.perf_counter(), time.strftime("%Y-%m-%dT%H:%M:%S")
    try:
        stage("collect", lambda: fewshot.collect(work, cfg.per_train, cfg.per_held, only=("train", "held")))
        model = fewshot.MECHANISMS[MECHANISM][0]
        for m in (BASE, model):
            stage("train", lambda: fewshot.train(m, work / "demos-train", work, 2000, cfg.seed, cfg.force_steps))
        ins = out / "insert_seconds.json"
        if not ins.exists() and {"gate", "mechanism"} & set(cfg.methods):
            write_json(ins, stage("insert_seconds", lambda: insert_seconds(work, cfg.pairs, cfg.ks, cfg.delta)))
        share = out / "retrieval_share.json"
        if not share.exists() and "mechanism" in cfg.methods:
            write_json(share, stage("retrieval_share", lambda: retrieval_share(work, cfg.pairs, cfg.ks)))
        todo = [("none", cfg.ks[0])] + [(m, k) for m in cfg.methods if m != "none" for k in cfg.ks
                                         if not (m in K_FREE and k != cfg.ks[0]) and not (m in FINETUNE and k == 0)]
        for i, (m, k) in enumerate(todo):
            log.info("arm %d/%d: %s%s", i + 1, len(todo), m, "" if m in K_FREE else f" k={k}")
            stage("arms", lambda: run_arm(cfg, work, out, m, k))
            summarise(cfg, out)
        if cfg.fleet_robots:
            stage("fleet", lambda: run_fleet(cfg, work, out))
    finally:
        prev = json.loads((out / "timing.json").read_text()) if (out / "timing.json").exists() else {"invocations": []}
        inv = prev["invocations"] + [{"started": started, "wall_seconds": time.perf_counter() - t_all,
                                      "stage_seconds": stages}]
        tot: dict[str, float] = {}
        for x in inv:
            for k2, v in x["stage_seconds"].items():
                tot[k2] = tot.get(k2, 0.0) + v
        write_json(out / "timing.json", {"invocations": inv, "stage_seconds": tot,
                                             "wall_seconds": sum(x["wall_seconds"] for x in inv)})
    return summarise(cfg, out)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="skillmemo-study fewshot-study", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="runs/fewshot", help="demos and checkpoints (study/research/fewshot.py's; default runs/fewshot)")
    ap.add_argument("--out", default="results/fewshot_study", help="the result files (default results/fewshot_study)")
    ap.add_argument("--summary-only", action="store_true", help="rewrite summary.md/json and the plot from the result files")
    add_config_flags(ap, FewShotStudyConfig, "the study (FewShotStudyConfig)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args, cfg = parse_study(build_parser(), FewShotStudyConfig, argv)
    if cfg is None:
        return 2
    out = Path(args.out)
    try:
        s = summarise(cfg, out) if args.summary_only else run(cfg, Path(args.work), out)
    except ScaleMismatch as e:
        print(f"skillmemo-study fewshot-study: error: {e}", file=sys.stderr)
        return 2
    print((out / "summary.md").read_text())
    return 0 if s["rates"] else 1


if __name__ == "__main__":
    sys.exit(main())
