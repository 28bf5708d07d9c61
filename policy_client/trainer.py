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
import os
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Mapping

import numpy as np
import torch
from tqdm.auto import tqdm

from .config import ModelConfig, TrainConfig
from .dataset import EpisodeDataset, load_episodes
from .model import EGTSPolicy
from .moe import GateOutput, expert_load
from .pid import SynergyHeads, expert_pairs, pid_synergy_loss
from .placement import DeviceError, process_group, resolve_device
from .routing import RouteInfoSchedule, SlotHeads, route_info_loss
from .train_state import TrainStateError, check_resumable, data_fingerprint, read_state, write_state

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
    """Exponential moving average of a module's parameters (buffers are copied).

    ``power`` 0: ``d = min(max_decay, (1 + s) / (10 + s))``; ``power`` > 0: Diffusion Policy's
    ``EMAModel`` warm-up, ``d = min(max_decay, 1 - (1 + s) ** -power)`` (0.75 with max 0.9999 there).
    """

    def __init__(self, model: torch.nn.Module, max_decay: float, power: float = 0.0):
        self.max_decay, self.power = max_decay, power
        self.shadow = copy.deepcopy(model).eval()
        for p in self.shadow.parameters():
            p.requires_grad_(False)

    def decay(self, step: int) -> float:
        if self.power > 0:
            return max(0.0, min(self.max_decay, 1.0 - (1.0 + step) ** -self.power))
        return min(self.max_decay, (1 + step) / (10 + step))

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> float:
        d = self.decay(step)
        for ps, p in zip(self.shadow.parameters(), model.parameters()):
            ps.mul_(d).add_(p.detach(), alpha=1 - d)
        for bs, b in zip(self.shadow.buffers(), model.buffers()):
            bs.copy_(b)
        return d


@dataclass
class TrainResult:
    policy: EGTSPolicy  # the EMA weights (or the raw ones when ema_decay == 0), eval mode, on the CPU
    raw: EGTSPolicy  # the optimised weights, on the CPU
    history: list[dict] = field(default_factory=list)
    seconds: float = 0.0  # training seconds of this run, earlier invocations of a resumed run included
    cpu_seconds: float = 0.0  # the same in CPU time of this process (all its threads)
    samples_per_s: float = 0.0  # of this call
    step: int = 0  # optimiser steps done (TrainConfig.steps unless stopped early with ``until``)
    resumed_from: int = 0  # the step this call started from (0: a fresh run)
    device: str = "cpu"
    world_size: int = 1


class Trainer:
    """Trains a policy; resumable (``state_path``), on any device, on several torchrun processes.

    ``state_path`` (optional): the training-state file (:mod:`.train_state`).  If it exists the
    run resumes from it (refused in one line when it is corrupt or from another run); it is
    written every ``cfg.checkpoint_every`` steps and when :meth:`train` returns.
    """

    def __init__(self, policy: EGTSPolicy, dataset: EpisodeDataset, cfg: TrainConfig, state_path: str | os.PathLike | None = None):
        self.policy, self.dataset, self.cfg = policy, dataset, cfg
        self.state_path = Path(state_path) if state_path is not None else None
        self._compiled = False
        self._trained = False  # a call ran (only a state_path lets another call go on from it)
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
        if c.lr_schedule == "constant":
            return c.lr
        frac = (step - c.warmup_steps) / max(1, c.steps - c.warmup_steps)
        return c.lr * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0)))

    def train(self, until: int | None = None) -> TrainResult:
        """Run the optimiser steps left up to ``until`` (default ``cfg.steps``); ``cfg.num_threads``
        holds only for this call."""
        previous = torch.get_num_threads()
        if self.cfg.num_threads:
            torch.set_num_threads(self.cfg.num_threads)
        try:
            return self._train(self.cfg.steps if until is None else min(until, self.cfg.steps))
        finally:
            if torch.get_num_threads() != previous:
                torch.set_num_threads(previous)

    # ------------------------------------------------------------------ state
    def _state(self, step, opt, ema, sched, rng, gen, history, seconds, cpu_seconds, world) -> dict:
        def cpu(sd):
            return {k: v.detach().cpu() for k, v in sd.items()}

        return {
            "step": step, "model_config": self.policy.cfg.to_dict(), "train_config": self.cfg.to_dict(),
            "data": data_fingerprint(self.dataset), "world_size": world,
            "model": cpu(self.policy.state_dict()), "ema": cpu(ema.shadow.state_dict()) if ema is not None else None,
            "optimizer": opt.state_dict(),
            "heads": cpu(self.heads.state_dict()) if self.heads is not None else None,
            "syn_heads": cpu(self.syn_heads.state_dict()) if self.syn_heads is not None else None,
            "route_info": {"on_step": sched.on_step, "ema": sched._ema, "hist": list(sched._hist)},
            "rng": {"numpy": rng.bit_generator.state, "torch": gen.get_state(), "torch_global": torch.get_rng_state()},
            "history": history, "seconds": seconds, "cpu_seconds": cpu_seconds,
        }

    def _restore(self, blob, opt, ema, sched, rng, gen) -> None:
        self.policy.load_state_dict(blob["model"])
        if ema is not None:
            if blob.get("ema") is None:
                raise TrainStateError(f"{self.state_path}: holds no EMA weights")
            ema.shadow.load_state_dict(blob["ema"])
        opt.load_state_dict(blob["optimizer"])
        for mod, key in ((self.heads, "heads"), (self.syn_heads, "syn_heads")):
            if mod is not None:
                mod.load_state_dict(blob[key])
        ri = blob.get("route_info") or {}
        sched.on_step, sched._ema, sched._hist = ri.get("on_step"), ri.get("ema"), list(ri.get("hist", []))
        rng.bit_generator.state = blob["rng"]["numpy"]
        gen.set_state(blob["rng"]["torch"])
        torch.set_rng_state(blob["rng"]["torch_global"])

    # ------------------------------------------------------------------ the loop
    def _train(self, stop: int) -> TrainResult:
        c, policy, ds = self.cfg, self.policy, self.dataset
        if self.state_path is None and self._trained:
            raise ValueError("Trainer.train() was called before without a state_path: a second call has nothing to resume from")
        device = resolve_device(c.device)
        group = process_group(device)
        if c.precision == "bf16" and device.type != "cuda":
            raise DeviceError(f"TrainConfig.precision='bf16' needs a CUDA device, not {device} (use fp32 on the CPU)")
        if group.world > 1 and self.route_info == "variational":
            raise ValueError("TrainConfig.route_info='variational' trains on one process only (its slot heads see one shard)")
        shard = group.shard(c.batch_size)  # this rank's rows of the global batch
        rng = np.random.default_rng(c.seed)  # the same global draws on every rank
        gen = torch.Generator().manual_seed(c.seed)  # CPU: the same noise whatever the device
        policy.to(device)
        for extra in (self.heads, self.syn_heads):
            if extra is not None:
                extra.to(device)
        params = list(policy.parameters())
        for extra in (self.heads, self.syn_heads):
            params += list(extra.parameters()) if extra is not None else []
        policy.moe.experts.record_parts = self.syn_heads is not None
        opt = torch.optim.AdamW(params, lr=c.lr, weight_decay=c.weight_decay)
        sched = RouteInfoSchedule(c.route_info_weight, c.route_info_start, c.route_info_plateau, c.route_info_window,
                                  c.route_info_ramp)
        ema = EMA(policy, c.ema_decay, c.ema_power) if c.ema_decay > 0 and group.is_main else None
        history: list[dict] = []
        start, before, before_cpu = 0, 0.0, 0.0
        if self.state_path is not None and self.state_path.exists():
            blob = read_state(self.state_path)
            check_resumable(self.state_path, blob, policy.cfg.to_dict(), c.to_dict(), data_fingerprint(ds))
            self._restore(blob, opt, ema, sched, rng, gen)
            start, history = blob["step"], list(blob.get("history", []))
            if start > stop:
                raise TrainStateError(f"{self.state_path}: already at step {start}, past the {stop} asked for; "
                                      "the weights of an earlier step are not in it")
            before, before_cpu = float(blob.get("seconds", 0.0)), float(blob.get("cpu_seconds", 0.0))
            if group.is_main:
                log.info("resuming %s at step %d of %d (written by %d process(es))", self.state_path, start, c.steps,
                         blob.get("world_size", 1))
        if c.compile and not self._compiled:  # in place: parameter names (state dicts, checkpoints) stay the eager ones
            for m in (policy.encoder, policy.denoiser):
                m.compile()
            self._compiled = True  # once per Trainer: a later train() call (a resume, the next milestone) reuses it
        autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=c.precision == "bf16")
        world = float(group.world)  # gate terms whose gradient reaches only this rank's rows are scaled by it
        policy.train()
        t0, c0 = time.perf_counter(), time.process_time()
        bar = tqdm(range(start, stop), desc="train", disable=not (c.progress and group.is_main), dynamic_ncols=True,
                   initial=start, total=c.steps)
        n = len(ds)
        beat = t0  # without a bar, a heartbeat line on stderr every HEARTBEAT_S with an estimate of what is left

        def save(step_done: int) -> None:
            if self.state_path is not None and group.is_main:
                write_state(self.state_path, self._state(step_done, opt, ema, sched, rng, gen, history,
                                                         before + time.perf_counter() - t0,
                                                         before_cpu + time.process_time() - c0, group.world))

        for step in bar:
            if not (c.progress and group.is_main) and group.is_main and step > start and time.perf_counter() - beat >= HEARTBEAT_S:
                beat = time.perf_counter()
                spent = beat - t0
                last = f", mse {history[-1]['mse']:.4f}" if history else ""
                print(f"train: step {step}/{c.steps}{last}, {spent:.0f} s so far, about {spent * (stop - step) / (step - start):.0f} s left",
                      file=sys.stderr, flush=True)
            for g in opt.param_groups:
                g["lr"] = self._lr(step)
            idx = rng.integers(0, n, size=c.batch_size)  # (B,) the global batch
            ret = self.retrieval.batch(idx, rng) if self.retrieval is not None else None  # (B, R, H, D_act + 1)
            eps, k = policy.draw_noise(c.batch_size, gen)  # (B, H, D_act), (B,)
            b = ds.batch(idx[shard])
            obs = torch.from_numpy(b["obs"]).to(device)
            act = torch.from_numpy(b["action"]).to(device)
            tok = torch.from_numpy(b["tokens"]).to(device)
            task = torch.from_numpy(b["task"]).to(device)
            with autocast:
                mse, plan = policy.loss(obs, act, tok, retrieved=ret[shard].to(device) if ret is not None else None,
                                        noise=(eps[shard], k[shard]))
                gate = GateOutput(logits=group.gather(plan.gate.logits), probs=group.gather(plan.gate.probs))  # (B, H, N) global
                task_all = group.gather(task)  # (B,)
                aux = policy.moe.aux_losses(gate)
                # the gate terms, on the global gate; their gradient reaches only this rank's rows,
                # so they enter this rank's loss times the world size (gradients are then averaged)
                terms = c.lb_weight * aux["lb"] + c.z_weight * aux["z"]
                heads_ce = None
                pid = mse.new_zeros(())
                if c.pid_weight > 0 and self.pairs:
                    pairs = self.pairs
                    sel = list(range(len(pairs)))
                    if len(pairs) > c.pid_max_pairs:
                        sel = sorted(rng.choice(len(pairs), size=c.pid_max_pairs, replace=False).tolist())
                        pairs = [pairs[i] for i in sel]
                    if self.syn_heads is not None:
                        feats = group.gather(policy.moe.experts.parts.mean(1))  # (B, N, C) gate-weighted expert outputs over the chunk
                        syn = self.syn_heads(feats, task_all, sel)
                        pid = syn["loss"]
                        heads_ce = syn["heads"]  # reaches only the heads, through every rank's rows: not scaled
                    else:
                        pid = pid_synergy_loss(gate.probs, task_all, self.n_tasks, pairs)
                    terms = terms + c.pid_weight * pid
                ri_w, ri_info = 0.0, None
                if self.route_info != "off":
                    ri_w = sched.update(step, group.mean(float(mse.detach())))
                    if ri_w > 0 or step % c.log_every == 0:
                        ri, ri_info = route_info_loss(self.route_info, gate.probs, group.gather(tok), policy.cfg.task_vocab,
                                                      self.heads, c.route_info_cap)
                        if ri_w > 0:
                            terms = terms + ri_w * ri
                loss = mse + world * terms
                if heads_ce is not None:
                    loss = loss + heads_ce
            opt.zero_grad(set_to_none=True)
            loss.backward()
            group.average_gradients(params)
            if c.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(policy.parameters(), c.grad_clip)
            opt.step()
            if ema is not None:
                ema.update(policy, step)
            if step % c.log_every == 0 or step == c.steps - 1:
                with torch.no_grad():
                    load = expert_load(policy.moe.weights_for(plan.gate))
                mse_all = group.mean(float(mse.detach()))
                rec = {
                    "step": step,
                    "loss": mse_all + float(terms.detach()) + (float(heads_ce.detach()) if heads_ce is not None else 0.0),
                    "mse": mse_all,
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
            if c.checkpoint_every and (step + 1) % c.checkpoint_every == 0 and step + 1 < stop:
                save(step + 1)
        bar.close()
        secs, cpu = time.perf_counter() - t0, time.process_time() - c0
        self._trained = True
        if stop > start or (self.state_path is not None and not self.state_path.exists()):
            save(stop)
        group.barrier()
        policy.moe.experts.record_parts = False
        policy.moe.experts.parts = None
        policy.eval()
        policy.to("cpu")
        final = ema.shadow if ema is not None else policy
        final.to("cpu").eval()
        # the task -> tokens map the model has now seen (a fine-tune keeps its base model's)
        base = dict(self.policy.trained_tasks or {})
        for task_name, toks in ds.task_tokens.items():
            if base.get(task_name, toks) != toks:
                raise ValueError(f"task {task_name!r}: the training demos give tokens {list(toks)}, the model was trained with {list(base[task_name])}")
            base[task_name] = toks
        final.trained_tasks = policy.trained_tasks = base
        return TrainResult(
            policy=final, raw=policy, history=history, seconds=before + secs, cpu_seconds=before_cpu + cpu,
            samples_per_s=(stop - start) * c.batch_size / max(secs, 1e-9), step=stop, resumed_from=start,
            device=str(device), world_size=group.world,
        )


def train_policy(
    episodes, model_cfg: "ModelConfig | Mapping | None" = None, train_cfg: TrainConfig | None = None, task_names=None,
    state_path: str | os.PathLike | None = None, until: int | None = None,
) -> tuple[TrainResult, EpisodeDataset]:
    """Dataset from episodes (or a path), seeded policy, train; the model's data-shaped fields
    come from the episodes unless set (see :func:`model_config_for`).  ``res.policy.cfg`` is the
    configuration trained.  ``state_path``: resume from / keep the training state there
    (:class:`Trainer`); ``until``: stop after that many steps (the state says where).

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
    return Trainer(policy, ds, train_cfg, state_path).train(until), ds
