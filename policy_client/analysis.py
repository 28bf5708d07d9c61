"""Does the gate matter?  Mechanism diagnostics of an EGTS checkpoint (no memory service needed).

Memory changes behaviour only through the MoE combine weights, so two measurements bound what
it can do:

``routing_information(policy, episodes)``
    How task-specific the routing is: the mutual information I(top-1 expert; task) in bits over
    every step of the episodes, beside H(task), plus the mean top-1 gate probability and each
    task's mean gate.  For contrast, I(top-1 expert; episode progress) with the progress t/T in
    five equal bins (H = log2 5 = 2.32 bits): routing by phase rather than by task.  Near-zero information means the experts are not task skills, so a
    retrieved skill's gates carry little the policy does not already do.

``gate_sensitivity(policy, episodes, n)``
    How far the sampled action chunk moves when *only* the combine weights change, against how
    far it moves when only the sampling noise changes.  With the chunk's initial noise z fixed
    (DDIM is deterministic after it)::

        d_noise    = D(a(w_own, z'), a(w_own, z))    another noise draw: the policy's own spread
        d_swap     = D(a(w_other, z), a(w_own, z))   the weights of a chunk of another task
        d_expert_e = D(a(onehot_e, z), a(w_own, z))  all weight on expert e
        d_memory   = D(a(w_fused, z), a(w_own, z))   the fused gate of a real retrieval (optional)

    where D is the mean over the chunk's H steps of the L2 distance between the two actions in
    the trainer's normalised action units (so every action dimension counts alike).  If
    ``d_swap`` is small against ``d_noise``, the fused gate ``g' = lambda*g + (1-lambda)*v``
    cannot move the action much whatever the memory returns.  ``d_memory`` needs a memory and a
    bank built from *other* episodes than the sampled ones (or retrieval finds the sample itself).

``split_episodes(episodes, holdout)`` splits demos per task into a bank part and a held-out part.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from skillmemo.protocol import defaults
from skillmemo.protocol.episodes import Episode
from skillmemo.protocol.interface import Memory

from .dataset import load_episodes, window_indices
from .fusion import fuse, memory_prior
from .memory import trajectory_features
from .model import EGTSPolicy


def split_episodes(episodes: "str | Sequence[Episode]", holdout: float = 0.2) -> tuple[list[Episode], list[Episode]]:
    """Per task, the first (1 - holdout) of the episodes and the rest (at least one each)."""
    by_task: dict[str, list[Episode]] = {}
    for e in load_episodes(episodes):
        by_task.setdefault(e.task, []).append(e)
    keep, held = [], []
    for eps in by_task.values():
        k = min(len(eps) - 1, max(1, round(len(eps) * holdout)))
        if k < 1:
            raise ValueError(f"task {eps[0].task!r} has {len(eps)} episode(s): nothing to hold out")
        keep += eps[:-k]
        held += eps[-k:]
    return keep, held


def _entropy_bits(p: np.ndarray) -> float:
    p = p[p > 0]
    return float(-(p * np.log2(p)).sum())


def mi_bits(counts: np.ndarray) -> float:
    """Plug-in mutual information in bits of a contingency table of counts (X, Y), clipped at 0."""
    joint = counts / counts.sum()
    return max(_entropy_bits(joint.sum(1)) + _entropy_bits(joint.sum(0)) - _entropy_bits(joint.ravel()), 0.0)


def routing_counts(policy: EGTSPolicy, episodes: "str | Sequence[Episode]", tasks: Sequence[str] | None = None) -> dict:
    """Per-episode top-1 tables, for :func:`routing_information` and for bootstrapping it over episodes:
    ``task`` (E, K, N) top-1 counts by the episode's task, ``progress`` (E, 5, N) by progress bin,
    ``gate_sum`` (E, N) and ``top1_prob`` (E,) the summed gate and mean top-1 probability, ``steps`` (E,)."""
    eps = load_episodes(episodes)
    tasks = sorted({e.task for e in eps}) if tasks is None else list(tasks)
    n = policy.cfg.n_experts
    E = len(eps)
    task_c, phase_c = np.zeros((E, len(tasks), n)), np.zeros((E, 5, n))  # (E, K, N), (E, 5, N)
    gate_sum, top1_p, steps = np.zeros((E, n)), np.zeros(E), np.zeros(E)
    for i, e in enumerate(eps):
        _, g = trajectory_features(policy, e.obs, e.task_tokens)  # (T, N), chunk position 0
        np.add.at(task_c[i, tasks.index(e.task)], g.argmax(1), 1)
        np.add.at(phase_c[i], (np.minimum(np.arange(len(g)) * 5 // len(g), 4), g.argmax(1)), 1)
        gate_sum[i], top1_p[i], steps[i] = g.sum(0), g.max(1).mean(), len(g)
    return {"tasks": tasks, "task": task_c, "progress": phase_c, "gate_sum": gate_sum, "top1_prob": top1_p, "steps": steps}


def routing_information(policy: EGTSPolicy, episodes: "str | Sequence[Episode]") -> dict:
    """I(top-1 expert; task), H(task), mean top-1 probability and mean gate per task."""
    rc = routing_counts(policy, episodes)
    tasks, n = rc["tasks"], policy.cfg.n_experts
    counts = rc["task"].sum(0)  # (K, N) top-1 counts
    gate_sum = np.zeros((len(tasks), n))
    for i in range(len(rc["steps"])):
        gate_sum[rc["task"][i].sum(1).argmax()] += rc["gate_sum"][i]
    joint = counts / counts.sum()
    mi = mi_bits(counts)
    mi_phase = mi_bits(rc["progress"].sum(0))
    top1 = float((rc["top1_prob"] * rc["steps"]).sum() / rc["steps"].sum())
    return {"n_experts": n, "tasks": tasks, "steps": int(counts.sum()), "mi_top1_task_bits": max(mi, 0.0),
            "mi_top1_progress_bits": max(mi_phase, 0.0),
            "task_entropy_bits": _entropy_bits(joint.sum(1)), "expert_entropy_bits": _entropy_bits(joint.sum(0)),
            "mean_top1_prob": top1,
            "mean_gate_per_task": {t: (gate_sum[i] / counts[i].sum()).round(4).tolist() for i, t in enumerate(tasks)}}


@torch.no_grad()
def gate_sensitivity(policy: EGTSPolicy, episodes: "str | Sequence[Episode]", n: int = 256, seed: int = 0,
                     memory: Memory | None = None, bank: str = "", top_n: int = defaults.TOP_N, lam: float = defaults.LAM,
                     delta: float | None = None, per_sample: bool = False, align: str = "resample",
                     align_offset: int = 0) -> dict:
    """Action-chunk distances under changed combine weights vs another noise draw (see module doc).

    ``per_sample=True`` adds ``"per_sample"``: each sample's distances (n,) under the keys
    ``d_noise``, ``d_swap`` (and ``d_memory``) and ``episode`` (n,), the index of the episode it
    was drawn from (for a bootstrap over episodes)."""
    eps = load_episodes(episodes)
    rng = np.random.default_rng(seed)
    cfg = policy.cfg
    tasks = sorted({e.task for e in eps})
    pick = rng.integers(0, len(eps), n)
    obs, tok, lab = [], [], []
    for i in pick:
        e = eps[i]
        t = int(rng.integers(0, len(e)))
        o_idx, _ = window_indices(len(e), np.array([t]), cfg.obs_steps, cfg.horizon)  # (1, To)
        obs.append(np.asarray(e.obs, np.float32)[o_idx[0]])  # (To, D_obs)
        tok.append(np.asarray(e.task_tokens, np.int64))
        lab.append(tasks.index(e.task))
    lab_a = np.array(lab)
    plan = policy.plan(torch.from_numpy(np.stack(obs)), torch.from_numpy(np.stack(tok)))  # h (n, d)
    w_own = policy.moe.weights_for(plan.gate)  # (n, H, N)
    # the weights of a chunk from another task (the same task only when there is just one)
    other = np.empty(n, np.int64)
    for i in range(n):
        cand = np.flatnonzero(lab_a != lab_a[i]) if len(tasks) > 1 else np.flatnonzero(np.arange(n) != i)
        other[i] = rng.choice(cand)

    def run(weights: torch.Tensor, noise_seed: int) -> torch.Tensor:
        a = policy.sample(plan, weights, generator=torch.Generator().manual_seed(noise_seed))  # (n, H, D_act)
        return policy.action_norm.normalize(a)

    per: dict[str, np.ndarray] = {"episode": pick.astype(np.int64)}

    def dist(a: torch.Tensor, b: torch.Tensor, name: str = "") -> float:
        d = (a - b).norm(dim=-1).mean(-1)  # (n,) mean over chunk steps
        if name:
            per[name] = d.numpy().astype(np.float64)
        return float(d.mean())  # mean over samples and chunk steps

    base = run(w_own, seed)
    out = {"samples": n, "tasks": tasks, "d_noise": dist(run(w_own, seed + 1), base, "d_noise"),
           "d_swap": dist(run(w_own[torch.from_numpy(other)], seed), base, "d_swap")}
    d_e = []
    for e in range(cfg.n_experts):
        one = torch.zeros_like(w_own)
        one[..., e] = 1.0
        d_e.append(dist(run(one, seed), base))
    out["d_expert"] = d_e
    out["d_expert_mean"] = float(np.mean(d_e))
    # how far the weights themselves differ under the swap (L1 over experts, mean over steps)
    out["weight_l1_swap"] = float((w_own[torch.from_numpy(other)] - w_own).abs().sum(-1).mean())
    if memory is not None:
        res = memory.retrieve(bank, plan.h.numpy(), top_n, policy.feature_space(), delta)
        fused = plan.gate.probs.clone()  # (n, H, N); unreliable retrievals leave the policy's own gate
        for i, r in enumerate(res):
            if r.reliable and r.values is not None and len(r.ids):
                prior = torch.from_numpy(memory_prior(r.values, cfg.horizon, align, align_offset))  # (H, N)
                fused[i] = fuse(plan.gate.probs[i], prior, lam)
        w_mem = policy.moe.weights_for(plan.gate, fused)  # (n, H, N)
        out["memory"] = {"lam": lam, "delta": delta, "top_n": top_n, "reliable_fraction": float(np.mean([r.reliable for r in res])),
                         "mean_similarity": float(np.mean([r.mean_similarity for r in res])),
                         "d_memory": dist(run(w_mem, seed), base, "d_memory"),
                         "weight_l1_memory": float((w_mem - w_own).abs().sum(-1).mean())}
    if per_sample:
        out["per_sample"] = per
    return out
