"""The end-to-end study: SkillMemo against Diffusion Policy on the pybullet UR5e suite.

    skillmemo-study --out runs/quick                     # the default preset: a working policy in about 10 minutes
    skillmemo-study --preset smoke --out /tmp/smoke      # a few minutes; the tests run it
    skillmemo-study --preset paper --out runs/paper      # hours on 2 cores; resumable

One command does everything, as a user would:

1. collect expert demonstrations of each split's training tasks (train seed range);
2. train, per split and training seed, with the same data, budget and seeds:
   * ``dp``    Diffusion Policy baseline (N = 1: a dense FFN where the MoE sits, no gate losses);
   * ``egts``  DP + EGTS (N experts, top-k, load balancing, z-loss, PID synergy loss);
3. start a real ``skillmemo-memd`` and build one bank per EGTS checkpoint from its training
   demos (keys = segment means of h_t, values = gates; the bank is tied to the encoder);
4. choose lambda and delta on the *validation* seeds (sweep, recorded as an ablation), then run the
   offline pre-checks P0-P3 of each EGTS checkpoint (``policy_client.diagnostics``: open-loop error,
   routing information, the gate as a lever, memory's offline benefit on unseen-pair demos), all
   before any test rollout;
5. evaluate on the held-out *test* seeds: ``dp``, ``egts`` (memory off) and ``skillmemo``
   (the same EGTS checkpoint, memory served by memd over Zenoh, queried every chunk);
6. ablate the number of experts (with chunk inference time);
7. a lifelong fleet run: several robot processes share one small bank, insert their
   successful episodes, report outcomes; bank size, prunes, reliability and latency over time;
8. write ``report.md``, ``summary.json`` and plots.

Every step writes its result file and is skipped when that file exists, so an interrupted run
resumes where it stopped.  Checkpoints, demos and the memd data stay in ``--out``; the small
result files (JSON, PNG, RRD) are what goes under ``results/``.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from skillmemo.protocol import defaults
from skillmemo.protocol.config import Config, config_error, opt
from skillmemo.sim_bridge.evaluate import EvalReport

from .layout import (
    METHODS,
    ChunkLatency,
    FleetEpisode,
    FleetRun,
    FusionChoice,
    ResultLayout,
    RunRecord,
    WorkLayout,
    bank_name,
    done,
    write_json,
)

log = logging.getLogger("skillmemo.experiment")
POLICY_FACTORY = "skillmemo.policy_client.runtime:load_policy"
PRECHECK_SEED_OFFSET = 500_000  # unseen-pair demos for the pre-checks: train range, far past any training demo


@dataclass
class ExperimentConfig(Config):
    """One study; every field is a ``skillmemo-study`` flag (on top of the preset's values)."""

    preset: str = opt("smoke", "the preset these values started from", choices=("quick", "smoke", "paper"), cli=False)
    splits: tuple = opt(("comp1",), "task splits to run (sim_bridge.tasks.SPLITS)", of="name", min_len=1)
    seeds: tuple = opt((0,), "training seeds", of="int", min=0, min_len=1)
    demos_per_task: int = opt(6, "expert demonstrations per training task", min=1)
    detour: float = opt(0.0, "fraction of the training demos with one recovery detour early on (sim_bridge.collect: a "
                        "dive or drift off the object that the expert recovers from; training skips the windows that "
                        "overlap it); 0 = plain expert demos", min=0.0, max=1.0)
    train_steps: int = opt(120, "optimiser steps per model", min=1)
    batch_size: int = opt(32, "training batch size", min=1)
    n_experts: int = opt(5, "experts of the EGTS model", min=1)
    model: dict = opt({}, "ModelConfig overrides shared by every method (JSON object)")
    train: dict = opt({}, "TrainConfig overrides shared by every method, the recipe (JSON object; e.g. "
                      '{"lr_schedule": "constant", "ema_decay": 0.9999, "ema_power": 0.75})')
    checkpoint_every: int = opt(500, "steps between a model's resumable training-state files: a run stopped mid-training "
                                "resumes from the last one", min=1)
    eval_episodes: int = opt(3, "test episodes per task per training seed", min=1)
    val_episodes: int = opt(2, "validation episodes per task for the lambda/delta choice", min=1)
    sweep_lam: tuple = opt((defaults.LAM,), "lambda values swept on validation seeds", of="float", min=0.0, max=1.0, min_len=1)
    sweep_delta: tuple = opt((0.0,), "delta values swept on validation seeds", of="float", min=-1.0, max=1.0, min_len=1)
    top_n: int = opt(defaults.TOP_N, "entries retrieved per chunk", min=1)
    deadline_s: float = opt(defaults.DEADLINE_S, "per-chunk retrieval deadline, s", gt=0.0)
    expert_counts: tuple = opt((), "N values of the expert-count ablation (none: no ablation)", of="int", min=1)
    ablation_split: str = opt("comp1", "split of the expert-count ablation", kind="name")
    fleet_robots: int = opt(2, "robot processes in the lifelong fleet run", min=1)
    fleet_episodes: int = opt(3, "episodes per robot in the fleet run", min=1)
    fleet_capacity: int = opt(40, "bank capacity in the fleet run (small, so pruning happens)", min=1)
    fleet_split: str = opt("comp1", "split whose eval tasks the fleet robots run", kind="name")
    workers: int = opt(2, "parallel processes for collection, training and evaluation", min=1)
    precheck_unseen_demos: int = opt(3, "expert demos per unseen pair for the offline pre-checks P0-P3 (train seed range, "
                                        "past the training demos; never test seeds); 0 = pre-checks on seen tasks only", min=0)

    def __post_init__(self):
        super().__post_init__()
        from skillmemo.sim_bridge.tasks import SPLITS  # imported here: the config module stays light

        from skillmemo.policy_client.config import TrainConfig

        own = sorted(set(self.train) & {"seed", "steps", "batch_size", "progress", "num_threads", "checkpoint_every"})
        if own:
            raise config_error(self, "train", f"sets {own[0]!r}, which the study sets itself (use its own flag, e.g. "
                               "--train-steps, --batch-size, --seeds, --checkpoint-every)")
        try:
            TrainConfig(**self.train)
        except (TypeError, ValueError) as e:
            raise config_error(self, "train", f"is not a TrainConfig: {e}") from None
        for name in ("splits", "ablation_split", "fleet_split"):
            v = getattr(self, name)
            if any(s not in SPLITS for s in (v if isinstance(v, tuple) else (v,))):
                raise config_error(self, name, f"names a split that is not one of {sorted(SPLITS)}")


SMALL_MODEL = dict(latent_dim=64, encoder_hidden=64, channels=32, n_blocks=2, expert_hidden=64, router_hidden=32,
                   task_embed_dim=16, diffusion_steps=50, ddim_steps=8)

# The recipe the learning curve chose on validation seeds (EXPERIMENTS.md, issue 28): Diffusion
# Policy's warm-up and EMA schedule, a constant lr after the warm-up, compiled on the CPU.
RECIPE = dict(lr=1e-3, warmup_steps=500, lr_schedule="constant", ema_decay=0.9999, ema_power=0.75, compile=True)
# The quick preset's model: the default architecture at half its widths (about 2x fewer CPU-seconds a step)
COMPACT_MODEL = dict(latent_dim=128, encoder_hidden=128, channels=64, expert_hidden=128, router_hidden=64)

PRESETS: dict[str, ExperimentConfig] = {
    # the default of `skillmemo-study`: a policy that works, with memory on and off, in about 10 minutes on 2 cores
    "quick": ExperimentConfig(
        preset="quick", splits=("comp1",), seeds=(0,), demos_per_task=300, detour=0.5, train_steps=7000, batch_size=64,
        model=COMPACT_MODEL, train=RECIPE, checkpoint_every=1000, eval_episodes=20, val_episodes=5,
    ),  # the rest (one lambda and delta, the two-robot fleet, 3 pre-check demos per unseen pair) as smoke
    # the plumbing check the tests and CI run: minutes, and no result
    "smoke": ExperimentConfig(preset="smoke", model=SMALL_MODEL),
    "paper": ExperimentConfig(
        # half the demos with a recovery detour: +13.1 [+7.7, +19.4] for dp on comp1's validation seeds (EXPERIMENTS.md)
        preset="paper", splits=("comp1", "comp2", "single"), seeds=(0, 1, 2), demos_per_task=300, detour=0.5, train_steps=12000,
        batch_size=64, train=RECIPE, checkpoint_every=1000, eval_episodes=40, val_episodes=20, sweep_lam=(0.25, 0.5, 0.75), sweep_delta=(0.0, 0.5, 0.8, 0.9),
        # the expert-count ablation shrunk to one extra N on the converged recipe: at 12k steps its N = 2, 3 and 8
        # models would take about 1.75 h of the 2 cores (the 3,000-step run had 1, 2, 3, 5 and 8)
        expert_counts=(1, 3, 5), ablation_split="comp2", fleet_robots=2, fleet_episodes=60, fleet_capacity=150,
        fleet_split="comp2", deadline_s=0.02, precheck_unseen_demos=20,
    ),
}


# ---------------------------------------------------------------------------- small helpers
def _model_cfg(cfg: ExperimentConfig, n_experts: int):
    from skillmemo.policy_client.config import ModelConfig

    base = dict(cfg.model)
    if "top_k" in base:  # a shared top_k override, capped for the smaller models (DP: N=1, top-1)
        base["top_k"] = min(int(base["top_k"]), n_experts)
    return ModelConfig(n_experts=n_experts, **base)  # top_k default: min(2, N)


def _train_cfg(cfg: ExperimentConfig, seed: int, gated: bool):
    from skillmemo.policy_client.config import TrainConfig

    tc = TrainConfig(**{**cfg.train, "seed": seed, "steps": cfg.train_steps, "batch_size": cfg.batch_size, "progress": False,
                        "num_threads": 1, "checkpoint_every": cfg.checkpoint_every})
    if not gated:  # the DP baseline: no gate, so no gate losses; everything else identical
        tc = tc.without_gate_losses()
    return tc


# ---------------------------------------------------------------------------- jobs (spawned)
def _train_job(job: dict) -> dict:
    """Train one model in its own process (one thread) and save its checkpoint."""
    import torch

    from skillmemo.policy_client.checkpoint import save_checkpoint
    from skillmemo.policy_client.config import ModelConfig, TrainConfig
    from skillmemo.policy_client.trainer import train_policy

    torch.set_num_threads(1)
    mc = ModelConfig.from_dict(job["model"])
    tc = TrainConfig.from_dict(job["train"])
    t0 = time.perf_counter()
    state = Path(job["ckpt"]).with_suffix(".state.pt")  # resumed from when a run stopped mid-training
    res, ds = train_policy(job["demos"], mc, tc, state_path=state)
    fs = save_checkpoint(job["ckpt"], res.policy, tc, task_names=getattr(ds, "task_names", None),
                         extra={"method": job["method"], "split": job["split"]})
    hist = getattr(res, "history", None)
    out = {"ckpt": job["ckpt"], "feature_space": fs, "seconds": time.perf_counter() - t0, "method": job["method"],
           "split": job["split"], "seed": tc.seed, "n_experts": mc.n_experts, "history": hist,
           "train_seconds": res.seconds, "train_cpu_s": res.cpu_seconds, "resumed_from": res.resumed_from}
    write_json(Path(job["result"]), out)
    return out


# ---------------------------------------------------------------------------- the runner
class Experiment:
    """The study's runner: ``work`` (demos, checkpoints, memd) and ``results`` (what is committed)."""

    def __init__(self, cfg: ExperimentConfig, out: str | Path, results: str | Path | None = None):
        self.cfg = cfg
        self.work = WorkLayout(Path(out))
        self.results = ResultLayout(Path(results) if results else Path(out) / "results")
        self.work.root.mkdir(parents=True, exist_ok=True)
        self.results.root.mkdir(parents=True, exist_ok=True)
        self.memd = None
        self._eval_workers = None  # evaluation processes kept for the whole run (start-up paid once)
        self.t0 = time.perf_counter()
        self.started = time.strftime("%Y-%m-%dT%H:%M:%S")
        self.timings: dict[str, float] = {}

    def _ckpt(self, split: str, method: str, seed: int, n: int | None = None) -> Path:
        """The checkpoint a method runs: ``dp`` for dp, ``egts`` (N experts) for egts and skillmemo."""
        return self.work.ckpt(split, "dp" if method == "dp" else "egts", seed, n)

    # ------------------------------------------------------------------ stages
    def collect(self) -> None:
        from skillmemo.sim_bridge.collect import collect_demos
        from skillmemo.sim_bridge.tasks import get_split

        splits = sorted(set(self.cfg.splits) | {self.cfg.ablation_split if self.cfg.expert_counts else self.cfg.splits[0], self.cfg.fleet_split})
        for split in splits:
            marker = self.work.demos(split) / "collect.json"
            # always asked: collect_demos keeps the files of this very request (demos per task, detour ...) and refuses
            # another request's by name, so a run resumed with other demo settings stops here instead of training on stale demos
            stats = collect_demos(list(get_split(split).train), self.cfg.demos_per_task, self.work.demos(split),
                                  progress=True, workers=self.cfg.workers, detour=self.cfg.detour)
            if done(marker) and len(stats.reused) == len(stats.kept):  # nothing recorded now: the marker stands
                continue
            summary = {"kept": stats.kept, "attempts": stats.attempts, "steps": stats.steps, "wall_time": stats.wall_time}
            write_json(marker, summary)
            write_json(self.results.demos(split), summary)

    def _train_jobs(self, splits, ablation: bool) -> list[dict]:
        jobs = []
        cfg = self.cfg

        def add(split, method, seed, n):
            gated = method != "dp"
            ck = self.work.ckpt(split, method, seed, None if n in (None, cfg.n_experts) or not gated else n)
            result = self.results.train(split, ck)
            if done(result) and ck.exists():
                return
            ck.parent.mkdir(parents=True, exist_ok=True)
            jobs.append({
                "split": split, "method": method, "demos": str(self.work.demos(split)), "ckpt": str(ck), "result": str(result),
                "model": _model_cfg(cfg, 1 if not gated else (n or cfg.n_experts)).to_dict(),
                "train": _train_cfg(cfg, seed, gated).to_dict(),
            })

        for split in splits:
            for seed in cfg.seeds:
                add(split, "dp", seed, None)
                add(split, "egts", seed, None)
        if ablation:
            for n in self._extra_expert_counts():
                for seed in cfg.seeds:
                    add(cfg.ablation_split, "egts", seed, n)
            for seed in cfg.seeds:  # N=1 is the DP checkpoint, N=n_experts the main EGTS one
                for method in ("dp", "egts"):
                    add(cfg.ablation_split, method, seed, None)
        seen, uniq = set(), []
        for j in jobs:
            if j["ckpt"] not in seen:
                seen.add(j["ckpt"])
                uniq.append(j)
        return uniq

    def _extra_expert_counts(self) -> list[int]:
        """Expert counts of the ablation that need their own checkpoints."""
        return [n for n in self.cfg.expert_counts if n not in (1, self.cfg.n_experts)]

    def train(self, splits, ablation: bool = False) -> None:
        from tqdm import tqdm

        jobs = self._train_jobs(splits, ablation)
        if not jobs:
            return
        # in the run's kept worker processes (the evaluations use the same ones): torch is
        # imported once per worker for the whole run; one job, or workers=1, trains here
        w = self.eval_workers() if len(jobs) > 1 else 1
        done_jobs = w.pool.imap_unordered(_train_job, jobs) if w != 1 else map(_train_job, jobs)
        for r in tqdm(done_jobs, total=len(jobs), desc="train", unit="model"):
            log.info("trained %s %s seed %s N=%s in %.0fs", r["split"], r["method"], r["seed"], r["n_experts"], r["seconds"])

    def start_memd(self):
        from skillmemo.memory_server.process import MemdProcess

        if self.memd is None:
            self.memd = MemdProcess(self.work.memd_dir, log_path=self.work.memd_log).start()
            log.info("skillmemo-memd up on %s", self.memd.endpoint)
        return self.memd

    def build_banks(self, splits, ablation: bool = False) -> None:
        from skillmemo.policy_client.checkpoint import load_checkpoint
        from skillmemo.policy_client.config import MemoryBuildConfig
        from skillmemo.policy_client.memory import build_memory
        from skillmemo.sim_bridge.tasks import get_split

        memd = self.start_memd()
        mem = memd.client(timeout=30)
        todo = [(s, seed, None) for s in splits for seed in self.cfg.seeds]
        if ablation:
            todo += [(self.cfg.ablation_split, seed, None) for seed in self.cfg.seeds]
            todo += [(self.cfg.ablation_split, seed, n) for n in self._extra_expert_counts() for seed in self.cfg.seeds]
        for split, seed, n in todo:
            bank = bank_name(split, seed, n)
            result = self.results.memory(bank)
            if done(result):
                continue
            policy, meta = load_checkpoint(self.work.ckpt(split, "egts", seed, n))
            n_train = len(get_split(split).train)
            rep = build_memory(policy, str(self.work.demos(split)), mem,
                               MemoryBuildConfig(bank=bank, segment_len=policy.cfg.horizon,
                                                 capacity=max(1000, 8 * self.cfg.demos_per_task * n_train)))
            write_json(result, {"bank": rep.bank.to_wire(), "entries": len(rep.ids), "episodes": rep.n_episodes,
                                "segments": rep.n_segments, "seconds": rep.seconds, "feature_space": meta.feature_space})

    @property
    def choice(self) -> FusionChoice:
        """lambda and delta from the ``choose_fusion`` stage (its result file)."""
        c = self.results.load_fusion_choice()
        if c is None:
            raise RuntimeError(f"no fusion choice yet ({self.results.fusion_choice}): run the choose_fusion stage first")
        return c

    def fusion(self, split: str, seed: int, n: int | None = None, *, lam: float | None = None, delta: float | None = None,
               robot_id: str = "eval", **over: Any):
        """The memory fusion of one skillmemo run, as one typed FusionConfig: this split's bank,
        the study's top-N and deadline, and lambda/delta from the choice unless given."""
        from skillmemo.policy_client.config import FusionConfig

        if lam is None or delta is None:
            c = self.choice
            lam = c.lam if lam is None else lam
            delta = c.delta if delta is None else delta
        fields_ = dict(bank=bank_name(split, seed, n), lam=lam, delta=delta, top_n=self.cfg.top_n,
                       deadline_s=self.cfg.deadline_s, robot_id=robot_id, report_feedback=False)
        return FusionConfig(**{**fields_, **over})

    def _policy_spec(self, split, method, seed, *, fusion=None, n=None):
        """How an evaluation worker builds the policy: a checkpoint and, for skillmemo, memd and a FusionConfig."""
        from skillmemo.sim_bridge.evaluate import PolicySpec

        kw: dict[str, Any] = {"ckpt": str(self._ckpt(split, method, seed, n))}
        if method == "skillmemo":
            fusion = fusion or self.fusion(split, seed, n)
            kw.update(memory=f"zenoh:{self.start_memd().endpoint}", mode="peer",
                      memory_timeout=max(self.cfg.deadline_s, 0.05), fusion=fusion.to_dict())
        return PolicySpec(POLICY_FACTORY, kw)

    def _evaluate(self, result: Path, spec, tasks, *, seeds: str, episodes: int, name: str, split: str,
                  rrd: Path | None = None) -> EvalReport:
        from skillmemo.sim_bridge.evaluate import evaluate

        if done(result):
            return EvalReport.from_json(json.loads(result.read_text()))
        if rrd is None:
            rep = evaluate(spec, list(tasks), split=split, episodes=episodes, seeds=seeds, policy_name=name, progress=True,
                           workers=self.eval_workers())
        else:  # a recorded run is serial: the .rrd shows the live arm
            rrd.parent.mkdir(parents=True, exist_ok=True)
            pol = spec.build()
            try:
                rep = evaluate(pol, list(tasks), split=split, episodes=episodes, seeds=seeds, policy_name=name,
                               progress=True, rrd_path=rrd, rrd_episodes=1)
            finally:
                if hasattr(pol, "close"):
                    pol.close()
        write_json(result, rep.to_json())
        return rep

    def choose_fusion(self) -> None:
        """lambda and delta from the validation seeds only (never the test seeds)."""
        from skillmemo.sim_bridge.tasks import get_split

        if done(self.results.fusion_choice):
            return
        split, seed = self.cfg.splits[0], self.cfg.seeds[0]
        tasks = get_split(split).eval_tasks
        lam0 = self.cfg.sweep_lam[len(self.cfg.sweep_lam) // 2]
        rows = []

        def cell(lam, delta):
            rep = self._evaluate(self.results.sweep(split, seed, lam, delta),
                                 self._policy_spec(split, "skillmemo", seed, fusion=self.fusion(split, seed, lam=lam, delta=delta)),
                                 tasks, seeds="val", episodes=self.cfg.val_episodes, name=f"skillmemo lam={lam} delta={delta}",
                                 split=split)
            rows.append({"lam": lam, "delta": delta, **rep.group_summary()["all"]})

        for delta in self.cfg.sweep_delta:  # delta sweep at the middle lambda
            cell(lam0, delta)
        best_delta = max(rows, key=lambda r: (r["rate"], -abs(r["delta"])))["delta"]
        for lam in self.cfg.sweep_lam:  # lambda sweep at the best delta
            if lam == lam0 and any(r["delta"] == best_delta for r in rows):
                continue
            cell(lam, best_delta)
        best = max((r for r in rows if r["delta"] == best_delta), key=lambda r: (r["rate"], r["lam"]))
        choice = FusionChoice(lam=best["lam"], delta=best["delta"], split=split, seed=seed, seeds="val", grid=rows)
        write_json(self.results.fusion_choice, choice.to_json())

    def prechecks(self, splits) -> None:
        """P0-P3 of every trained checkpoint (dp and egts; dp has no gate, so only its P0 speaks),
        offline, before any test rollout: held-out training demos
        (seen tasks) and expert demos of the split's unseen pairs on train-range seeds past the
        training demos (``PRECHECK_SEED_OFFSET``), at the chosen lambda (policy_client/diagnostics.py)."""
        import torch

        from skillmemo.policy_client.checkpoint import load_checkpoint
        from skillmemo.policy_client.diagnostics import precheck
        from skillmemo.sim_bridge.collect import collect_demos
        from skillmemo.sim_bridge.tasks import get_split

        torch.set_num_threads(1)
        for split in splits:
            unseen_tasks = list(get_split(split).test_unseen)
            unseen = self.work.unseen_demos(split) if unseen_tasks and self.cfg.precheck_unseen_demos else None
            if unseen is not None and not done(unseen / "collect.json"):
                collect_demos(unseen_tasks, self.cfg.precheck_unseen_demos, unseen, seed_offset=PRECHECK_SEED_OFFSET,
                              progress=True, workers=self.cfg.workers)
            for seed in self.cfg.seeds:
                for method in ("dp", "egts"):
                    result = self.results.precheck(split, method, seed)
                    if done(result):
                        continue
                    policy, meta = load_checkpoint(self.work.ckpt(split, method, seed))
                    rep = precheck(policy, str(self.work.demos(split)), str(unseen) if unseen is not None else None,
                                   lam=self.choice.lam, top_n=self.cfg.top_n, seed=seed)
                    write_json(result, {"split": split, "method": method, "seed": seed, "feature_space": meta.feature_space, **rep})

    def evaluate_all(self, splits) -> None:
        from skillmemo.sim_bridge.tasks import get_split

        for split in splits:
            tasks = get_split(split).eval_tasks
            for seed in self.cfg.seeds:
                for method in METHODS:
                    self._evaluate(self.results.eval(split, method, seed), self._policy_spec(split, method, seed), tasks,
                                   seeds="test", episodes=self.cfg.eval_episodes, name=method, split=split)

    def diagnostics(self, splits) -> None:
        """Does the gate matter?  Routing information and action sensitivity of each EGTS checkpoint
        (policy_client/analysis.py); the memory arm uses an in-process bank of 80% of the demos
        and samples the other 20%, at the chosen lambda and delta."""
        import tempfile

        import torch

        from skillmemo.policy_client.analysis import gate_sensitivity, routing_information, split_episodes
        from skillmemo.policy_client.checkpoint import load_checkpoint
        from skillmemo.policy_client.config import MemoryBuildConfig
        from skillmemo.policy_client.memory import build_memory
        from skillmemo.client.factory import open_memory

        torch.set_num_threads(1)
        for split in splits:
            for seed in self.cfg.seeds:
                result = self.results.diagnostics(split, seed)
                if done(result):
                    continue
                policy, _ = load_checkpoint(self.work.ckpt(split, "egts", seed))
                keep, held = split_episodes(str(self.work.demos(split)), holdout=0.2)
                c = self.choice
                with tempfile.TemporaryDirectory() as d:
                    mem = open_memory(f"local:{d}")  # in-process and durable, in a temp dir
                    try:
                        build_memory(policy, keep, mem, MemoryBuildConfig(bank="diag", segment_len=policy.cfg.horizon,
                                                                          capacity=max(1000, 8 * len(keep))))
                        sens = gate_sensitivity(policy, held, n=256, seed=seed, memory=mem, bank="diag",
                                                top_n=self.cfg.top_n, lam=c.lam, delta=c.delta)
                    finally:
                        mem.close()
                write_json(result, {"split": split, "seed": seed, "routing": routing_information(policy, held),
                                    "sensitivity": sens})

    def expert_ablation(self) -> None:
        from skillmemo.sim_bridge.tasks import get_split

        if not self.cfg.expert_counts:
            return
        split = self.cfg.ablation_split
        tasks = get_split(split).eval_tasks
        for n in self.cfg.expert_counts:
            own = None if n in (1, self.cfg.n_experts) else n  # expert counts with checkpoints of their own
            for seed in self.cfg.seeds:
                result = self.results.ablation(n, seed)
                # N=1 is the DP run and N=n_experts the skillmemo run of the main evaluation: the same
                # checkpoint, test seeds and fusion, so their results are reused, not re-run
                main = self.results.eval(split, "dp" if n == 1 else "skillmemo", seed)
                if own is None and done(main) and not done(result):
                    rep = replace(EvalReport.from_json(json.loads(main.read_text())),
                                  reused_from=str(main.relative_to(self.results.root)))
                    write_json(result, rep.to_json())
                spec = self._policy_spec(split, "dp", seed) if n == 1 else self._policy_spec(split, "skillmemo", seed, n=own)
                self._evaluate(result, spec, tasks, seeds="test", episodes=self.cfg.eval_episodes, name=f"N={n}", split=split)
            lat = self.results.ablation_latency(n)
            if not done(lat):
                write_json(lat, chunk_latency(self._ckpt(split, "dp" if n == 1 else "egts", self.cfg.seeds[0], own)).to_json())

    def recordings(self) -> None:
        """One recorded episode of each method on an unseen task (Rerun .rrd) and a gate trace."""
        from skillmemo.sim_bridge.tasks import get_split

        split = self.cfg.fleet_split if self.cfg.fleet_split in self.cfg.splits else self.cfg.splits[0]
        sp = get_split(split)
        task = (sp.test_unseen or sp.eval_tasks)[0]
        for method in METHODS:
            self._evaluate(self.results.rrd_eval(method), self._policy_spec(split, method, self.cfg.seeds[0]), [task],
                           seeds="test", episodes=1, name=method, split=split, rrd=self.results.rrd(method))
        trace = self.results.gate_trace
        if not done(trace):
            out = {}
            for method in ("egts", "skillmemo"):
                out[method] = gate_trace(self._policy_spec(split, method, self.cfg.seeds[0]), task.short, seed=0)
            write_json(trace, {"task": task.short, "split": split, **out})

    def fleet(self) -> None:
        if done(self.results.fleet):
            return
        write_json(self.results.fleet, run_fleet(self).to_json())

    def eval_workers(self):
        """The evaluation processes (sim_bridge.evaluate.EvalWorkers), started on first use and
        kept until close(): each one imports torch and pybullet and builds its scene once for the
        whole run, not once per evaluation (at smoke size that start-up was most of an evaluation)."""
        from skillmemo.sim_bridge.evaluate import EvalWorkers

        if self.cfg.workers < 2:
            return 1
        if self._eval_workers is None:
            self._eval_workers = EvalWorkers(self.cfg.workers)
        return self._eval_workers

    def close(self) -> None:
        if self._eval_workers is not None:
            self._eval_workers.close()
            self._eval_workers = None
        if self.memd is not None:
            self.memd.close()
            self.memd = None

    def _stage(self, name: str, fn) -> None:
        t = time.perf_counter()
        log.info("stage %s", name)
        fn()
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t

    def _write_config(self) -> None:
        """config.json: the config, and the time of every invocation (a resumed run adds one)."""
        prev_run = self.results.load_run()
        prev = [p for p in (prev_run.invocations if prev_run else []) if p.get("started") != self.started]
        try:
            load = round(os.getloadavg()[0], 1)  # what the wall time was measured at
        except OSError:
            load = None
        inv = prev + [{"started": self.started, "wall_seconds": time.perf_counter() - self.t0, "stage_seconds": self.timings,
                       "load": load, "cpus": os.cpu_count()}]
        stages: dict[str, float] = {}
        for i in inv:
            for k, v in i["stage_seconds"].items():
                stages[k] = stages.get(k, 0.0) + v
        run = RunRecord(config=asdict(self.cfg), stage_seconds=stages, invocations=inv,
                        wall_seconds=sum(i["wall_seconds"] for i in inv))
        write_json(self.results.config, run.to_json())

    def report(self, record: bool = True) -> Path:
        """Write the report; ``record`` adds this invocation's time to config.json."""
        from .report import write_report

        if record:
            self._write_config()
        return write_report(self.results, self.cfg)

    def run(self) -> Path:
        """Split by split (train, bank, evaluate, then a report), so results appear as they finish;
        then the expert-count ablation, the recordings and the fleet run."""
        try:
            self._stage("collect", self.collect)
            for i, split in enumerate(self.cfg.splits):
                self._stage("train", lambda: self.train([split]))
                self._stage("memory", lambda: self.build_banks([split]))
                if i == 0:
                    self._stage("choose_fusion", self.choose_fusion)
                self._stage("prechecks", lambda: self.prechecks([split]))
                self._stage("evaluate", lambda: self.evaluate_all([split]))
                self._stage("diagnostics", lambda: self.diagnostics([split]))
                self.report()  # a partial report after every split
            if self.cfg.expert_counts:
                self._stage("train", lambda: self.train([], ablation=True))
                self._stage("memory", lambda: self.build_banks([], ablation=True))
                self._stage("ablation_experts", self.expert_ablation)
            self._stage("recordings", self.recordings)
            self._stage("fleet", self.fleet)
        finally:
            self.close()
        return self.report()


# ---------------------------------------------------------------------------- measurements
def chunk_latency(ckpt: Path, n: int = 60) -> ChunkLatency:
    """Median chunk inference time (one DDIM chunk, memory off) of a checkpoint, one thread."""
    import numpy as np
    import torch

    from skillmemo.policy_client.runtime import load_policy

    torch.set_num_threads(1)
    pol = load_policy(str(ckpt))
    cfg = pol.policy.cfg
    pol.reset("t", np.zeros(len(cfg.task_vocab), np.int64))
    obs = np.zeros(cfg.obs_dim, np.float32)
    lat = []
    for i in range(n + 10):
        t = time.perf_counter()
        pol.predict_action_chunk(obs)  # one whole chunk: encode, gate, DDIM
        if i >= 10:
            lat.append(time.perf_counter() - t)
    pol.close()
    return ChunkLatency(ckpt=str(ckpt), n_experts=cfg.n_experts, chunk_p50_ms=float(np.median(lat) * 1e3),
                        chunk_p90_ms=float(np.percentile(lat, 90) * 1e3), ddim_steps=cfg.ddim_steps)


def gate_trace(spec, task: str, seed: int) -> dict:
    """Gate weights of each expert at every control step of one test episode."""
    from skillmemo.sim_bridge.env import TabletopEnv
    from skillmemo.protocol.rollout import run_episode

    env = TabletopEnv()
    pol = spec.build()
    try:
        env.set_task(task)
        rec: list[dict] = []
        r = run_episode(env, pol, seed=_test_seed(seed), on_step=lambda k, o, a, tel, res: rec.append(
            {"gates": [float(x) for x in tel.get("gates", [])], "similarity": tel.get("similarity"),
             "reliable": bool(tel.get("reliable")), "memory_used": bool(tel.get("memory_used"))}), end_episode=False)
        return {"success": bool(r.success), "steps": r.steps, "trace": rec}
    finally:
        if hasattr(pol, "close"):
            pol.close()
        env.close()


def _test_seed(i: int) -> int:
    from skillmemo.sim_bridge.tasks import seeds_for

    return seeds_for("test", 1, offset=i)[0]


# ---------------------------------------------------------------------------- fleet
def run_fleet(exp: Experiment) -> FleetRun:
    """Robots as separate processes share one small bank through memd; sample its stats.

    The study's fleet: the fleet split's eval tasks, a bank seeded half full from its demos."""
    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.protocol.episodes import read_episodes

    cfg = exp.cfg
    split, seed = cfg.fleet_split, cfg.seeds[0]
    ckpt = exp.work.ckpt(split, "egts", seed)
    if not ckpt.exists():
        raise RuntimeError(f"fleet needs the EGTS checkpoint of split {split} seed {seed}")
    L = load_checkpoint(ckpt)[0].cfg.horizon
    bank = f"fleet-{split}"
    fusion = exp.fusion(split, seed, bank=bank, robot_id="robot", insert_on_success=True, report_feedback=True)
    return fleet_processes(exp.start_memd(), ckpt, seed_half_full(read_episodes(exp.work.demos(split)), cfg.fleet_capacity, L),
                           fusion=fusion, capacity=cfg.fleet_capacity, robots=cfg.fleet_robots, episodes=cfg.fleet_episodes,
                           logs=[exp.work.fleet_log(i) for i in range(cfg.fleet_robots)], task_args=["--split", split])


def seed_half_full(episodes, capacity: int, segment_len: int) -> list:
    """Demos to seed a fleet bank about half full (tasks round robin), so the fleet's own
    successful episodes fill it and capacity pruning then has to choose what to keep."""
    by_task: dict[str, list] = {}
    for e in episodes:
        by_task.setdefault(e.task, []).append(e)
    seed_eps, segs = [], 0
    for group in zip(*by_task.values()):
        if segs >= capacity // 2:
            break
        seed_eps += list(group)
        segs += sum(len(e) // segment_len for e in group)
    return seed_eps


def fleet_processes(memd, ckpt: Path, seed_episodes: list, *, fusion, capacity: int, robots: int, episodes: int,
                    logs: list[Path], task_args: list[str]) -> FleetRun:
    """The fleet itself: build ``fusion.bank`` (capacity ``capacity``) from ``seed_episodes`` with
    robot id "demos" (a bank left by an earlier run is emptied first), start ``robots``
    ``skillmemo-robot`` processes against ``memd`` (each ``episodes`` test episodes of the tasks
    ``task_args`` names, ``--split S`` or ``--tasks a->b,..``; robot i from test seed i * episodes,
    FusionConfig ``fusion`` with robot id ``robot-i``), sample the bank's stats every second."""
    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.policy_client.config import MemoryBuildConfig
    from skillmemo.policy_client.memory import build_memory
    from skillmemo.protocol.schema import PruneCriteria

    mem = memd.client(timeout=30)
    bank = fusion.bank
    policy, _ = load_checkpoint(ckpt)
    if bank in [b.name for b in mem.list_banks()]:
        mem.prune(bank, PruneCriteria(keep=0))  # a rerun starts from the demos again
    build_memory(policy, seed_episodes, mem, MemoryBuildConfig(bank=bank, segment_len=policy.cfg.horizon, capacity=capacity,
                                                               delta=fusion.delta if fusion.delta is not None else defaults.DELTA,
                                                               robot_id="demos"))
    samples: list[dict] = []
    stop = threading.Event()
    t0 = time.time()  # sample times are relative to this; episode t_end values are absolute

    def monitor():
        while not stop.wait(1.0):
            st = mem.stats(bank)
            samples.append({"t": time.time() - t0, "entries": st["entries"], "prunes": st["prunes"], "retrievals": st["retrievals"],
                            "reliable_fraction": st["reliable_fraction"], "robots": st["robots"],
                            "server_p50_us": st["latency_us"]["p50"]})

    for p in logs:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.unlink(missing_ok=True)
    mon = threading.Thread(target=monitor, daemon=True)
    mon.start()
    procs = []
    for i in range(robots):
        # one typed FusionConfig per robot, handed over whole; the robot's own flags go on top of it
        rf = replace(fusion, robot_id=f"robot-{i}")
        cmd = [sys.executable, "-m", "skillmemo.study.fleet", "--ckpt", str(ckpt), *task_args,
               "--episodes", str(episodes), "--seed-offset", str(i * episodes),
               "--fusion-json", json.dumps(rf.to_dict()), "--log", str(logs[i]), "--mode", "peer", "--connect", memd.endpoint]
        procs.append(subprocess.Popen(cmd))
    try:
        for p in procs:
            if p.wait() != 0:
                raise RuntimeError(f"fleet robot exited with {p.returncode}")
    finally:  # interrupted, terminated or one robot failed: no robot outlives the run
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                log.warning("fleet robot %s ignored SIGTERM for 30 s; killing it", p.pid)
                p.kill()
                p.wait()
    stop.set()
    mon.join()
    st = mem.stats(bank)
    eps = []
    for p in logs:
        eps += [FleetEpisode.from_json(json.loads(line)) for line in p.read_text().splitlines() if line.strip()]
    eps.sort(key=lambda e: e.t_end)
    return FleetRun(bank=bank, capacity=capacity, robots=robots, final=st, t0=t0, samples=samples,
                    episodes=eps, lam=fusion.lam, delta=fusion.delta)
