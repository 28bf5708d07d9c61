"""Is retrieval-conditioned training a better objective? ``regent-goal-m`` with memory OFF against ``base-m``.

    skillmemo-study objective --stage train --work runs/objective      # checkpoints
    skillmemo-study objective --stage eval --work runs/objective --out results/objective
    skillmemo-study objective --stage report --out results/objective

Resumable: a checkpoint or a block result that exists is kept.  ``train`` and ``eval`` may run at
the same time (eval waits for the checkpoint it needs, in the priority order below).

Data and pairs are ``study/research/fewshot.py``'s: training demos of ``all_pairs`` minus the four held-out
pairs ``HELD`` (30 per pair), evaluated on the held-out pairs only, TEST seeds from
``--seed-offset`` (default 1000: seeds neither the few-shot study nor its checks used).  Every
arm runs with memory off; ``regent-goal-m``'s retrieval channels are all zeros then, as they are in
training for the ``retrieval_drop`` share of the samples.

Arms (each trained once per training seed, one thread)::

    base-m                 the medium EGTS policy, default objective, 3000 steps
    regent-goal-m          the same size, retrieval-conditioned denoiser (2 chunks, goal key, drop 0.2), 3000 steps
    regent-goal-m-drop1    control: retrieval_drop 1.0, the extra channels are always zero while training.  This is
                           also "base-m with the same extra input channels zeroed": the same architecture, never fed
    base-m-2x              control: base-m trained 6000 steps (does the objective only speed learning up?)
    regent-goal-m-random   control: a random step of each pool episode instead of its nearest (does retrieval matter?)
    regent-goal-m-2x       control: regent-goal-m trained 6000 steps, against base-m-2x (does the objective still help
                           once base-m is trained long enough?)
    base-m-recipe          base-m on the converged recipe (``study.experiment.RECIPE``: lr 1e-3 constant after a
    regent-goal-m-recipe   500-step warm-up, Diffusion Policy's EMA, compiled; 12000 steps): the same question asked of
                           policies that finished learning (``--arms base-m-recipe,regent-goal-m-recipe``)

Episodes run in blocks of ``--block`` per pair.  The order is the core comparison (base-m and
regent-goal-m, all training seeds) block by block up to ``--blocks``, then the controls in the
order above, so a run cut short leaves every arm it reached at the same n.  Paired on
(training seed, pair, test seed); pooled over training seeds (``study/stats.py``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from skillmemo.protocol.config import Config, add_config_flags, config_error, opt

from . import fewshot
from ..experiment import RECIPE
from ..common import parse_study, save_figure, write_json
from ..stats import paired_text

log = logging.getLogger("skillmemo.fewshot_objective")

CORE = ("base-m", "regent-goal-m")
CONTROLS = ("regent-goal-m-drop1", "base-m-2x", "regent-goal-m-random", "regent-goal-m-2x")
RECIPE_CORE = ("base-m-recipe", "regent-goal-m-recipe")  # the core pair on the converged recipe, also run block by block
RECIPE_STEPS = 12000
RECIPE_TRAIN = {**RECIPE, "steps": RECIPE_STEPS, "checkpoint_every": 1000}
# arm: (fewshot.MODELS entry it starts from, TrainConfig fields on top)
ARMS: dict[str, tuple[str, dict]] = {
    "base-m": ("base-m", {}),
    "regent-goal-m": ("regent-goal-m", {}),
    "regent-goal-m-drop1": ("regent-goal-m", {"retrieval_drop": 1.0}),
    "base-m-2x": ("base-m", {"steps": 6000}),
    "regent-goal-m-random": ("regent-goal-m", {"retrieval_neighbours": "random"}),
    "regent-goal-m-2x": ("regent-goal-m", {"steps": 6000}),
    "base-m-recipe": ("base-m", RECIPE_TRAIN),
    "regent-goal-m-recipe": ("regent-goal-m", RECIPE_TRAIN),
}
FACTORY = "skillmemo.study.research.fewshot_objective:arm_policy"


@dataclass
class ObjectiveStudyConfig(Config):
    """The run's scale; every field is a flag of ``skillmemo-study objective``."""

    arms: tuple = opt(CORE + CONTROLS, "arms, in priority order after the core pairs (module docstring)", of="str", min_len=1)
    seeds: tuple = opt((0, 1, 2), "training seeds", of="int", min=0, min_len=1)
    pairs: tuple = opt(fewshot.HELD, "held-out pairs evaluated (of study.fewshot.HELD)", of="str", min_len=1)
    block: int = opt(25, "episodes per pair in one result block", min=1)
    blocks: int = opt(4, "blocks per (arm, seed): episodes per pair = block * blocks", min=1)
    seed_offset: int = opt(1000, "offset into the TEST seed range", min=0)
    control_blocks: int = opt(None, "blocks per control arm (default: blocks)", kind="int", min=1)
    force_steps: int = opt(None, "train every arm this many steps (tiny test runs)", kind="int", min=1)
    workers: int = opt(1, "evaluation processes", min=1)
    wait_seconds: float = opt(3600.0, "eval: how long to wait for a checkpoint that train has not written yet", min=0.0)

    def __post_init__(self):
        super().__post_init__()
        bad = [a for a in self.arms if a not in ARMS]
        if bad:
            raise config_error(self, "arms", f"names {bad[0]!r}, not one of {tuple(ARMS)}")
        bad = [p for p in self.pairs if p not in fewshot.HELD]
        if bad:
            raise config_error(self, "pairs", f"names {bad[0]!r}, not a held-out pair {fewshot.HELD}")


def ckpt_path(work: Path, arm: str, seed: int) -> Path:
    return work / "ckpt" / f"{arm}-s{seed}.pt"


def train_arm(work: Path, arm: str, seed: int, force_steps: int | None = None) -> Path:
    """The checkpoint of ``arm`` for training ``seed``, trained if missing (one thread)."""
    from .prechecks import train_checkpoint

    ckpt = ckpt_path(work, arm, seed)
    if ckpt.exists():
        return ckpt
    base, extra = ARMS[arm]
    model, tr, _ = fewshot.MODELS[base]
    tr = {**tr, **extra}
    tr = {**tr, "retrieval_dims": fewshot.goal_dims()} if tr.get("retrieval_dims") == "goal" else tr
    if force_steps is not None:
        tr = {**tr, "steps": force_steps}
    return train_checkpoint(ckpt, f"{arm} seed {seed}", work / "demos-train", {**fewshot.SMALL, **model}, tr, 3000, seed)


def arm_policy(ckpt: str, seed: int = 0):
    """The memory-off policy of one checkpoint, built in each evaluation worker (``PolicySpec`` factory).

    A retrieval-conditioned model gets an empty memory (zero retrieval channels); a plain one runs alone.

    Example::

        pol = arm_policy("runs/objective/ckpt/regent-goal-m-s0.pt")
    """
    import torch

    from skillmemo.policy_client.action_memory import FewShotPolicy, Mechanism
    from skillmemo.policy_client.checkpoint import load_checkpoint

    torch.set_num_threads(1)
    policy = load_checkpoint(ckpt)[0]
    return FewShotPolicy(policy, None, Mechanism(conditioned=policy.cfg.retrieval_cond > 0), seed=seed)


def schedule(cfg: ObjectiveStudyConfig) -> list[tuple[str, int, int]]:
    """(arm, seed, block) in run order: the core pairs block by block over seeds, then each control."""
    core = [a for a in cfg.arms if a in CORE + RECIPE_CORE]
    ctrl = [a for a in cfg.arms if a not in CORE + RECIPE_CORE]
    out = [(a, s, b) for b in range(cfg.blocks) for s in cfg.seeds for a in core]
    nb = cfg.control_blocks or cfg.blocks
    out += [(a, s, b) for a in ctrl for b in range(nb) for s in cfg.seeds]
    return out


def block_path(out: Path, arm: str, seed: int, block: int) -> Path:
    return out / "blocks" / f"{arm}-s{seed}-b{block}.json"


def run_block(cfg: ObjectiveStudyConfig, work: Path, out: Path, arm: str, seed: int, block: int) -> dict:
    from skillmemo.sim_bridge.evaluate import PolicySpec, evaluate
    from skillmemo.sim_bridge.tasks import parse_task

    path = block_path(out, arm, seed, block)
    if path.exists():
        return json.loads(path.read_text())
    ck = ckpt_path(work, arm, seed)
    if not ck.exists():
        raise FileNotFoundError(f"{ck} does not exist: run --stage train first")
    off = cfg.seed_offset + block * cfg.block
    t0 = time.perf_counter()
    rep = evaluate(PolicySpec(FACTORY, {"ckpt": str(ck), "seed": seed}), [parse_task(p) for p in cfg.pairs],
                   episodes=cfg.block, seeds="test", seed_offset=off, policy_name=f"{arm} s{seed} b{block}",
                   progress=True, workers=cfg.workers)
    res = {"arm": arm, "seed": seed, "block": block, "seed_offset": off, "episodes_per_pair": cfg.block,
           "outcomes": {t.task: {str(s): bool(v) for s, v in t.outcomes().items()} for t in rep.tasks},
           "wall_seconds": time.perf_counter() - t0}
    write_json(path, res)
    n = sum(len(v) for v in res["outcomes"].values())
    log.info("%s: %d/%d in %.0fs", path.stem, sum(sum(v.values()) for v in res["outcomes"].values()), n, res["wall_seconds"])
    return res


def eval_all(cfg: ObjectiveStudyConfig, work: Path, out: Path) -> None:
    """Every block of the schedule: the first one not done whose checkpoint exists, until none is left
    (waiting up to ``wait_seconds`` for train to write the next checkpoint)."""
    todo = [x for x in schedule(cfg) if not block_path(out, *x).exists()]
    t_wait = time.monotonic()
    while todo:
        ready = [x for x in todo if ckpt_path(work, x[0], x[1]).exists()]
        if not ready:
            if time.monotonic() - t_wait > cfg.wait_seconds:
                raise TimeoutError(f"no checkpoint of {sorted({(a, s) for a, s, _ in todo})} appeared within "
                                   f"wait_seconds={cfg.wait_seconds}: run --stage train")
            time.sleep(10)
            continue
        todo.remove(ready[0])
        if not claim(block_path(out, *ready[0])):  # another eval process runs it
            continue
        try:
            run_block(cfg, work, out, *ready[0])
        finally:
            block_path(out, *ready[0]).with_suffix(".claim").unlink(missing_ok=True)
        summarise(out)
        t_wait = time.monotonic()


def claim(path: Path) -> bool:
    """Take ``path``'s block for this process (a ``.claim`` file holding the pid, created exclusively),
    so several eval processes share one schedule; a claim whose process is gone is taken over."""
    import os

    c = path.with_suffix(".claim")
    c.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(2):
        try:
            fd = os.open(c, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                pid = int(c.read_text() or 0)
                os.kill(pid, 0)
                return False  # alive
            except (ValueError, ProcessLookupError, FileNotFoundError):
                c.unlink(missing_ok=True)  # stale: its process is gone
                continue
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        if path.exists():  # another process finished it before this one looked: leave no claim behind
            c.unlink(missing_ok=True)
            return False
        return True
    return False


# ---------------------------------------------------------------------------- report
def load_outcomes(out: Path) -> dict:
    """arm -> {(seed, pair, test seed): success} over every block on disk."""
    res: dict = {}
    for p in sorted((out / "blocks").glob("*.json")):
        r = json.loads(p.read_text())
        d = res.setdefault(r["arm"], {})
        for pair, o in r["outcomes"].items():
            for s, v in o.items():
                d[(r["seed"], pair, int(s))] = bool(v)
    return res


def compare(a: dict, b: dict) -> dict:
    """A - B paired over the keys both have, pooled and per training seed."""
    from ..stats import paired_difference

    keys = sorted(set(a) & set(b))
    pooled = paired_difference([(a[k], b[k]) for k in keys])
    per_seed = {}
    for s in sorted({k[0] for k in keys}):
        ks = [k for k in keys if k[0] == s]
        per_seed[str(s)] = paired_difference([(a[k], b[k]) for k in ks])
    return {"pooled": pooled, "per_seed": per_seed,
            "per_pair_n": {p: sum(1 for k in keys if k[1] == p) for p in sorted({k[1] for k in keys})}}


def summarise(out: Path) -> dict:
    arms = load_outcomes(out)
    rates = {a: {"n": len(d), "success": sum(d.values()) / len(d) if d else None,
                 "per_seed": {str(s): [sum(v for k, v in d.items() if k[0] == s), sum(1 for k in d if k[0] == s)]
                              for s in sorted({k[0] for k in d})}}
             for a, d in arms.items()}
    comps = {}
    if "base-m" in arms:
        for a in arms:
            if a != "base-m":
                comps[f"{a} - base-m"] = compare(arms[a], arms["base-m"])
    if "regent-goal-m" in arms:
        for a in ("regent-goal-m-drop1", "regent-goal-m-random", "base-m-2x"):
            if a in arms:
                comps[f"regent-goal-m - {a}"] = compare(arms["regent-goal-m"], arms[a])
    if "regent-goal-m-2x" in arms and "base-m-2x" in arms:  # the objective at the longer budget
        comps["regent-goal-m-2x - base-m-2x"] = compare(arms["regent-goal-m-2x"], arms["base-m-2x"])
    if all(a in arms for a in RECIPE_CORE):  # the objective on the converged recipe
        comps["regent-goal-m-recipe - base-m-recipe"] = compare(arms["regent-goal-m-recipe"], arms["base-m-recipe"])
    verdict = None
    for name in ("regent-goal-m - base-m", "regent-goal-m-recipe - base-m-recipe"):  # the first core pair on disk
        core = comps.get(name, {}).get("pooled")
        if core and core["n"]:
            holds = core["diff"] >= 0.10 and core["ci"][0] > 0
            verdict = {"bar": "+10 points or more with the pooled paired interval above zero", "holds": holds,
                       "diff": core["diff"], "ci": core["ci"], "n": core["n"], "comparison": name}
            break
    s = {"rates": rates, "comparisons": comps, "verdict": verdict}
    write_json(out / "summary.json", s)
    (out / "summary.md").write_text(to_markdown(s))
    plot(s, out / "objective.png")
    return s


def to_markdown(s: dict) -> str:
    lines = ["| arm (memory off) | n | success | per training seed |", "|---|---|---|---|"]
    for a, r in s["rates"].items():
        ps = ", ".join(f"s{k}: {x}/{n}" for k, (x, n) in r["per_seed"].items())
        lines.append(f"| {a} | {r['n']} | {100 * r['success']:.1f}% | {ps} |")
    lines += ["", "| paired, A - B (points) | pooled [95%] | per training seed |", "|---|---|---|"]
    for name, c in s["comparisons"].items():
        lines.append(f"| {name} | {paired_text(c['pooled'])} | " + "; ".join(f"s{k}: {paired_text(v)}" for k, v in c["per_seed"].items()) + " |")
    v = s["verdict"]
    if v:
        lines += ["", f"Bar ({v['bar']}): {'HOLDS' if v['holds'] else 'does not hold'} "
                  f"({100 * v['diff']:+.1f} [{100 * v['ci'][0]:+.1f}, {100 * v['ci'][1]:+.1f}], n = {v['n']})."]
    return "\n".join(lines) + "\n"


def plot(s: dict, path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    comps = [(k, c["pooled"]) for k, c in s["comparisons"].items() if c["pooled"]["n"]]
    if not comps:
        return None
    fig, ax = plt.subplots(figsize=(7, 0.6 * len(comps) + 1.2))
    for i, (k, d) in enumerate(comps):
        ax.errorbar(100 * d["diff"], i, xerr=[[100 * (d["diff"] - d["ci"][0])], [100 * (d["ci"][1] - d["diff"])]], fmt="o",
                    capsize=4, color="C0")
    ax.axvline(0, color="k", lw=0.8)
    ax.axvline(10, color="C3", lw=0.8, ls="--", label="+10-point bar")
    ax.set_yticks(range(len(comps)), [f"{k} (n={d['n']})" for k, d in comps])
    ax.set_xlabel("paired success difference, points (95% Newcombe)")
    ax.legend(loc="lower right", fontsize=8)
    return save_figure(fig, path)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="skillmemo-study objective", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stage", choices=("train", "eval", "report"), required=True)
    ap.add_argument("--work", default="runs/objective", help="demos and checkpoints (default runs/objective)")
    ap.add_argument("--out", default="results/objective", help="block results and the summary (default results/objective)")
    add_config_flags(ap, ObjectiveStudyConfig)
    return ap


def main(argv: list[str] | None = None) -> int:
    args, cfg = parse_study(build_parser(), ObjectiveStudyConfig, argv)
    if cfg is None:
        return 2
    work, out = Path(args.work), Path(args.out)
    if args.stage == "train":
        fewshot.collect(work, only=("train",))
        order = list(dict.fromkeys((a, s) for a, s, _ in schedule(cfg)))
        from tqdm import tqdm

        for a, s in tqdm(order, desc="train", unit="ckpt"):
            t0 = time.perf_counter()
            train_arm(work, a, s, cfg.force_steps)
            log.info("checkpoint %s seed %d ready (%.0fs)", a, s, time.perf_counter() - t0)
    elif args.stage == "eval":
        eval_all(cfg, work, out)
    print(to_markdown(summarise(out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
