"""Offline pre-checks of a checkpoint: can memory of gates help it at all, before any rollout?

``skillmemo-policy precheck --ckpt C --demos D [--unseen-demos U] --out p.json`` (or
:func:`precheck`) measures four things on recorded expert demos, each with a 95% interval from
a bootstrap over episodes (percentile, ``n_boot`` resamples):

P0 learnability
    open-loop action error on held-out demos of the seen tasks (``split_episodes``: per task the
    last 20% are held out; the rest build the P2 bank): at every chunk start t = 0, Ta, 2Ta, ...
    the chunk is sampled from the demo's own observations and compared with the demo's actions
    a_t .. a_{t+Ta-1}, as the mean L2 distance per step in the trainer's normalised action units.
P1 routing
    I(top-1 expert; task) / H(task) and I(top-1; progress) (``analysis.routing_information``), on
    the held-out demos and on the unseen-pair demos.  Near zero: the experts are not task skills.
P2 the gate is a lever
    ``analysis.gate_sensitivity``: how far the chunk moves under a gate swap (another task's
    weights) and under memory fusion (bank of the other 80%), against a second noise draw.
P3 offline memory benefit
    on the unseen-pair demos, the P0 error with memory (an in-process bank built from ALL the
    training demos, ``MemoryBuildConfig`` as given) minus without, paired per episode: the same
    chunk starts and the same initial noise in both arms, so only the fused gate differs.  Memory
    passes P3 only if the interval lies below zero.  Also reported for the held-out seen demos.

The banks are in-process, so ``MemoryBuildConfig.bank`` is not used: the report's ``banks`` names
the two (``BANK_KEEP``, ``BANK_ALL``) with what each holds, and every P2/P3 section its ``bank``;
``build`` is how they were built, without a bank name: ``build.kind`` says what kind of memory
(``"gate"``: keys from the encoder's latents, values the L x N gate sequences of
``memory.build_memory``), then the ``MemoryBuildConfig`` settings.

Example::

    from skillmemo.policy_client.diagnostics import precheck
    from skillmemo.policy_client.checkpoint import load_checkpoint
    policy, _ = load_checkpoint("run/policy.pt")
    rep = precheck(policy, "demos/comp1", "demos/comp1-unseen")
    print(rep["P3"]["unseen"]["diff"])        # {"mean": ..., "lo": ..., "hi": ...}
"""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np
import torch

from skillmemo.protocol import defaults
from skillmemo.protocol.episodes import Episode
from skillmemo.protocol.interface import Memory

from .analysis import gate_sensitivity, mi_bits, routing_counts, split_episodes
from .config import MemoryBuildConfig
from .dataset import load_episodes, window_indices
from .fusion import fuse, memory_prior
from .memory import build_memory
from .model import EGTSPolicy

__all__ = ["bootstrap_mean", "open_loop_error", "routing_with_intervals", "precheck", "BANK_KEEP", "BANK_ALL"]

# the in-process banks of :func:`precheck` (the report's ``banks`` says what each held)
BANK_KEEP = "precheck-keep"  # the training demos not held out: P2 and P3 on the held-out demos
BANK_ALL = "precheck-all"  # every training demo: P3 on the unseen-pair demos
BUILD_KIND = "gate"  # what the banks hold: gate memory (keys from latents, values L x N gate sequences), not a bank name


def bootstrap_mean(values: np.ndarray, n_boot: int = 1000, seed: int = 0) -> dict:
    """Mean of per-episode values (E,) with a 95% percentile bootstrap interval over episodes."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"bootstrap_mean needs a non-empty 1-D array, got shape {v.shape}")
    rng = np.random.default_rng(seed)
    boots = v[rng.integers(0, v.size, (n_boot, v.size))].mean(1)  # (n_boot,)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return {"mean": float(v.mean()), "lo": float(lo), "hi": float(hi), "n": int(v.size)}


def _boot_stat(n_items: int, stat, n_boot: int, seed: int) -> tuple[float, float]:
    """95% percentile interval of ``stat(idx)`` over bootstrap resamples idx of range(n_items)."""
    rng = np.random.default_rng(seed)
    vals = np.array([stat(rng.integers(0, n_items, n_items)) for _ in range(n_boot)])  # (n_boot,)
    lo, hi = np.percentile(vals, [2.5, 97.5])
    return float(lo), float(hi)


def routing_with_intervals(policy: EGTSPolicy, episodes: "str | Sequence[Episode]", n_boot: int = 1000, seed: int = 0) -> dict:
    """P1: I(top-1; task), H(task) and I(top-1; progress), in bits, each with a bootstrap interval over episodes."""
    rc = routing_counts(policy, episodes)
    task_c, phase_c = rc["task"], rc["progress"]  # (E, K, N), (E, 5, N)

    def h_task(c: np.ndarray) -> float:
        p = c.sum(1) / c.sum()
        p = p[p > 0]
        return float(-(p * np.log2(p)).sum())

    out = {"tasks": rc["tasks"], "episodes": int(task_c.shape[0]), "steps": int(rc["steps"].sum())}
    for name, fn in (("mi_top1_task_bits", lambda i: mi_bits(task_c[i].sum(0))),
                     ("task_entropy_bits", lambda i: h_task(task_c[i].sum(0))),
                     ("mi_top1_progress_bits", lambda i: mi_bits(phase_c[i].sum(0)))):
        full = fn(np.arange(task_c.shape[0]))
        lo, hi = _boot_stat(task_c.shape[0], fn, n_boot, seed)
        out[name] = {"mean": full, "lo": lo, "hi": hi}
    h = out["task_entropy_bits"]["mean"]
    out["mi_task_fraction"] = out["mi_top1_task_bits"]["mean"] / h if h > 0 else 0.0
    out["mean_top1_prob"] = float((rc["top1_prob"] * rc["steps"]).sum() / rc["steps"].sum())
    return out


def chunk_windows(episodes: "Sequence[Episode]", obs_steps: int, ta: int):
    """Every chunk start t = 0, Ta, 2Ta, ... of every episode, as C flat rows:
    obs (C, To, D_obs) the window the policy sees at t, tok (C, K), act (C, Ta, D_act) the demo's
    next Ta actions, valid (C, Ta) the steps before the episode's end, ep (C,) the episode index."""
    obs_l, tok_l, act_l, valid_l, ep_l = [], [], [], [], []
    for i, e in enumerate(episodes):
        T = len(e)
        starts = np.arange(0, T, ta)
        o_idx, a_idx = window_indices(T, starts, obs_steps, ta)  # (c, To), (c, Ta)
        obs_l.append(np.asarray(e.obs, np.float32)[o_idx])  # (c, To, D_obs)
        act_l.append(np.asarray(e.action, np.float32)[a_idx])  # (c, Ta, D_act)
        valid_l.append(starts[:, None] + np.arange(ta)[None] < T)  # (c, Ta) steps inside the episode
        tok_l.append(np.repeat(np.asarray(e.task_tokens, np.int64)[None], len(starts), 0))  # (c, K)
        ep_l.append(np.full(len(starts), i))
    return (np.concatenate(obs_l), np.concatenate(tok_l), np.concatenate(act_l), np.concatenate(valid_l),
            np.concatenate(ep_l))


@torch.no_grad()
def open_loop_error(policy: EGTSPolicy, episodes: "str | Sequence[Episode]", seed: int = 0, memory: Memory | None = None,
                    bank: str = "", top_n: int = defaults.TOP_N, lam: float = defaults.LAM, delta: float | None = None,
                    align: str = "resample", align_offset: int = 0, action_steps: int = 0, batch: int = 256) -> dict:
    """Per-episode open-loop action error (E,) (P0 with ``memory=None``, an arm of P3 with one).

    At chunk starts t = 0, Ta, 2Ta, ... of each episode (Ta = ``action_steps`` or the model's):
    chunk = DDIM(obs window at t, fused or own gate, noise z_c), error_c = mean over its first Ta
    steps (those before the episode's end) of ||a_hat - a|| in normalised action units.  z_c is
    drawn from ``seed`` in the same order whatever the memory, so two calls with the same
    episodes and seed differ only through the gate.  Returns ``{"per_episode": (E,), "chunks",
    "reliable_fraction", "weight_l1"}``; the last two only with a memory (fused weights' L1
    from the own ones, mean per step).
    """
    eps = load_episodes(episodes)
    ta = action_steps or policy.cfg.action_steps
    obs, tok, act, valid, ep = chunk_windows(eps, policy.cfg.obs_steps, ta)
    gen = torch.Generator().manual_seed(seed)
    err = np.zeros(len(ep))  # (C,)
    reliable, l1 = [], []
    fs = policy.feature_space() if memory is not None else ""
    for s in range(0, len(ep), batch):
        plan = policy.plan(torch.from_numpy(obs[s: s + batch]), torch.from_numpy(tok[s: s + batch]))  # h (b, d)
        fused = None
        if memory is not None:
            res = memory.retrieve(bank, plan.h.numpy(), top_n, fs, delta)
            fused = plan.gate.probs.clone()  # (b, H, N); unreliable retrievals keep the policy's own gate
            for i, r in enumerate(res):
                reliable.append(bool(r.reliable))
                if r.reliable and r.values is not None and len(r.ids):
                    prior = torch.from_numpy(memory_prior(r.values, policy.cfg.horizon, align, align_offset))  # (H, N)
                    fused[i] = fuse(plan.gate.probs[i], prior, lam)
        w = policy.moe.weights_for(plan.gate, fused)  # (b, H, N)
        if fused is not None:
            l1.append((w - policy.moe.weights_for(plan.gate)).abs().sum(-1).mean(-1).numpy())  # (b,)
        a_hat = policy.action_norm.normalize(policy.sample(plan, w, generator=gen))[:, :ta]  # (b, Ta, D_act)
        a = policy.action_norm.normalize(torch.from_numpy(act[s: s + batch]))  # (b, Ta, D_act)
        d = (a_hat - a).norm(dim=-1).numpy()  # (b, Ta)
        m = valid[s: s + batch]
        err[s: s + batch] = (d * m).sum(1) / m.sum(1)
    per_ep = np.array([err[ep == i].mean() for i in range(len(eps))])  # (E,)
    out = {"per_episode": per_ep, "chunks": int(len(ep))}
    if memory is not None:
        out["reliable_fraction"] = float(np.mean(reliable))
        out["weight_l1"] = float(np.concatenate(l1).mean())
    return out


def _cluster_ci(per: np.ndarray, episode: np.ndarray, n_boot: int, seed: int) -> dict:
    """Mean of per-sample values with a bootstrap interval over the episodes they were drawn from."""
    ids = np.unique(episode)
    groups = [per[episode == i] for i in ids]

    def stat(idx):
        return float(np.concatenate([groups[i] for i in idx]).mean())

    lo, hi = _boot_stat(len(groups), stat, n_boot, seed)
    return {"mean": float(per.mean()), "lo": lo, "hi": hi, "n_episodes": len(groups)}


def _memory_arms(policy, episodes, mem, bank, fusion: dict, seed: int, n_boot: int) -> dict:
    off = open_loop_error(policy, episodes, seed)
    on = open_loop_error(policy, episodes, seed, mem, bank, **fusion)
    diff = on["per_episode"] - off["per_episode"]  # (E,) paired per episode
    d = bootstrap_mean(diff, n_boot, seed)
    return {"bank": bank, "without": bootstrap_mean(off["per_episode"], n_boot, seed), "with": bootstrap_mean(on["per_episode"], n_boot, seed),
            "diff": d, "passes": bool(d["hi"] < 0), "reliable_fraction": on["reliable_fraction"],
            "weight_l1": on["weight_l1"], "chunks": on["chunks"]}


def precheck(policy: EGTSPolicy, demos: "str | Sequence[Episode]", unseen_demos: "str | Sequence[Episode] | None" = None,
             build: MemoryBuildConfig | None = None, lam: float = defaults.LAM, delta: float | None = -1.0,
             top_n: int = defaults.TOP_N, align: str = "resample", align_offset: int = 0, holdout: float = 0.2,
             n_sensitivity: int = 256, n_boot: int = 1000, seed: int = 0) -> dict:
    """P0-P3 (module docstring) as one JSON-ready dict.  ``delta`` -1 fuses every retrieval (the
    reliability gate is a runtime choice; the pre-check asks what fusion does when it happens)."""
    from skillmemo.client.factory import open_memory

    t0 = time.perf_counter()
    policy.eval()
    train = load_episodes(demos)
    keep, held = split_episodes(train, holdout)
    unseen = load_episodes(unseen_demos) if unseen_demos is not None else []
    build = build or MemoryBuildConfig(segment_len=policy.cfg.horizon)
    fusion = {"top_n": top_n, "lam": lam, "delta": delta, "align": align, "align_offset": align_offset}
    # the banks are in-process and named by what they hold; ``build.bank`` names none of them
    b_keep = MemoryBuildConfig(**{**build.to_dict(), "bank": BANK_KEEP})
    b_all = MemoryBuildConfig(**{**build.to_dict(), "bank": BANK_ALL})
    banks = {BANK_KEEP: f"the {len(keep)} training demos not held out (P2, P3 held)"}
    if unseen:
        banks[BANK_ALL] = f"all {len(train)} training demos (P3 unseen)"
    rep: dict = {"n_train": len(train), "n_held": len(held), "n_unseen": len(unseen), "seed": seed, "n_boot": n_boot,
                 "build": {"kind": BUILD_KIND, **{k: v for k, v in build.to_dict().items() if k != "bank"}}, "banks": banks, "fusion": fusion}
    rep["P0"] = {"held": bootstrap_mean(open_loop_error(policy, held, seed)["per_episode"], n_boot, seed)}
    rep["P1"] = {"held": routing_with_intervals(policy, held, n_boot, seed)}
    if unseen:
        rep["P1"]["unseen"] = routing_with_intervals(policy, unseen, n_boot, seed)
        rep["P0"]["unseen"] = bootstrap_mean(open_loop_error(policy, unseen, seed)["per_episode"], n_boot, seed)
    with open_memory("local") as mem:
        rk = build_memory(policy, keep, mem, b_keep)
        sens = gate_sensitivity(policy, held, n=n_sensitivity, seed=seed, memory=mem, bank=b_keep.bank, top_n=top_n, lam=lam,
                                delta=delta, per_sample=True, align=align, align_offset=align_offset)
        per = sens.pop("per_sample")
        rep["P2"] = {"bank": b_keep.bank, "bank_segments": rk.n_segments, "weight_l1_swap": sens["weight_l1_swap"],
                     "weight_l1_memory": sens["memory"]["weight_l1_memory"], "d_expert_mean": sens["d_expert_mean"],
                     **{k: _cluster_ci(per[k], per["episode"], n_boot, seed) for k in ("d_noise", "d_swap", "d_memory")}}
        rep["P2"]["swap_over_noise"] = rep["P2"]["d_swap"]["mean"] / max(rep["P2"]["d_noise"]["mean"], 1e-12)
        rep["P2"]["memory_over_noise"] = rep["P2"]["d_memory"]["mean"] / max(rep["P2"]["d_noise"]["mean"], 1e-12)
        rep["P3"] = {"held": _memory_arms(policy, held, mem, b_keep.bank, fusion, seed, n_boot)}
        if unseen:
            ra = build_memory(policy, train, mem, b_all)
            rep["P3"]["bank_segments_all"] = ra.n_segments
            rep["P3"]["unseen"] = _memory_arms(policy, unseen, mem, b_all.bank, fusion, seed, n_boot)
    rep["seconds"] = round(time.perf_counter() - t0, 2)
    return rep
