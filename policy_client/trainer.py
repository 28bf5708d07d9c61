"""Seed-reproducible trainer: DDPM loss + load balancing + router z-loss + PID synergy, EMA.

Loss of one step::

    L = MSE(eps, eps_hat) + lb_weight * L_lb(g) + z_weight * L_z(logits) + pid_weight * L_PID(g, task)
        [+ w_ri(step) * L_route_info(g, tokens)]           TrainConfig.route_info != "off" (routing.py)

With ``ModelConfig.retrieval_cond`` = R > 0 the denoiser is also given, per sample, R retrieved
action chunks from other episodes of the same task (``action_memory.RetrievalSampler``).

all auxiliary terms on the pre-fusion gate ``g`` (B, H, N).  ``w_ri(step)`` is 0 until the
warm-up (``route_info_start`` steps and, if ``route_info_plateau`` > 0, the MSE levelling off),
then ramps to ``route_info_weight``.  The variational term's slot heads are trained with the
policy (same optimiser) but are not part of the policy or its checkpoint.  The same ``TrainConfig.seed`` gives
the same initial weights (via :func:`build_policy`), the same batches and the same diffusion noise,
hence bit-identical weights on CPU with a fixed thread count.

EMA: ``shadow = d * shadow + (1 - d) * weights`` with ``d = min(ema_decay, (1 + s) / (10 + s))``;
the EMA copy is the one used for inference, memory building and checkpoints.

The data-shaped fields of the model (``obs_dim``, ``action_dim``, ``task_vocab``) come from the
demonstrations unless the caller set them (:func:`model_config_for`, used by :func:`train_policy`
and by ``python -m skillmemo.policy_client train``); a set value the data contradicts is an error.
``TrainConfig.num_threads`` applies while training only: the previous torch thread count is
restored when :meth:`Trainer.train` returns or raises.
"""

from __future__ import annotations

import copy
import logging
import math
import sys
import time
from dataclasses import dataclass, field, fields
from typing import Mapping

import numpy as np
import torch
from tqdm.auto import tqdm

from .config import ModelConfig, TrainConfig
from .dataset import EpisodeDataset, load_episodes
from .model import EGTSPolicy
from .moe import expert_load
from .pid import SynergyHeads, expert_pairs, pid_synergy_loss
from .routing import RouteInfoSchedule, SlotHeads, route_info_loss

log = logging.getLogger(__name__)


DATA_FIELDS = ("obs_dim", "action_dim", "task_vocab")
HEARTBEAT_S = 30.0  # seconds between heartbeat lines of a training run without a progress bar


def _fits(name: str, value, data_value) -> bool:
    if name == "task_vocab":  # a larger vocabulary than the data needs leaves room for unseen tokens
        return len(value) == len(data_value) and all(int(c) >= v for c, v in zip(value, data_value))
    return int(value) == int(data_value)


def model_config_for(dataset: EpisodeDataset, model_cfg: "ModelConfig | Mapping | None" = None) -> ModelConfig:
    """The :class:`ModelConfig` to train on ``dataset``, its data-shaped fields filled from the data.

    ``model_cfg`` is either a mapping of the fields the caller set (``None`` = none), or a
    :class:`ModelConfig`, whose ``obs_dim`` / ``action_dim`` / ``task_vocab`` count as unset when they
    still hold the class defaults (the tabletop's 70, 5, (5, 4)) *and* the data does not fit them.
    Unset fields take the data's value: its observation and action sizes, and per task-token slot
    the largest token seen + 1.  A set value the data contradicts (another size, fewer slots, a
    vocabulary too small for a token seen) raises ``ValueError`` naming the field, its value and
    the data's.  A vocabulary larger than the data needs is kept (room for unseen combinations).

    Example::

        ds = EpisodeDataset(episodes, 2, 16)
        cfg = model_config_for(ds, {"n_experts": 3})   # obs/action dims and task vocab from ds
    """
    data = {"obs_dim": dataset.obs_dim, "action_dim": dataset.action_dim, "task_vocab": dataset.task_vocab()}
    defaults = {f.name: f.default for f in fields(ModelConfig) if f.name in DATA_FIELDS}
    if isinstance(model_cfg, ModelConfig):
        base = model_cfg.to_dict()
        # a value other than the default was set; a default the data fits is kept as if set
        explicit = {k for k in DATA_FIELDS if base[k] != defaults[k] or _fits(k, base[k], data[k])}
    elif model_cfg is None or isinstance(model_cfg, Mapping):
        user = dict(model_cfg or {})
        if isinstance(user.get("task_vocab"), list):
            user["task_vocab"] = tuple(user["task_vocab"])
        base = ModelConfig(**user).to_dict()  # validates what the caller set
        explicit = {k for k in DATA_FIELDS if k in user}
    else:
        raise TypeError(f"model_cfg must be a ModelConfig, a mapping of ModelConfig fields or None, not {type(model_cfg).__name__}")
    for k in sorted(explicit):
        if not _fits(k, base[k], data[k]):
            raise ValueError(f"ModelConfig.{k}={base[k]!r} contradicts the demonstrations ({k} {data[k]!r}); "
                             f"leave it unset to take it from the data")
    kw = {**base, **{k: data[k] for k in DATA_FIELDS if k not in explicit}}
    return ModelConfig(**kw)


def build_policy(cfg: ModelConfig, dataset: EpisodeDataset | None = None, seed: int = 0) -> EGTSPolicy:
    """A freshly initialised policy (seeded), with normalisers fitted on ``dataset`` if given."""
    torch.manual_seed(seed)
    policy = EGTSPolicy(cfg)
    if dataset is not None:
        if (dataset.obs_dim, dataset.action_dim) != (cfg.obs_dim, cfg.action_dim):
            raise ValueError(
                f"dataset obs/action dims ({dataset.obs_dim}, {dataset.action_dim}) != "
                f"ModelConfig ({cfg.obs_dim}, {cfg.action_dim})"
            )
        if dataset.n_slots != len(cfg.task_vocab) or any(v > c for v, c in zip(dataset.task_vocab(), cfg.task_vocab)):
            raise ValueError(f"dataset task tokens need vocab {dataset.task_vocab()}, ModelConfig.task_vocab={cfg.task_vocab}")
        if (dataset.obs_steps, dataset.horizon) != (cfg.obs_steps, cfg.horizon):
            raise ValueError(
                f"dataset windows (To={dataset.obs_steps}, H={dataset.horizon}) != model (To={cfg.obs_steps}, H={cfg.horizon})"
            )
        policy.encoder.obs_norm.fit(dataset.obs)
        if policy.cond_encoder is not None:
            policy.cond_encoder.obs_norm.fit(dataset.obs)
        policy.action_norm.fit(dataset.action)
    return policy


class EMA:
    """Exponential moving average of a module's parameters (buffers are copied)."""

    def __init__(self, model: torch.nn.Module, max_decay: float):
        self.max_decay = max_decay
        self.shadow = copy.deepcopy(model).eval()
        for p in self.shadow.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> float:
        d = min(self.max_decay, (1 + step) / (10 + step))
        for ps, p in zip(self.shadow.parameters(), model.parameters()):
            ps.mul_(d).add_(p.detach(), alpha=1 - d)
        for bs, b in zip(self.shadow.buffers(), model.buffers()):
            bs.copy_(b)
        return d


@dataclass
class TrainResult:
    policy: EGTSPolicy  # the EMA weights (or the raw ones when ema_decay == 0), eval mode
    raw: EGTSPolicy  # the optimised weights
    history: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    samples_per_s: float = 0.0


class Trainer:
    def __init__(self, policy: EGTSPolicy, dataset: EpisodeDataset, cfg: TrainConfig):
        self.policy, self.dataset, self.cfg = policy, dataset, cfg
        self.n_tasks = max(dataset.n_tasks, 1)
        self.pairs = expert_pairs(policy.cfg.n_experts)
        self.route_info = cfg.route_info if policy.cfg.n_experts > 1 else "off"
        self.heads = None
        self.syn_heads = None
        self.retrieval = None
        if policy.cfg.retrieval_cond > 0:  # neighbours from other episodes of the same task (action_memory.py)
            from .action_memory import RetrievalSampler

            self.retrieval = RetrievalSampler(policy, dataset, policy.cfg.retrieval_cond, cfg.retrieval_pools, cfg.retrieval_drop,
                                              cfg.retrieval_dims or None, cfg.retrieval_neighbours)
        with torch.random.fork_rng():  # seeded apart: the policy's init and batches stay those of the default run
            torch.manual_seed(cfg.seed + 7_777)
            if self.route_info == "variational":
                self.heads = SlotHeads(policy.cfg.n_experts, policy.cfg.task_vocab)
            if cfg.pid_estimator == "heads" and cfg.pid_weight > 0 and self.pairs:
                self.syn_heads = SynergyHeads(policy.cfg.n_experts, policy.cfg.channels, self.n_tasks, self.pairs)

    def _lr(self, step: int) -> float:
        c = self.cfg
        if step < c.warmup_steps:
            return c.lr * (step + 1) / c.warmup_steps
        frac = (step - c.warmup_steps) / max(1, c.steps - c.warmup_steps)
        return c.lr * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0)))

    def train(self) -> TrainResult:
        """Run ``cfg.steps`` optimiser steps; ``cfg.num_threads`` holds only for this call."""
        previous = torch.get_num_threads()
        if self.cfg.num_threads:
            torch.set_num_threads(self.cfg.num_threads)
        try:
            return self._train()
        finally:
            if torch.get_num_threads() != previous:
                torch.set_num_threads(previous)

    def _train(self) -> TrainResult:
        c, policy, ds = self.cfg, self.policy, self.dataset
        rng = np.random.default_rng(c.seed)
        gen = torch.Generator().manual_seed(c.seed)
        params = list(policy.parameters())
        for extra in (self.heads, self.syn_heads):
            params += list(extra.parameters()) if extra is not None else []
        policy.moe.experts.record_parts = self.syn_heads is not None
        opt = torch.optim.AdamW(params, lr=c.lr, weight_decay=c.weight_decay)
        sched = RouteInfoSchedule(c.route_info_weight, c.route_info_start, c.route_info_plateau, c.route_info_window,
                                  c.route_info_ramp)
        ema = EMA(policy, c.ema_decay) if c.ema_decay > 0 else None
        history: list[dict] = []
        policy.train()
        t0 = time.perf_counter()
        bar = tqdm(range(c.steps), desc="train", disable=not c.progress, dynamic_ncols=True)
        n = len(ds)
        beat = t0  # without a bar, a heartbeat line on stderr every HEARTBEAT_S with an estimate of what is left
        for step in bar:
            if not c.progress and step and time.perf_counter() - beat >= HEARTBEAT_S:
                beat = time.perf_counter()
                spent = beat - t0
                last = f", mse {history[-1]['mse']:.4f}" if history else ""
                print(f"train: step {step}/{c.steps}{last}, {spent:.0f} s so far, about {spent * (c.steps - step) / step:.0f} s left",
                      file=sys.stderr, flush=True)
            for g in opt.param_groups:
                g["lr"] = self._lr(step)
            idx = rng.integers(0, n, size=c.batch_size)
            b = ds.batch(idx)
            obs = torch.from_numpy(b["obs"])
            act = torch.from_numpy(b["action"])
            tok = torch.from_numpy(b["tokens"])
            task = torch.from_numpy(b["task"])
            ret = self.retrieval.batch(idx, rng) if self.retrieval is not None else None  # (B, R, H, D_act + 1)
            mse, plan = policy.loss(obs, act, tok, generator=gen, retrieved=ret)
            aux = policy.moe.aux_losses(plan.gate)
            loss = mse + c.lb_weight * aux["lb"] + c.z_weight * aux["z"]
            pid = mse.new_zeros(())
            if c.pid_weight > 0 and self.pairs:
                pairs = self.pairs
                sel = list(range(len(pairs)))
                if len(pairs) > c.pid_max_pairs:
                    sel = sorted(rng.choice(len(pairs), size=c.pid_max_pairs, replace=False).tolist())
                    pairs = [pairs[i] for i in sel]
                if self.syn_heads is not None:
                    feats = policy.moe.experts.parts.mean(1)  # (B, N, C) gate-weighted expert outputs over the chunk
                    syn = self.syn_heads(feats, task, sel)
                    pid = syn["loss"]
                    loss = loss + c.pid_weight * pid + syn["heads"]  # the heads' CE reaches only the heads
                else:
                    pid = pid_synergy_loss(plan.gate.probs, task, self.n_tasks, pairs)
                    loss = loss + c.pid_weight * pid
            ri_w, ri_info = 0.0, None
            if self.route_info != "off":
                ri_w = sched.update(step, float(mse.detach()))
                if ri_w > 0 or step % c.log_every == 0:
                    ri, ri_info = route_info_loss(self.route_info, plan.gate.probs, tok, policy.cfg.task_vocab, self.heads,
                                                  c.route_info_cap)
                    if ri_w > 0:
                        loss = loss + ri_w * ri
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if c.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(policy.parameters(), c.grad_clip)
            opt.step()
            if ema is not None:
                ema.update(policy, step)
            if step % c.log_every == 0 or step == c.steps - 1:
                with torch.no_grad():
                    load = expert_load(policy.moe.weights_for(plan.gate))
                rec = {
                    "step": step,
                    "loss": float(loss.detach()),
                    "mse": float(mse.detach()),
                    "lb": float(aux["lb"].detach()),
                    "z": float(aux["z"].detach()),
                    "pid": float(pid.detach()),
                    "max_load": float(load.max()),
                    **({"route_info_w": ri_w, "route_info_bits": [round(float(x), 5) for x in ri_info]}
                       if ri_info is not None else {}),
                    "lr": opt.param_groups[0]["lr"],
                }
                history.append(rec)
                bar.set_postfix(mse=f"{rec['mse']:.4f}", lb=f"{rec['lb']:.3f}", pid=f"{rec['pid']:.3f}")
        secs = time.perf_counter() - t0
        policy.moe.experts.record_parts = False
        policy.moe.experts.parts = None
        policy.eval()
        final = ema.shadow if ema is not None else policy
        final.eval()
        # the task -> tokens map the model has now seen (a fine-tune keeps its base model's)
        base = dict(self.policy.trained_tasks or {})
        for task, tok in ds.task_tokens.items():
            if base.get(task, tok) != tok:
                raise ValueError(f"task {task!r}: the training demos give tokens {list(tok)}, the model was trained with {list(base[task])}")
            base[task] = tok
        final.trained_tasks = policy.trained_tasks = base
        return TrainResult(
            policy=final, raw=policy, history=history, seconds=secs, samples_per_s=c.steps * c.batch_size / max(secs, 1e-9)
        )


def train_policy(
    episodes, model_cfg: "ModelConfig | Mapping | None" = None, train_cfg: TrainConfig | None = None, task_names=None
) -> tuple[TrainResult, EpisodeDataset]:
    """Dataset from episodes (or a path), seeded policy, train; the model's data-shaped fields
    come from the episodes unless set (see :func:`model_config_for`).  ``res.policy.cfg`` is the
    configuration trained.

    Example::

        res, ds = train_policy("demos/", {"n_experts": 1}, TrainConfig(steps=500))  # a plain DP
    """
    eps = load_episodes(episodes)
    if isinstance(model_cfg, ModelConfig):
        steps = (model_cfg.obs_steps, model_cfg.horizon)
    else:
        user = ModelConfig(**{k: v for k, v in dict(model_cfg or {}).items() if k not in DATA_FIELDS})
        steps = (user.obs_steps, user.horizon)
    ds = EpisodeDataset(eps, *steps, task_names=task_names)
    cfg = model_config_for(ds, model_cfg)
    train_cfg = train_cfg if train_cfg is not None else TrainConfig()
    policy = build_policy(cfg, ds, seed=train_cfg.seed)
    return Trainer(policy, ds, train_cfg).train(), ds
