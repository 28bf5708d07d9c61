"""The end-to-end study: SkillMemo against Diffusion Policy on the pybullet UR5e suite.

    skillmemo-study --preset smoke --out /tmp/smoke      # a few minutes; CI runs it
    skillmemo-study --preset paper --out runs/paper      # hours on 2 cores; resumable

One command does everything, as a user would:

1. collect expert demonstrations of each split's training tasks (train seed range);
2. train, per split and training seed, with the same data, budget and seeds:
   * ``dp``    Diffusion Policy baseline (N = 1: a dense FFN where the MoE sits, no gate losses);
   * ``egts``  DP + EGTS (N experts, top-k, load balancing, z-loss, PID synergy loss);
3. start a real ``skillmemo-memd`` and build one bank per EGTS checkpoint from its training
   demos (keys = segment means of h_t, values = gates; the bank is tied to the encoder);
4. choose lambda and delta on the *validation* seeds (sweep, recorded as an ablation);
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

import concurrent.futures as cf
import json
import logging
import multiprocessing as mp
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

log = logging.getLogger("skillmemo.experiment")

METHODS = ("dp", "egts", "skillmemo")
POLICY_FACTORY = "skillmemo.policy_client.runtime:load_policy"


@dataclass
class ExperimentConfig:
    preset: str = field(default="smoke", metadata={"help": "smoke or paper"})
    splits: tuple = field(default=("comp1",), metadata={"help": "task splits to run (sim_bridge.tasks.SPLITS)"})
    seeds: tuple = field(default=(0,), metadata={"help": "training seeds"})
    demos_per_task: int = field(default=6, metadata={"help": "expert demonstrations per training task"})
    train_steps: int = field(default=120, metadata={"help": "optimiser steps per model"})
    batch_size: int = field(default=32, metadata={"help": "training batch size"})
    n_experts: int = field(default=5, metadata={"help": "experts of the EGTS model"})
    model: dict = field(default_factory=dict, metadata={"help": "ModelConfig overrides shared by every method"})
    eval_episodes: int = field(default=3, metadata={"help": "test episodes per task per training seed"})
    val_episodes: int = field(default=2, metadata={"help": "validation episodes per task for the lambda/delta choice"})
    sweep_lam: tuple = field(default=(0.5,), metadata={"help": "lambda values swept on validation seeds"})
    sweep_delta: tuple = field(default=(0.0,), metadata={"help": "delta values swept on validation seeds"})
    top_n: int = field(default=4, metadata={"help": "entries retrieved per chunk"})
    deadline_s: float = field(default=0.05, metadata={"help": "per-chunk retrieval deadline"})
    expert_counts: tuple = field(default=(), metadata={"help": "N values of the expert-count ablation"})
    ablation_split: str = field(default="comp1", metadata={"help": "split of the expert-count ablation"})
    fleet_robots: int = field(default=2, metadata={"help": "robot processes in the lifelong fleet run"})
    fleet_episodes: int = field(default=3, metadata={"help": "episodes per robot in the fleet run"})
    fleet_capacity: int = field(default=40, metadata={"help": "bank capacity in the fleet run (small, so pruning happens)"})
    fleet_split: str = field(default="comp1", metadata={"help": "split whose eval tasks the fleet robots run"})
    workers: int = field(default=2, metadata={"help": "parallel processes for collection, training and evaluation"})

    def __post_init__(self):
        from skillmemo.sim_bridge.tasks import SPLITS

        for s in self.splits + (self.ablation_split, self.fleet_split):
            if s not in SPLITS:
                raise ValueError(f"ExperimentConfig split {s!r} is not one of {sorted(SPLITS)}")
        for name in ("demos_per_task", "train_steps", "batch_size", "eval_episodes", "val_episodes", "top_n", "workers",
                     "fleet_robots", "fleet_episodes", "fleet_capacity", "n_experts"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"ExperimentConfig.{name}={v!r} must be a positive integer")
        if not self.seeds:
            raise ValueError("ExperimentConfig.seeds must not be empty")
        for lam in self.sweep_lam:
            if not 0 <= lam <= 1:
                raise ValueError(f"ExperimentConfig.sweep_lam has {lam!r}, outside [0, 1]")
        for d in self.sweep_delta:
            if not -1 <= d <= 1:
                raise ValueError(f"ExperimentConfig.sweep_delta has {d!r}, outside [-1, 1]")


SMALL_MODEL = dict(latent_dim=64, encoder_hidden=64, channels=32, n_blocks=2, expert_hidden=64, router_hidden=32,
                   task_embed_dim=16, diffusion_steps=50, ddim_steps=8)

PRESETS: dict[str, ExperimentConfig] = {
    "smoke": ExperimentConfig(preset="smoke", model=SMALL_MODEL),
    "paper": ExperimentConfig(
        preset="paper", splits=("comp1", "comp2", "single"), seeds=(0, 1, 2), demos_per_task=100, train_steps=3000,
        batch_size=64, eval_episodes=40, val_episodes=20, sweep_lam=(0.25, 0.5, 0.75), sweep_delta=(0.0, 0.5, 0.8, 0.9),
        expert_counts=(1, 2, 3, 5, 8), ablation_split="comp2", fleet_robots=2, fleet_episodes=60, fleet_capacity=150,
        fleet_split="comp2", deadline_s=0.02,
    ),
}


# ---------------------------------------------------------------------------- small helpers
def _done(path: Path) -> bool:
    return path.exists() and path.stat().st_size > 0


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str))
    tmp.replace(path)  # the result file appears whole or not at all


def _model_cfg(cfg: ExperimentConfig, n_experts: int):
    from skillmemo.policy_client.config import ModelConfig

    base = dict(cfg.model)
    top_k = min(int(base.pop("top_k", 2)), n_experts)
    return ModelConfig(n_experts=n_experts, top_k=top_k, **base)


def _train_cfg(cfg: ExperimentConfig, seed: int, gated: bool):
    from skillmemo.policy_client.config import TrainConfig

    tc = TrainConfig(seed=seed, steps=cfg.train_steps, batch_size=cfg.batch_size, progress=False, num_threads=1)
    if not gated:  # the DP baseline: no gate, so no gate losses; everything else identical
        tc = replace(tc, lb_weight=0.0, z_weight=0.0, pid_weight=0.0)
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
    res, ds = train_policy(job["demos"], mc, tc)
    fs = save_checkpoint(job["ckpt"], res.policy, tc, task_names=getattr(ds, "task_names", None),
                         extra={"method": job["method"], "split": job["split"]})
    hist = getattr(res, "history", None)
    out = {"ckpt": job["ckpt"], "feature_space": fs, "seconds": time.perf_counter() - t0, "method": job["method"],
           "split": job["split"], "seed": tc.seed, "n_experts": mc.n_experts, "history": hist}
    _write_json(Path(job["result"]), out)
    return out


# ---------------------------------------------------------------------------- the runner
class Experiment:
    def __init__(self, cfg: ExperimentConfig, out: str | Path, results: str | Path | None = None):
        self.cfg = cfg
        self.out = Path(out)
        self.res = Path(results) if results else self.out / "results"
        self.out.mkdir(parents=True, exist_ok=True)
        self.res.mkdir(parents=True, exist_ok=True)
        self.memd = None
        self.t0 = time.perf_counter()
        self.started = time.strftime("%Y-%m-%dT%H:%M:%S")
        self.timings: dict[str, float] = {}

    # paths
    def demos(self, split: str) -> Path:
        return self.out / "demos" / split

    def ckpt(self, split: str, method: str, seed: int, n: int | None = None) -> Path:
        tag = method if n is None else f"{method}-N{n}"
        return self.out / "ckpt" / split / f"{tag}-s{seed}.pt"

    def bank(self, split: str, seed: int, n: int | None = None) -> str:
        return f"{split}-s{seed}" if n is None else f"{split}-N{n}-s{seed}"

    # ------------------------------------------------------------------ stages
    def collect(self) -> None:
        from skillmemo.sim_bridge.collect import collect_demos
        from skillmemo.sim_bridge.tasks import get_split

        splits = sorted(set(self.cfg.splits) | {self.cfg.ablation_split if self.cfg.expert_counts else self.cfg.splits[0], self.cfg.fleet_split})
        for split in splits:
            marker = self.demos(split) / "collect.json"
            if _done(marker):
                continue
            stats = collect_demos(list(get_split(split).train), self.cfg.demos_per_task, self.demos(split),
                                  progress=True, workers=self.cfg.workers)
            _write_json(marker, {"kept": stats.kept, "attempts": stats.attempts, "steps": stats.steps, "wall_time": stats.wall_time})
            _write_json(self.res / "demos" / f"{split}.json", json.loads(marker.read_text()))

    def _train_jobs(self, splits, ablation: bool) -> list[dict]:
        jobs = []
        cfg = self.cfg

        def add(split, method, seed, n):
            gated = method != "dp"
            ck = self.ckpt(split, method, seed, None if n in (None, cfg.n_experts) or not gated else n)
            result = self.res / "train" / split / (ck.stem + ".json")
            if _done(result) and ck.exists():
                return
            ck.parent.mkdir(parents=True, exist_ok=True)
            jobs.append({
                "split": split, "method": method, "demos": str(self.demos(split)), "ckpt": str(ck), "result": str(result),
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
        ctx = mp.get_context("spawn")
        with cf.ProcessPoolExecutor(max_workers=min(self.cfg.workers, len(jobs)), mp_context=ctx) as pool:
            futs = [pool.submit(_train_job, j) for j in jobs]
            for f in tqdm(cf.as_completed(futs), total=len(futs), desc="train", unit="model"):
                r = f.result()
                log.info("trained %s %s seed %s N=%s in %.0fs", r["split"], r["method"], r["seed"], r["n_experts"], r["seconds"])

    def start_memd(self):
        from skillmemo.memory_server.process import MemdProcess

        if self.memd is None:
            self.memd = MemdProcess(self.out / "memd", log_path=self.out / "memd.log").start()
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
            result = self.res / "memory" / f"{self.bank(split, seed, n)}.json"
            if _done(result):
                continue
            policy, meta = load_checkpoint(self.ckpt(split, "egts", seed, n))
            n_train = len(get_split(split).train)
            rep = build_memory(policy, str(self.demos(split)), mem,
                               MemoryBuildConfig(bank=self.bank(split, seed, n), segment_len=policy.cfg.horizon,
                                                 capacity=max(1000, 8 * self.cfg.demos_per_task * n_train)))
            _write_json(result, {"bank": rep.bank.to_wire(), "entries": len(rep.ids), "episodes": rep.n_episodes,
                                 "segments": rep.n_segments, "seconds": rep.seconds, "feature_space": meta.feature_space})

    def _policy_spec(self, split, method, seed, *, lam=None, delta=None, n=None, robot_id="eval"):
        from skillmemo.sim_bridge.evaluate import PolicySpec

        gated = method != "dp"
        ck = self.ckpt(split, "dp" if not gated else "egts", seed, n)
        kw: dict[str, Any] = {"ckpt": str(ck)}
        if method == "skillmemo":
            kw.update(connect=self.start_memd().endpoint, mode="peer", memory_timeout=max(self.cfg.deadline_s, 0.05),
                      bank=self.bank(split, seed, n), top_n=self.cfg.top_n, deadline_s=self.cfg.deadline_s,
                      lam=lam if lam is not None else self.lam, delta=delta if delta is not None else self.delta,
                      robot_id=robot_id, report_feedback=False)
        return PolicySpec(POLICY_FACTORY, kw)

    def _evaluate(self, result: Path, spec, tasks, *, seeds: str, episodes: int, name: str, split: str,
                  rrd: Path | None = None) -> dict:
        from skillmemo.sim_bridge.evaluate import evaluate

        if _done(result):
            return json.loads(result.read_text())
        if rrd is None:
            rep = evaluate(spec, list(tasks), split=split, episodes=episodes, seeds=seeds, policy_name=name, progress=True,
                           workers=self.cfg.workers)
        else:  # a recorded run is serial: the .rrd shows the live arm
            rrd.parent.mkdir(parents=True, exist_ok=True)
            pol = spec.build()
            try:
                rep = evaluate(pol, list(tasks), split=split, episodes=episodes, seeds=seeds, policy_name=name,
                               progress=True, rrd_path=rrd, rrd_episodes=1)
            finally:
                if hasattr(pol, "close"):
                    pol.close()
        d = rep.to_json()
        _write_json(result, d)
        return d

    def choose_fusion(self) -> None:
        """lambda and delta from the validation seeds only (never the test seeds)."""
        from skillmemo.sim_bridge.tasks import get_split

        result = self.res / "sweep" / "choice.json"
        if _done(result):
            c = json.loads(result.read_text())
            self.lam, self.delta = c["lam"], c["delta"]
            return
        split, seed = self.cfg.splits[0], self.cfg.seeds[0]
        tasks = get_split(split).eval_tasks
        lam0 = self.cfg.sweep_lam[len(self.cfg.sweep_lam) // 2]
        self.lam, self.delta = lam0, self.cfg.sweep_delta[0]
        rows = []
        for delta in self.cfg.sweep_delta:  # delta sweep at the middle lambda
            d = self._evaluate(self.res / "sweep" / f"{split}-s{seed}-lam{lam0}-delta{delta}.json",
                               self._policy_spec(split, "skillmemo", seed, lam=lam0, delta=delta), tasks,
                               seeds="val", episodes=self.cfg.val_episodes, name=f"skillmemo lam={lam0} delta={delta}", split=split)
            rows.append({"lam": lam0, "delta": delta, **d["summary"]["all"]})
        best_delta = max(rows, key=lambda r: (r["rate"], -abs(r["delta"])))["delta"]
        for lam in self.cfg.sweep_lam:  # lambda sweep at the best delta
            if lam == lam0 and any(r["delta"] == best_delta for r in rows):
                continue
            d = self._evaluate(self.res / "sweep" / f"{split}-s{seed}-lam{lam}-delta{best_delta}.json",
                               self._policy_spec(split, "skillmemo", seed, lam=lam, delta=best_delta), tasks,
                               seeds="val", episodes=self.cfg.val_episodes, name=f"skillmemo lam={lam} delta={best_delta}", split=split)
            rows.append({"lam": lam, "delta": best_delta, **d["summary"]["all"]})
        best = max((r for r in rows if r["delta"] == best_delta), key=lambda r: (r["rate"], r["lam"]))
        self.lam, self.delta = best["lam"], best["delta"]
        _write_json(result, {"lam": self.lam, "delta": self.delta, "split": split, "seed": seed, "seeds": "val", "grid": rows})

    def evaluate_all(self, splits) -> None:
        from skillmemo.sim_bridge.tasks import get_split

        for split in splits:
            tasks = get_split(split).eval_tasks
            for seed in self.cfg.seeds:
                for method in METHODS:
                    self._evaluate(self.res / "eval" / split / f"{method}-s{seed}.json",
                                   self._policy_spec(split, method, seed), tasks, seeds="test",
                                   episodes=self.cfg.eval_episodes, name=method, split=split)

    def diagnostics(self, splits) -> None:
        """Does the gate matter?  Routing information and action sensitivity of each EGTS checkpoint
        (policy_client/analysis.py); the memory arm uses an in-process bank of 80% of the demos
        and samples the other 20%, at the chosen lambda and delta."""
        import tempfile

        import torch

        from skillmemo.memory_server.local import LocalMemory
        from skillmemo.policy_client.analysis import gate_sensitivity, routing_information, split_episodes
        from skillmemo.policy_client.checkpoint import load_checkpoint
        from skillmemo.policy_client.config import MemoryBuildConfig
        from skillmemo.policy_client.memory import build_memory

        torch.set_num_threads(1)
        for split in splits:
            for seed in self.cfg.seeds:
                result = self.res / "diagnostics" / f"{split}-s{seed}.json"
                if _done(result):
                    continue
                policy, _ = load_checkpoint(self.ckpt(split, "egts", seed))
                keep, held = split_episodes(str(self.demos(split)), holdout=0.2)
                with tempfile.TemporaryDirectory() as d:
                    mem = LocalMemory(d)
                    try:
                        build_memory(policy, keep, mem, MemoryBuildConfig(bank="diag", segment_len=policy.cfg.horizon,
                                                                          capacity=max(1000, 8 * len(keep))))
                        sens = gate_sensitivity(policy, held, n=256, seed=seed, memory=mem, bank="diag",
                                                top_n=self.cfg.top_n, lam=self.lam, delta=self.delta)
                    finally:
                        mem.close()
                _write_json(result, {"split": split, "seed": seed, "routing": routing_information(policy, held),
                                     "sensitivity": sens})

    def expert_ablation(self) -> None:
        from skillmemo.sim_bridge.tasks import get_split

        if not self.cfg.expert_counts:
            return
        split = self.cfg.ablation_split
        tasks = get_split(split).eval_tasks
        for n in self.cfg.expert_counts:
            for seed in self.cfg.seeds:
                result = self.res / "ablation_experts" / f"N{n}-s{seed}.json"
                # N=1 is the DP run and N=n_experts the skillmemo run of the main evaluation: the same
                # checkpoint, test seeds and fusion, so their results are reused, not re-run
                main = self.res / "eval" / split / f"{'dp' if n == 1 else 'skillmemo'}-s{seed}.json"
                if n in (1, self.cfg.n_experts) and _done(main) and not _done(result):
                    _write_json(result, {**json.loads(main.read_text()), "reused_from": str(main.relative_to(self.res))})
                if n == 1:
                    spec = self._policy_spec(split, "dp", seed)
                else:
                    spec = self._policy_spec(split, "skillmemo", seed, n=None if n == self.cfg.n_experts else n)
                self._evaluate(result, spec, tasks, seeds="test", episodes=self.cfg.eval_episodes, name=f"N={n}", split=split)
            lat = self.res / "ablation_experts" / f"N{n}-latency.json"
            if not _done(lat):
                _write_json(lat, chunk_latency(self.ckpt(split, "dp" if n == 1 else "egts", self.cfg.seeds[0],
                                                         None if n in (1, self.cfg.n_experts) else n)))

    def recordings(self) -> None:
        """One recorded episode of each method on an unseen task (Rerun .rrd) and a gate trace."""
        from skillmemo.sim_bridge.tasks import get_split

        split = self.cfg.fleet_split if self.cfg.fleet_split in self.cfg.splits else self.cfg.splits[0]
        sp = get_split(split)
        task = (sp.test_unseen or sp.eval_tasks)[0]
        for method in METHODS:
            rrd = self.res / "rrd" / f"{method}.rrd"
            self._evaluate(self.res / "rrd" / f"{method}.json", self._policy_spec(split, method, self.cfg.seeds[0]), [task],
                           seeds="test", episodes=1, name=method, split=split, rrd=rrd)
        trace = self.res / "gates" / "trace.json"
        if not _done(trace):
            out = {}
            for method in ("egts", "skillmemo"):
                out[method] = gate_trace(self._policy_spec(split, method, self.cfg.seeds[0]), task.short, seed=0)
            _write_json(trace, {"task": task.short, "split": split, **out})

    def fleet(self) -> None:
        result = self.res / "fleet" / "fleet.json"
        if _done(result):
            return
        run_fleet(self, result)

    def close(self) -> None:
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
        path = self.res / "config.json"
        prev = json.loads(path.read_text()).get("invocations", []) if _done(path) else []
        prev = [p for p in prev if p.get("started") != self.started]
        inv = prev + [{"started": self.started, "wall_seconds": time.perf_counter() - self.t0, "stage_seconds": self.timings}]
        stages: dict[str, float] = {}
        for i in inv:
            for k, v in i["stage_seconds"].items():
                stages[k] = stages.get(k, 0.0) + v
        _write_json(path, {"config": asdict(self.cfg), "stage_seconds": stages, "invocations": inv,
                           "wall_seconds": sum(i["wall_seconds"] for i in inv)})

    def report(self, record: bool = True) -> Path:
        """Write the report; ``record`` adds this invocation's time to config.json."""
        from .report import write_report

        if record:
            self._write_config()
        return write_report(self.res, self.cfg)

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
def chunk_latency(ckpt: Path, n: int = 60) -> dict:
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
        pol._queue = []  # force a new chunk every call
        t = time.perf_counter()
        pol.act(obs)
        if i >= 10:
            lat.append(time.perf_counter() - t)
    pol.close()
    return {"ckpt": str(ckpt), "n_experts": cfg.n_experts, "chunk_p50_ms": float(np.median(lat) * 1e3),
            "chunk_p90_ms": float(np.percentile(lat, 90) * 1e3), "ddim_steps": cfg.ddim_steps}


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
def run_fleet(exp: Experiment, result: Path) -> None:
    """Robots as separate processes share one small bank through memd; sample its stats."""
    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.policy_client.config import MemoryBuildConfig
    from skillmemo.policy_client.memory import build_memory
    from skillmemo.protocol.episodes import read_episodes
    from skillmemo.protocol.schema import PruneCriteria

    cfg = exp.cfg
    split, seed = cfg.fleet_split, cfg.seeds[0]
    memd = exp.start_memd()
    mem = memd.client(timeout=30)
    bank = f"fleet-{split}"
    if not exp.ckpt(split, "egts", seed).exists():
        raise RuntimeError(f"fleet needs the EGTS checkpoint of split {split} seed {seed}")
    policy, _ = load_checkpoint(exp.ckpt(split, "egts", seed))
    if bank in [b.name for b in mem.list_banks()]:
        mem.prune(bank, PruneCriteria(keep=0))  # a rerun starts from the demos again
    # Seed the bank half full from the demos (tasks round robin), so the fleet's own successful
    # episodes fill it and capacity pruning then has to choose what to keep.
    by_task: dict[str, list] = {}
    for e in read_episodes(exp.demos(split)):
        by_task.setdefault(e.task, []).append(e)
    seed_eps, segs, L = [], 0, policy.cfg.horizon
    for group in zip(*by_task.values()):
        if segs >= cfg.fleet_capacity // 2:
            break
        seed_eps += list(group)
        segs += sum(len(e) // L for e in group)
    build_memory(policy, seed_eps, mem, MemoryBuildConfig(bank=bank, segment_len=L, capacity=cfg.fleet_capacity,
                                                          delta=exp.delta, robot_id="demos"))
    samples: list[dict] = []
    stop = threading.Event()
    t0 = time.time()  # sample times are relative to this; episode t_end values are absolute

    def monitor():
        while not stop.wait(1.0):
            st = mem.stats(bank)
            samples.append({"t": time.time() - t0, "entries": st["entries"], "prunes": st["prunes"], "retrievals": st["retrievals"],
                            "reliable_fraction": st["reliable_fraction"], "robots": st["robots"],
                            "server_p50_us": st["latency_us"]["p50"]})

    logs = [exp.out / "fleet" / f"robot-{i}.jsonl" for i in range(cfg.fleet_robots)]
    for p in logs:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.unlink(missing_ok=True)
    mon = threading.Thread(target=monitor, daemon=True)
    mon.start()
    procs = []
    for i in range(cfg.fleet_robots):
        cmd = [sys.executable, "-m", "skillmemo.study.fleet", "--robot-id", f"robot-{i}", "--ckpt", str(exp.ckpt(split, "egts", seed)),
               "--bank", bank, "--split", split, "--episodes", str(cfg.fleet_episodes), "--seed-offset", str(i * cfg.fleet_episodes),
               "--lam", str(exp.lam), "--delta", str(exp.delta), "--top-n", str(cfg.top_n), "--deadline", str(cfg.deadline_s),
               "--log", str(logs[i]), "--mode", "peer", "--connect", memd.endpoint]
        procs.append(subprocess.Popen(cmd))
    for p in procs:
        if p.wait() != 0:
            raise RuntimeError(f"fleet robot exited with {p.returncode}")
    stop.set()
    mon.join()
    st = mem.stats(bank)
    episodes = []
    for p in logs:
        episodes += [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    episodes.sort(key=lambda e: e["t_end"])
    _write_json(result, {"bank": bank, "capacity": cfg.fleet_capacity, "robots": cfg.fleet_robots, "final": st,
                         "t0": t0, "samples": samples, "episodes": episodes, "lam": exp.lam, "delta": exp.delta})
