"""Does a memory that fills itself with the robot's own successes pay?  Self-filling against frozen memory and none.

    skillmemo-study selffill                      # regent-goal-m seed 0 of the objective study, 2 held-out pairs
    skillmemo-study selffill --episodes 20 --out results/selffill-small

The design card's own use case: robots fill a lifelong memory with their own successful episodes,
so closed-loop retrieval finds close neighbours instead of the demo states it was built from.
One retrieval-conditioned checkpoint (``regent-goal-m``: the denoiser reads the R nearest action
chunks, ``policy_client.action_memory``), three arms, the same sequence of episodes in each::

    episode i:   pair  pairs[i % P],   seed  val seed (seed_offset + i // P)      (P = len(pairs))

    off           no memory: the retrieval channels are zero (as in training for the dropped share)
    frozen        the bank of the training demos (one entry per demo step, goal key), never changed
    self-filling  the same bank at the start; after each successful episode its steps are added by
                  the bank's own builder (``ActionMemory.from_episodes`` then ``extend``), so episode
                  i sees every success of episodes 0 .. i-1

Episodes run one after another on one env per pair (``TabletopEnv.reset(seed)`` does not depend on
what ran before), with the same sampling-noise seed, so the arms are paired on (pair, seed).  Per
episode it records the outcome, the mean top-1 similarity of its chunks, and (self-filling) the
share of chunks whose top-1 neighbour is one of the robot's own entries.  The summary pairs the
arms over all episodes and over the last third (where the filled memory is fullest), and plots the
success, the similarity and the own share in windows of episodes.

The arms run in lockstep, ``--block`` episodes each in turn, so a run cut short leaves them at the same n.
Resumable: each arm's result file (``OUT/arms/<arm>.json``) is rewritten every ``--block`` episodes;
the self-filling arm's added entries are kept in ``WORK/selffill/<name>-added.npz`` (not results).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skillmemo.protocol.config import Config, add_config_flags, config_error, opt

from . import fewshot
from ..common import parse_study, save_figure, write_json
from ..stats import paired_text

log = logging.getLogger("skillmemo.selffill")

ARMS = ("self-filling", "frozen", "off")


@dataclass
class SelfFillConfig(Config):
    """The run; every field is a flag of ``skillmemo-study selffill``."""

    ckpt: str = opt("runs/objective/ckpt/regent-goal-m-s0.pt", "a retrieval-conditioned checkpoint (ModelConfig.retrieval_cond > 0)")
    demos: str = opt("runs/objective/demos-train", "the demos the frozen bank (and the self-filling bank's start) is built from")
    work: str = opt("runs/selffill", "where the self-filling arm's added entries are kept (resume state, not results)")
    out: str = opt("results/selffill", "arm result files, summary.json, summary.md and selffill.png")
    pairs: tuple = opt(fewshot.HELD[:2], "tabletop pairs, alternated episode by episode", of="str", min_len=1)
    episodes: int = opt(120, "episodes per pair per arm, in sequence", min=1)
    seed_offset: int = opt(0, "offset into the val seed range", min=0)
    seed: int = opt(0, "sampling-noise seed (the same in every arm)", min=0)
    arms: tuple = opt(ARMS, "arms to run, in this order", of="str", min_len=1)
    block: int = opt(20, "episodes between result writes (the resume points)", min=1)
    max_steps: int = opt(None, "control steps per episode (default: the tabletop's)", kind="int", min=1)

    def __post_init__(self):
        super().__post_init__()
        bad = [a for a in self.arms if a not in ARMS]
        if bad:
            raise config_error(self, "arms", f"names {bad[0]!r}, not one of {ARMS}")
        if not Path(self.ckpt).is_file():
            raise config_error(self, "ckpt", "is not a file (train it: skillmemo-study objective --stage train)")
        if not Path(self.demos).is_dir():
            raise config_error(self, "demos", "is not a directory of demos")
        from skillmemo.sim_bridge.tasks import parse_task

        for p in self.pairs:
            try:
                parse_task(p)
            except ValueError as e:
                raise config_error(self, "pairs", f"names {p!r}: {e}") from None


def schedule(cfg: SelfFillConfig) -> list[tuple[str, int]]:
    """(pair, val seed) of every episode, in run order."""
    from skillmemo.sim_bridge.tasks import seeds_for

    seeds = seeds_for("val", cfg.episodes, cfg.seed_offset)
    return [(cfg.pairs[i % len(cfg.pairs)], seeds[i // len(cfg.pairs)]) for i in range(cfg.episodes * len(cfg.pairs))]


def _added_path(cfg: SelfFillConfig) -> Path:
    return Path(cfg.work) / f"{Path(cfg.out).name}-added.npz"


def run_arm(cfg: SelfFillConfig, arm: str, until: int | None = None) -> dict:
    """Run (or resume) one arm up to episode ``until`` (default: all); returns its result (also
    written to ``OUT/arms/<arm>.json``)."""
    import torch
    from tqdm import tqdm

    from skillmemo.policy_client.action_memory import ActionMemory, FewShotPolicy, Mechanism
    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.protocol.rollout import run_episode
    from skillmemo.sim_bridge.env import TabletopEnv

    path = Path(cfg.out) / "arms" / f"{arm}.json"
    sched = schedule(cfg)
    res = json.loads(path.read_text()) if path.exists() else {"arm": arm, "episodes": []}
    done = len(res["episodes"])
    stop = len(sched) if until is None else min(until, len(sched))
    if done >= stop:
        return res
    torch.set_num_threads(1)
    policy = load_checkpoint(cfg.ckpt)[0]
    if policy.cfg.retrieval_cond == 0:
        raise ValueError(f"SelfFillConfig.ckpt={cfg.ckpt!r} is not retrieval-conditioned (ModelConfig.retrieval_cond = 0)")
    dims = fewshot.goal_dims()
    mem = None
    if arm != "off":
        mem = ActionMemory.from_episodes(policy, cfg.demos, key="goal", dims=dims)
    m0 = len(mem) if mem is not None else 0
    added, src = None, np.zeros(0, np.int64)  # the robot's own entries, and the episode each came from
    if arm == "self-filling" and done and _added_path(cfg).exists():
        z = np.load(_added_path(cfg))
        keep = z["source"] < done  # entries of episodes the result file has (the npz is written first)
        if keep.any():
            added = ActionMemory("goal", z["keys"][keep], z["values"][keep], z["tokens"][keep], z["episode"][keep], dims)
            src = np.asarray(z["source"][keep], np.int64)
            mem = mem.extend(added)
    res.update({"ckpt": cfg.ckpt, "bank_start_entries": m0, "pairs": list(cfg.pairs), "seed": cfg.seed,
                "seed_offset": cfg.seed_offset})
    fp = FewShotPolicy(policy, mem, Mechanism(conditioned=True), seed=cfg.seed)
    envs = {p: TabletopEnv(task=p, **({"max_steps": cfg.max_steps} if cfg.max_steps else {})) for p in cfg.pairs}
    t0 = time.perf_counter() - res.get("wall_seconds", 0.0)
    try:
        bar = tqdm(range(done, stop), desc=arm, unit="ep", initial=done, total=len(sched))
        for i in bar:
            pair, seed = sched[i]
            n0 = len(fp.similarities)
            r = run_episode(envs[pair], fp, seed, policy_name=f"{arm} s{cfg.seed}")
            sims = np.asarray(fp.similarities[n0:], np.float64)
            top1 = np.asarray(fp.top1[n0:], np.int64)
            res["episodes"].append({"i": i, "pair": pair, "seed": int(seed), "success": bool(r.success), "steps": int(r.steps),
                                    "top1_similarity": float(np.nanmean(sims)) if np.isfinite(sims).any() else None,
                                    "own_top1_share": float((top1 >= m0).mean()) if arm == "self-filling" and len(top1) else None,
                                    "bank_entries": len(fp.memory) if fp.memory is not None else 0})
            if arm == "self-filling" and r.success:
                new = ActionMemory.from_episodes(policy, [r.episode], key="goal", dims=dims)
                fp.memory = fp.memory.extend(new)
                added = new if added is None else added.extend(new)
                src = np.concatenate([src, np.full(len(new), i, np.int64)])
            if (i + 1) % cfg.block == 0 or i + 1 == stop:
                if added is not None:
                    _save_added(_added_path(cfg), added, src)
                res["wall_seconds"] = time.perf_counter() - t0
                write_json(path, res)
                ok = sum(e["success"] for e in res["episodes"])
                bar.set_postfix(success=f"{ok}/{len(res['episodes'])}", bank=res["episodes"][-1]["bank_entries"])
    finally:
        for e in envs.values():
            e.close()
    return res


def _save_added(path: Path, mem, source: np.ndarray) -> None:
    import os

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + f".tmp-{os.getpid()}.npz")
    np.savez(tmp, keys=mem.keys, values=mem.values, tokens=mem.tokens, episode=mem.episode, source=source)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------- summary
def summarise(cfg: SelfFillConfig) -> dict:
    """Paired comparisons (all episodes, last third), rates and windows, from the arm files on disk."""
    from ..stats import paired_difference, wilson_interval

    arms = {}
    for a in ARMS:
        p = Path(cfg.out) / "arms" / f"{a}.json"
        if p.exists():
            arms[a] = {(e["pair"], e["seed"]): e for e in json.loads(p.read_text())["episodes"]}
    order = {(p, s): i for i, (p, s) in enumerate(schedule(cfg))}
    total = len(order)
    rates = {}
    for a, eps in arms.items():
        k = sum(e["success"] for e in eps.values())
        sims = [e["top1_similarity"] for e in eps.values() if e["top1_similarity"] is not None]
        own = [e["own_top1_share"] for e in eps.values() if e["own_top1_share"] is not None]
        rates[a] = {"n": len(eps), "success": k / len(eps) if eps else None, "ci": list(wilson_interval(k, len(eps))) if eps else None,
                    "top1_similarity": float(np.mean(sims)) if sims else None, "own_top1_share": float(np.mean(own)) if own else None}
    comps = {}
    for a, b in (("self-filling", "frozen"), ("self-filling", "off"), ("frozen", "off")):
        if a in arms and b in arms:
            keys = sorted(set(arms[a]) & set(arms[b]), key=order.get)
            last = [k for k in keys if order[k] >= 2 * total // 3]
            comps[f"{a} - {b}"] = {"all": paired_difference([(arms[a][k]["success"], arms[b][k]["success"]) for k in keys]),
                                   "last_third": paired_difference([(arms[a][k]["success"], arms[b][k]["success"]) for k in last])}
    win = max(total // 6, 1)
    windows = {a: [_window(eps, order, lo, min(lo + win, total)) for lo in range(0, total, win)] for a, eps in arms.items()}
    s = {"config": cfg.to_dict(), "episodes_per_arm": total, "rates": rates, "comparisons": comps,
         "window_episodes": win, "windows": windows}
    write_json(Path(cfg.out) / "summary.json", s)
    (Path(cfg.out) / "summary.md").write_text(to_markdown(s))
    plot(s, Path(cfg.out) / "selffill.png")
    return s


def _window(eps: dict, order: dict, lo: int, hi: int) -> dict:
    es = [e for k, e in eps.items() if lo <= order[k] < hi]
    sims = [e["top1_similarity"] for e in es if e["top1_similarity"] is not None]
    own = [e["own_top1_share"] for e in es if e["own_top1_share"] is not None]
    return {"lo": lo, "hi": hi, "n": len(es), "success": sum(e["success"] for e in es) / len(es) if es else None,
            "top1_similarity": float(np.mean(sims)) if sims else None, "own_top1_share": float(np.mean(own)) if own else None}


def to_markdown(s: dict) -> str:
    c = s["config"]
    lines = [f"# Self-filling memory: {', '.join(c['pairs'])}, {s['episodes_per_arm']} sequential episodes per arm, "
             f"val seeds from {c['seed_offset']}, checkpoint {c['ckpt']}", "",
             "| arm | n | success [95%] | mean top-1 similarity | own top-1 share |", "|---|---|---|---|---|"]
    for a, r in s["rates"].items():
        f = (lambda x: "-" if x is None else f"{x:.3f}")
        lines.append(f"| {a} | {r['n']} | {100 * r['success']:.1f}% [{100 * r['ci'][0]:.1f}, {100 * r['ci'][1]:.1f}] | "
                     f"{f(r['top1_similarity'])} | {f(r['own_top1_share'])} |")
    lines += ["", "| paired, A - B (points) | all episodes | last third |", "|---|---|---|"]
    for k, v in s["comparisons"].items():
        lines.append(f"| {k} | {paired_text(v['all'])} | {paired_text(v['last_third'])} |")
    lines += ["", f"Windows of {s['window_episodes']} episodes (success, top-1 similarity, own share):", ""]
    for a, ws in s["windows"].items():
        lines.append(f"- {a}: " + "; ".join(
            f"{w['lo']}-{w['hi']}: {100 * w['success']:.0f}%" + (f", sim {w['top1_similarity']:.2f}" if w["top1_similarity"] is not None else "")
            + (f", own {w['own_top1_share']:.2f}" if w["own_top1_share"] is not None else "") for w in ws if w["n"]))
    return "\n".join(lines) + "\n"


def plot(s: dict, path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not s["windows"]:
        return None
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for a, ws in s["windows"].items():
        ws = [w for w in ws if w["n"]]
        x = [(w["lo"] + w["hi"]) / 2 for w in ws]
        axes[0].plot(x, [100 * w["success"] for w in ws], "o-", label=a)
        if any(w["top1_similarity"] is not None for w in ws):
            axes[1].plot(x, [w["top1_similarity"] for w in ws], "o-", label=a)
        if any(w["own_top1_share"] is not None for w in ws):
            axes[2].plot(x, [w["own_top1_share"] for w in ws], "o-", label=a)
    for ax, t in zip(axes, ("success (%)", "mean top-1 similarity", "share of chunks whose top-1 is the robot's own")):
        ax.set_title(t, fontsize=9)
        ax.set_xlabel(f"episode (window of {s['window_episodes']})")
    axes[0].legend(fontsize=8)
    return save_figure(fig, path)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="skillmemo-study selffill", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_flags(ap, SelfFillConfig)
    return ap


def main(argv: list[str] | None = None) -> int:
    args, cfg = parse_study(build_parser(), SelfFillConfig, argv)
    if cfg is None:
        return 2
    t0 = time.perf_counter()
    total = len(schedule(cfg))
    for hi in range(cfg.block, total + cfg.block, cfg.block):  # the arms in lockstep, block by block: a run cut
        for a in cfg.arms:                                    # short leaves every arm at the same n
            run_arm(cfg, a, until=hi)
        summarise(cfg)
    print(to_markdown(summarise(cfg)))
    log.info("done in %.0fs", time.perf_counter() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
