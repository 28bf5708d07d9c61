"""``skillmemo-study curve``: a learning curve, success against training steps and CPU-hours.

    skillmemo-study curve --out runs/curve --results results/curve                 # dp and egts on comp1
    skillmemo-study curve --out runs/curve --methods dp --milestones 3000,6000 --val-episodes 10

Per method and training seed, one training run with a learning rate that does not depend on
the run's length (``lr_schedule="constant"`` after the warm-up, and an EMA), stopped at each
milestone of a geometric schedule (3k, 6k, 12k, 24k, 48k steps by default): the EMA weights
there are exported as a policy checkpoint and evaluated on the split's eval tasks (seen and
unseen pairs) on *validation* seeds.  So one run of 48k steps gives every point of the curve,
and each point is exactly the model that a run of that length would give with this recipe.

The training state is written every ``checkpoint_every`` steps (``policy_client.train_state``):
a run stopped anywhere, by Ctrl-C or SIGKILL, resumes from its last state with the same command,
losing minutes; a finished milestone is never redone (its result file is its marker).  Milestones
may be added later (``--milestones ...,96000``): the run goes on from the last state.

Results (``--results``, default ``OUT/results``)::

    <split>/<method>-s<seed>/step-<N>.json   one point: steps, training CPU-seconds, EvalReport
    curve.json, curve.md, curve.png          the table and the plot (success vs steps and CPU-hours)

Training CPU time is the training process's CPU time (``time.process_time``, all its threads),
counted in the training state, so a resumed run keeps the time of its earlier invocations (up
to the minutes since the last state of a killed one).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from skillmemo.protocol.config import Config, add_config_flags, opt

from .common import parse_study, save_figure, write_json
from .stats import paired_difference, paired_text

log = logging.getLogger("skillmemo.curve")
POLICY_FACTORY = "skillmemo.policy_client.runtime:load_policy"


@dataclass
class CurveConfig(Config):
    """One learning curve (every field a flag)."""

    out: str = opt("runs/curve", "working directory: demos, training states, checkpoints")
    results: str = opt("", "where the result files go (default OUT/results)")
    split: str = opt("comp1", "task split: trained on its training tasks, evaluated on its eval tasks (seen and unseen)", kind="name")
    methods: tuple = opt(("dp", "egts"), "dp (one expert, no gate losses) and/or egts (n_experts, gate losses)", of="name", min_len=1)
    seeds: tuple = opt((0,), "training seeds", of="int", min=0, min_len=1)
    milestones: tuple = opt((3000, 6000, 12000, 24000, 48000), "steps at which the EMA weights are evaluated (increasing)",
                            of="int", min=1, min_len=1)
    demos_per_task: int = opt(100, "expert demonstrations per training task", min=1)
    dart: float = opt(0.0, "DART demos: std of the noise on the executed dx, dy, dz while the clean action is recorded "
                      "(sim_bridge.collect; 0 = plain expert demos)", min=0.0)
    detour: float = opt(0.0, "fraction of demos with one recovery detour early on; training skips the windows that "
                        "overlap it (sim_bridge.collect; 0 = plain expert demos)", min=0.0, max=1.0)
    n_experts: int = opt(5, "experts of the egts model", min=2)
    model: dict = opt({}, "ModelConfig overrides shared by every method (JSON object)")
    train: dict = opt({"lr": 1e-3, "batch_size": 64, "warmup_steps": 500, "lr_schedule": "constant", "ema_decay": 0.9999,
                       "ema_power": 0.75},
                      "TrainConfig fields of the recipe (JSON object); lr_schedule must be 'constant' (the curve's points "
                      "are snapshots of one run)")
    val_episodes: int = opt(40, "validation episodes per eval task at each milestone", min=1)
    checkpoint_every: int = opt(1000, "steps between training-state files", min=1)
    workers: int = opt(2, "training runs at once, one process and one thread each", min=1)
    variants: dict = opt({}, "inference-time variants evaluated at every milestone on the same checkpoint and validation "
                         'episodes (paired), name -> FusionConfig fields, e.g. {"ta4": {"action_steps": 4}, "ddim16": {"ddim_steps": 16}}')
    eval_only: bool = opt(False, "train nothing: evaluate the variants of the milestones whose checkpoints exist (beside a "
                          "running curve, or after it)")
    report_only: bool = opt(False, "only rewrite curve.json, curve.md and curve.png from the points written so far "
                            "(safe beside a running curve)")
    baseline: str = opt("", "results directory of another curve (the recipe this one is an ablation of): each point is "
                        "also compared with that curve's point of the same method, seed, steps and variant, paired on the "
                        "same validation episodes ('' = none)")

    def __post_init__(self):
        super().__post_init__()
        from skillmemo.policy_client.config import TrainConfig
        from skillmemo.protocol.config import config_error
        from skillmemo.sim_bridge.tasks import SPLITS

        if self.split not in SPLITS:
            raise config_error(self, "split", f"is not one of {sorted(SPLITS)}")
        bad = [m for m in self.methods if m not in ("dp", "egts")]
        if bad:
            raise config_error(self, "methods", f"has {bad[0]!r}, not dp or egts")
        if list(self.milestones) != sorted(set(self.milestones)):
            raise config_error(self, "milestones", "must be strictly increasing")
        from skillmemo.policy_client.config import FusionConfig

        for name, fields_ in self.variants.items():
            if not isinstance(fields_, dict) or "use_memory" in fields_:
                raise config_error(self, "variants", f"{name!r} must map to FusionConfig fields other than use_memory")
            try:
                FusionConfig(**fields_)
            except (TypeError, ValueError) as e:
                raise config_error(self, "variants", f"{name!r} is not a FusionConfig: {e}") from None
        tc = TrainConfig(**{**self.train, "steps": max(self.milestones)})  # validates the recipe's fields
        if tc.lr_schedule != "constant":
            raise config_error(self, "train", "must set lr_schedule 'constant' (a cosine schedule ties each point to one length)")

    @property
    def result_root(self) -> Path:
        return Path(self.results) if self.results else Path(self.out) / "results"


# ---------------------------------------------------------------------------- one run (a worker process)
def _train_cfg(cfg: CurveConfig, method: str, seed: int):
    from skillmemo.policy_client.config import TrainConfig

    tc = TrainConfig(**dict(cfg.train, seed=seed, steps=max(cfg.milestones), progress=False, num_threads=1,
                            checkpoint_every=cfg.checkpoint_every))
    return tc.without_gate_losses() if method == "dp" else tc  # no gate, so no gate losses; all else identical


def _model_cfg(cfg: CurveConfig, method: str) -> dict:
    return {**cfg.model, "n_experts": 1 if method == "dp" else cfg.n_experts}


def point_path(cfg: CurveConfig, method: str, seed: int, step: int, variant: str = "") -> Path:
    """The result of one milestone (``variant``: an inference-time variant of it)."""
    return cfg.result_root / cfg.split / f"{method}-s{seed}" / (f"step-{step}-{variant}.json" if variant else f"step-{step}.json")


def evaluate_variants(cfg: CurveConfig, method: str, seed: int, step: int, ckpt: Path) -> None:
    """Each of ``cfg.variants`` on milestone ``step``'s checkpoint, same validation episodes."""
    from skillmemo.sim_bridge.evaluate import PolicySpec, evaluate
    from skillmemo.sim_bridge.tasks import get_split

    for name, fields_ in cfg.variants.items():
        out = point_path(cfg, method, seed, step, name)
        if out.exists():
            continue
        t0 = time.perf_counter()
        rep = evaluate(PolicySpec(POLICY_FACTORY, {"ckpt": str(ckpt), **fields_}), list(get_split(cfg.split).eval_tasks),
                       split=cfg.split, episodes=cfg.val_episodes, seeds="val", policy_name=f"{method} step {step} {name}",
                       progress=False)
        write_json(out, {"method": method, "seed": seed, "split": cfg.split, "step": step, "variant": name, "fields": fields_,
                         "eval_wall_s": time.perf_counter() - t0, "eval": rep.to_json()})
        log.info("%s s%d step %d %s: %s", method, seed, step, name,
                 ", ".join(f"{g} {100 * v['rate']:.1f}%" for g, v in rep.group_summary().items()))


def run_variants(job: dict) -> dict:
    """``eval_only``: the variants of every milestone whose checkpoint exists."""
    import torch

    torch.set_num_threads(1)
    cfg = CurveConfig.from_dict(job["cfg"])
    method, seed = job["method"], job["seed"]
    work = Path(cfg.out) / cfg.split / f"{method}-s{seed}"
    n = 0
    for m in cfg.milestones:
        ckpt = work / f"step-{m}.pt"
        if ckpt.exists() and point_path(cfg, method, seed, m).exists():
            evaluate_variants(cfg, method, seed, m, ckpt)
            n += 1
    return {"method": method, "seed": seed, "points": n}


def run_curve(job: dict) -> dict:
    """Train one method and seed through every milestone, evaluating each (resumable)."""
    import torch

    from skillmemo.policy_client.checkpoint import save_checkpoint
    from skillmemo.policy_client.config import ModelConfig
    from skillmemo.policy_client.dataset import EpisodeDataset, load_episodes
    from skillmemo.policy_client.trainer import Trainer, build_policy, model_config_for
    from skillmemo.sim_bridge.evaluate import PolicySpec, evaluate
    from skillmemo.sim_bridge.tasks import get_split

    torch.set_num_threads(1)
    cfg = CurveConfig.from_dict(job["cfg"])
    method, seed = job["method"], job["seed"]
    work = Path(cfg.out) / cfg.split / f"{method}-s{seed}"
    work.mkdir(parents=True, exist_ok=True)
    todo = [m for m in cfg.milestones if not point_path(cfg, method, seed, m).exists()]
    if not todo:
        return run_variants(job)
    tc = _train_cfg(cfg, method, seed)
    mc = _model_cfg(cfg, method)
    user = ModelConfig(**mc)
    ds = EpisodeDataset(load_episodes(str(Path(cfg.out) / "demos" / cfg.split)), user.obs_steps, user.horizon)
    # one Trainer for every milestone: each train() call restores all of it from the state the last one wrote
    trainer = Trainer(build_policy(model_config_for(ds, mc), ds, seed=seed), ds, tc, state_path=work / "train.state.pt")
    tasks = get_split(cfg.split).eval_tasks
    for m in todo:
        res = trainer.train(until=m)
        ckpt = work / f"step-{m}.pt"
        save_checkpoint(ckpt, res.policy, tc, ds.task_names, extra={"method": method, "split": cfg.split, "step": m})
        t0 = time.perf_counter()
        rep = evaluate(PolicySpec(POLICY_FACTORY, {"ckpt": str(ckpt)}), list(tasks), split=cfg.split, episodes=cfg.val_episodes,
                       seeds="val", policy_name=f"{method} step {m}", progress=False)
        last = res.history[-1] if res.history else {}
        write_json(point_path(cfg, method, seed, m), {
            "method": method, "seed": seed, "split": cfg.split, "step": m, "train_cpu_s": res.cpu_seconds,
            "train_wall_s": res.seconds, "eval_wall_s": time.perf_counter() - t0, "mse": last.get("mse"),
            "model": res.policy.cfg.to_dict(), "train": tc.to_dict(), "eval": rep.to_json(),
        })
        s = rep.group_summary()
        log.info("%s s%d step %d: %s (%.2f CPU-h of training)", method, seed, m,
                 ", ".join(f"{g} {100 * v['rate']:.1f}%" for g, v in s.items()), res.cpu_seconds / 3600)
        evaluate_variants(cfg, method, seed, m, ckpt)
    return {"method": method, "seed": seed, "points": len(todo)}


# ---------------------------------------------------------------------------- the table and the plot
def _episodes(point: dict) -> dict[tuple[str, int], bool]:
    """(task, layout seed) -> success, for paired comparisons between points."""
    failed = {(t["task"], sd) for t in point["eval"]["tasks"] for sd in t.get("failed_seeds", [])}
    return {(t["task"], sd): (t["task"], sd) not in failed for t in point["eval"]["tasks"] for sd in t.get("seeds", [])}


def _against_baseline(cfg: CurveConfig, point: dict, method: str, seed: int, step: int, variant: str = "") -> dict | None:
    """This point minus the baseline curve's point of the same method, seed, steps and variant, paired on the
    validation episodes both ran; None without a baseline or without that point."""
    if not cfg.baseline:
        return None
    other = Path(cfg.baseline) / cfg.split / f"{method}-s{seed}" / point_path(cfg, method, seed, step, variant).name
    if not other.exists():
        return None
    a, b = _episodes(point), _episodes(json.loads(other.read_text()))
    keys = sorted(set(a) & set(b))
    return paired_difference([(a[k], b[k]) for k in keys]) if keys else None


def summarise(cfg: CurveConfig) -> dict[str, Any]:
    rows = []
    for method in cfg.methods:
        for seed in cfg.seeds:
            prev = None
            for m in cfg.milestones:
                p = point_path(cfg, method, seed, m)
                if not p.exists():
                    continue
                d = json.loads(p.read_text())
                s = d["eval"]["summary"]
                row = {"method": method, "seed": seed, "step": m, "train_cpu_h": d["train_cpu_s"] / 3600, "mse": d.get("mse"),
                       **{f"{g}_rate": v["rate"] for g, v in s.items()}, **{f"{g}_n": v["episodes"] for g, v in s.items()},
                       "per_task": {t["task"]: t["successes"] / max(t["episodes"], 1) for t in d["eval"]["tasks"]}}
                if prev is not None:  # paired on the same validation episodes: this point against the one before
                    a, b = _episodes(prev), _episodes(d)
                    keys = sorted(set(a) & set(b))
                    if keys:
                        row["vs_previous"] = paired_difference([(b[k], a[k]) for k in keys])  # this point - the one before
                row["vs_baseline"] = _against_baseline(cfg, d, method, seed, m)
                rows.append(row)
                for name in cfg.variants:  # each variant against the milestone's own evaluation, paired
                    vp = point_path(cfg, method, seed, m, name)
                    if not vp.exists():
                        continue
                    v = json.loads(vp.read_text())
                    vs = v["eval"]["summary"]
                    a, b = _episodes(v), _episodes(d)
                    keys = sorted(set(a) & set(b))
                    rows.append({**{k: row[k] for k in ("method", "seed", "step", "train_cpu_h", "mse")}, "variant": name,
                                 **{f"{g}_rate": x["rate"] for g, x in vs.items()}, **{f"{g}_n": x["episodes"] for g, x in vs.items()},
                                 "per_task": {t["task"]: t["successes"] / max(t["episodes"], 1) for t in v["eval"]["tasks"]},
                                 "vs_base": paired_difference([(a[k], b[k]) for k in keys]),
                                 "vs_baseline": _against_baseline(cfg, v, method, seed, m, name)})
                prev = d
    out = {"split": cfg.split, "milestones": list(cfg.milestones), "train": cfg.train, "model": cfg.model,
           "demos_per_task": cfg.demos_per_task, "baseline": cfg.baseline, "val_episodes": cfg.val_episodes, "rows": rows}
    root = cfg.result_root
    write_json(root / "curve.json", out)
    (root / "curve.md").write_text(to_markdown(out))
    if rows:
        plot(out, root / "curve.png")
    return out


def to_markdown(s: dict) -> str:
    lines = [f"# Learning curve, {s['split']} (validation seeds, {s['val_episodes']} episodes per task)", "",
             f"Recipe: `{json.dumps(s['train'])}`, model overrides `{json.dumps(s['model'])}`.", "",
             "Rows with a variant are the same checkpoint at an inference-time setting; their last column is against the "
             "milestone's own row (paired on the same episodes), the others' against the previous milestone."]
    base = s.get("baseline")
    if base:
        lines += [f"Against baseline: this row minus the same method, steps and variant of the curve in `{base}`, paired on "
                  "the same validation episodes."]
    lines += ["", "| method | seed | steps | variant | train CPU-h | final mse | seen | unseen | all | paired difference | "
              + ("against baseline | " if base else "") + "per task |",
              "|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if base else "")]
    for r in s["rows"]:
        vs = paired_text(r.get("vs_base") if "variant" in r else r.get("vs_previous"))
        if base:
            vs += " | " + (paired_text(r["vs_baseline"]) if r.get("vs_baseline") else "-")
        per = ", ".join(f"{t} {100 * v:.0f}%" for t, v in r["per_task"].items())
        mse = f"{r['mse']:.5f}" if r.get("mse") is not None else "-"
        lines.append(f"| {r['method']} | {r['seed']} | {r['step']} | {r.get('variant', '-')} | {r['train_cpu_h']:.2f} | {mse} | "
                     f"{100 * r.get('seen_rate', 0):.1f}% | {100 * r.get('unseen_rate', 0):.1f}% | {100 * r['all_rate']:.1f}% | {vs} | {per} |")
    return "\n".join(lines) + "\n"


def plot(s: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for (method, seed, variant) in sorted({(r["method"], r["seed"], r.get("variant", "")) for r in s["rows"]}):
        rs = [r for r in s["rows"] if (r["method"], r["seed"], r.get("variant", "")) == (method, seed, variant)]
        for group, style in (("seen", "-"), ("unseen", "--")):
            if f"{group}_rate" not in rs[0]:
                continue
            y = [100 * r[f"{group}_rate"] for r in rs]
            label = f"{method} s{seed} {variant + ' ' if variant else ''}{group}"
            axes[0].plot([r["step"] for r in rs], y, style, marker="o", label=label)
            axes[1].plot([r["train_cpu_h"] for r in rs], y, style, marker="o", label=label)
    axes[0].set_xscale("log")
    axes[0].set_xlabel("training steps")
    axes[1].set_xlabel("training CPU-hours")
    axes[0].set_ylabel("success on validation seeds (%)")
    for ax in axes:
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.suptitle(f"Learning curve, {s['split']}")
    return save_figure(fig, path)


# ---------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="skillmemo-study curve", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_flags(ap, CurveConfig)
    return ap


def collect(cfg: CurveConfig) -> None:
    from skillmemo.sim_bridge.collect import collect_demos
    from skillmemo.sim_bridge.tasks import get_split

    d = Path(cfg.out) / "demos" / cfg.split
    marker = d / "collect.json"
    # always asked: the files of this request are kept, another request's (demos per task, dart, detour) refused by name
    stats = collect_demos(list(get_split(cfg.split).train), cfg.demos_per_task, d, progress=True, workers=cfg.workers,
                          dart=cfg.dart, detour=cfg.detour)
    if marker.exists() and len(stats.reused) == len(stats.kept):  # nothing recorded now: the marker stands
        return
    write_json(marker, {"kept": stats.kept, "attempts": stats.attempts, "steps": stats.steps, "wall_time": stats.wall_time})


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    from skillmemo.sim_bridge.workers import spawn_pool

    args, cfg = parse_study(build_parser(), CurveConfig, argv)
    if cfg is None:
        return 2
    if cfg.report_only:
        print(to_markdown(summarise(cfg)))
        return 0
    collect(cfg)
    jobs = [{"cfg": cfg.to_dict(), "method": m, "seed": s} for s in cfg.seeds for m in cfg.methods]
    fn = run_variants if cfg.eval_only else run_curve
    if cfg.workers > 1 and len(jobs) > 1:
        with spawn_pool(min(cfg.workers, len(jobs))) as pool:
            for r in tqdm(pool.imap_unordered(fn, jobs), total=len(jobs), desc="curve", unit="run"):
                log.info("%s s%d: %d new point(s)", r["method"], r["seed"], r["points"])
                summarise(cfg)
    else:
        for j in jobs:
            fn(j)
            summarise(cfg)
    print(to_markdown(summarise(cfg)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
