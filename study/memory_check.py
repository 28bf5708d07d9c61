"""Does SkillMemo's memory help MY policy?  One command that measures it on your env, demos and checkpoint.

    skillmemo-study memory-check --ckpt runs/egts.pt --demos demos/train --out runs/memcheck
    skillmemo-study memory-check --env-factory my_pkg.envs:make_env --env-args '{"n_targets": 3}' \\
        --ckpt p.pt --demos demos --episodes 50 --out runs/memcheck

It runs, in order:

1. **Pre-checks P0-P3** (``policy_client.diagnostics.precheck``), offline on the demos: learnability,
   routing, is the gate a lever, and the offline memory benefit.
2. **A paired closed-loop evaluation**: the same checkpoint with memory ON (in-process gate memory,
   a bank built from all the demos by policy_client's memory builder) and OFF, on the same tasks and
   the same seeds (episode i of a task uses the same seed in both arms; ``TabletopEnv.reset(seed)``
   does not depend on what ran before), with the same sampling-noise seed.  It also reports the share
   of chunks whose gate memory fused (reliable retrievals) and the retrieval similarity, in closed loop
   against on held-out demo states (the bank of the other demos).
3. **One page**: ``memory_check.md``, ``memory_check.json`` and ``memory_check.png`` in ``--out``, with the
   verdict, read only from the paired 95% interval of memory on minus off:
   - **helps**: the interval lies above zero;
   - **hurts**: it lies below zero;
   - **cannot tell at this n**: it includes zero; the page then gives roughly the n that would tell.

Any environment through the door: ``--env-factory`` is ``package.module:factory`` or an entry point of
group ``skillmemo.envs`` (as in ``skillmemo-sim``); without it, the pybullet tabletop.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from skillmemo.protocol import defaults
from skillmemo.protocol.config import Config, add_config_flags, config_error, opt

from .common import parse_study, save_figure

log = logging.getLogger("skillmemo.memory_check")

FACTORY = "skillmemo.study.memory_check:check_policy"
Z95, Z80 = 1.959963984540054, 0.8416212335729143  # two-sided 95%; one-sided 80% power

# How each figure reads, in general and on a benchmark with one token per task (Meta-World-like: every task
# its own token, nothing composed from seen parts).  Printed on the page.
READING = {
    "P0": ("open-loop action error on held-out demos of the training tasks (lower is better).",
           "the same: how well the policy imitates at all. A memory cannot fix a policy that fails P0."),
    "P1": ("I(top-1 expert; task) / H(task): do the experts split by task? Near 0: experts encode the phase of "
           "an episode, so a retrieved gate is what the router already gives.",
           "the task is the token, so it asks whether experts specialise per task. With one task, H(task) = 0 "
           "and the figure is undefined (reported as 0)."),
    "P2": ("how far the chunk moves when the gate is swapped for another task's, or fused with memory, "
           "against a second noise draw (ratio < 1: the gate is not a lever).",
           "the same; the swap needs at least two tasks."),
    "P3": ("offline memory benefit: open-loop error with memory minus without, paired per episode; passes "
           "when the interval lies below zero. Defined on UNSEEN PAIRS: demos of tasks composed of seen parts "
           "(object -> receptacle), with a bank of all the training demos.",
           "there are no unseen pairs (no task is composed of seen parts), so what is computed instead is P3 on "
           "HELD-OUT demos of the training tasks, with a bank of the other 80%: does memory of other demos of the "
           "same task lower the error? That is memory as a better policy on its own tasks, not composition. "
           "Demos given as --unseen-demos are read as new tasks: a new token the policy never trained on."),
    "closed loop": ("success with memory on minus off, same checkpoint, same seeds: the figure that decides.",
                    "the same."),
    "fused share": ("share of chunks whose retrieval was reliable (similarity above delta), so memory changed the gate.",
                    "the same."),
    "similarity": ("mean similarity of the retrieved entries, in closed loop against on held-out demo states. "
                   "Far below the demo figure: the robot leaves the demos' states and retrieval follows it.",
                   "the same."),
}


@dataclass
class MemoryCheckConfig(Config):
    """The memory check; every field is a flag of ``skillmemo-study memory-check``."""

    ckpt: str = opt("", "the policy checkpoint (an EGTS policy with n_experts >= 2)")
    demos: str = opt("", "demos of the training tasks (a folder of .mcap or one .mcap): the bank and the pre-checks")
    out: str = opt("", "folder for memory_check.md / .json / .png")
    unseen_demos: str = opt("", "optional demos of tasks the policy was not trained on (P3 on unseen pairs)")
    env_factory: str = opt("", "'' = the tabletop; else 'package.module:factory' or an entry point of group skillmemo.envs")
    env_args: dict = opt({}, "keyword arguments of the env factory (JSON), or TabletopConfig fields for the tabletop")
    tasks: tuple = opt((), "tasks to evaluate (default: the demos' tasks)", of="str")
    episodes: int = opt(40, "closed-loop episodes per task per arm", min=1)
    seeds: str = opt("test", "seed range of the closed-loop episodes", choices=("val", "test"))
    seed_offset: int = opt(0, "offset into the seed range", min=0)
    lam: float = opt(defaults.LAM, "lambda of the fusion g' = lam g + (1 - lam) memory", min=0.0, max=1.0)
    delta: float = opt(defaults.DELTA, "reliability threshold: a retrieval fuses only above it", min=-1.0, max=1.0)
    top_n: int = opt(defaults.TOP_N, "entries retrieved per chunk", min=1)
    seed: int = opt(0, "sampling-noise seed of both arms and of the pre-checks' bootstrap", min=0)
    n_boot: int = opt(1000, "bootstrap resamples of the pre-checks", min=100)
    n_sensitivity: int = opt(256, "chunks sampled for P2", min=8)
    min_effect: float = opt(0.05, "when the arms differ by nothing: the interval half-width (points/100) the 'n that "
                            "would tell' aims at", gt=0.0, max=1.0)
    workers: int = opt(1, "evaluation processes", min=1)
    prechecks: bool = opt(True, "run the pre-checks P0-P3")

    def __post_init__(self):
        super().__post_init__()
        for name in ("ckpt", "demos", "out"):
            if not getattr(self, name):
                raise config_error(self, name, "is required")
        for name in ("ckpt", "demos") + (("unseen_demos",) if self.unseen_demos else ()):
            if not Path(getattr(self, name)).exists():
                raise config_error(self, name, "does not exist")


# ---------------------------------------------------------------------------- the arms
def gate_memory(policy, episodes: list, delta: float):
    """An in-process (RAM) LocalMemory with one bank, "fewshot", built from ``episodes`` by
    policy_client's memory builder (segments of L = horizon, the study's layout; capacity twice
    the segments, so nothing is pruned); returns (memory, its MemoryBuildConfig).  The research
    studies (``research/fewshot_study.py``) use it too."""
    from skillmemo.client.factory import open_memory
    from skillmemo.policy_client.config import MemoryBuildConfig
    from skillmemo.policy_client.memory import build_memory

    L = policy.cfg.horizon
    cap = max(1000, 2 * sum(len(e) // L for e in episodes))
    mem = open_memory("local")
    bc = MemoryBuildConfig(bank="fewshot", segment_len=L, capacity=cap, delta=delta)
    build_memory(policy, episodes, mem, bc)
    return mem, bc


def check_policy(ckpt: str, demos: str, memory: bool, lam: float = defaults.LAM, delta: float = defaults.DELTA,
                 top_n: int = defaults.TOP_N, seed: int = 0):
    """One arm's policy, built in each evaluation worker (``PolicySpec`` factory): the checkpoint with
    in-process gate memory from ``demos`` (``memory=True``) or alone.

    Example::

        on = check_policy("runs/egts.pt", "demos/train", memory=True)
    """
    import torch

    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.policy_client.config import FusionConfig
    from skillmemo.policy_client.dataset import load_episodes
    from skillmemo.policy_client.runtime import SkillMemoPolicy


    torch.set_num_threads(1)
    policy = load_checkpoint(ckpt)[0]
    if not memory:
        return SkillMemoPolicy(policy, None, FusionConfig(use_memory=False, seed=seed, report_feedback=False))
    mem, bc = gate_memory(policy, load_episodes(demos), delta)
    cfg = FusionConfig(bank=bc.bank, lam=lam, delta=delta, top_n=top_n, seed=seed, report_feedback=False)
    return SkillMemoPolicy(policy, mem, cfg, owns_memory=True)


def demo_state_retrieval(policy, episodes: list, delta: float, top_n: int) -> dict:
    """Retrieval on held-out demo states: a bank of the other demos (per task the first 80%), queried at
    the chunk starts of the rest, as the closed loop queries: mean similarity of the top_n and the share
    of retrievals above ``delta`` (those would fuse)."""
    import numpy as np
    import torch

    from skillmemo.policy_client.analysis import split_episodes
    from skillmemo.policy_client.diagnostics import chunk_windows


    keep, held = split_episodes(episodes, 0.2)
    mem, bc = gate_memory(policy, keep, delta)
    try:
        obs, tok, _act, _valid, _ep = chunk_windows(held, policy.cfg.obs_steps, policy.cfg.action_steps)  # (C, To, D), (C, K)
        sims, ok = [], []
        with torch.no_grad():
            for s in range(0, len(obs), 256):
                plan = policy.plan(torch.from_numpy(obs[s: s + 256]), torch.from_numpy(tok[s: s + 256]))  # h (b, d)
                for r in mem.retrieve(bc.bank, plan.h.numpy(), top_n, policy.feature_space(), delta):
                    sims.append(float(r.mean_similarity))
                    ok.append(bool(r.reliable))
    finally:
        mem.close()
    return {"chunks": len(sims), "mean_similarity": float(np.mean(sims)) if sims else None,
            "fused_share": float(np.mean(ok)) if ok else None, "bank_demos": len(keep), "query_demos": len(held)}


# ---------------------------------------------------------------------------- the verdict
def verdict_of(paired: dict) -> str:
    """'helps' / 'hurts' / 'cannot tell at this n', from the paired 95% interval only."""
    lo, hi = paired["ci"]
    if paired["n"] == 0 or lo is None:
        return "cannot tell at this n"
    if lo > 0:
        return "helps"
    if hi < 0:
        return "hurts"
    return "cannot tell at this n"


def n_to_tell(paired: dict, min_effect: float = 0.05) -> dict:
    """Roughly how many paired episodes would tell, from this run's discordance (normal approximation of
    the paired difference: var = (p_disc - d^2) / n per pair).

    With a difference d != 0: the n at which d would be told from zero with 80% power at 95%.  With
    d = 0: the n that narrows the interval to +-``min_effect``; without any discordant pair, the
    discordance is bounded by the rule of three (3 / n).
    """
    n = paired["n"]
    if not n:
        return {"n": None, "basis": "no episodes"}
    b, c = paired["a_only"], paired["b_only"]
    d = (b - c) / n
    disc = (b + c) / n
    if b + c == 0:
        disc = 3.0 / n
        need = math.ceil(Z95 ** 2 * disc / min_effect ** 2)
        return {"n": need, "basis": f"no discordant pair in {n}: memory changed no outcome; n for an interval of "
                                    f"+-{100 * min_effect:.0f} points if discordance is at its rule-of-three bound {disc:.3f}"}
    if d == 0:
        need = math.ceil(Z95 ** 2 * disc / min_effect ** 2)
        return {"n": need, "basis": f"difference 0 with discordance {disc:.3f}: n for an interval of +-{100 * min_effect:.0f} points"}
    need = math.ceil((Z95 + Z80) ** 2 * max(disc - d * d, 1e-12) / (d * d))
    return {"n": need, "basis": f"n at which the observed {100 * d:+.1f} points would exclude zero with 80% power "
                                f"(discordance {disc:.3f})"}


# ---------------------------------------------------------------------------- the run
def _tasks_of(episodes: list) -> list[str]:
    return list(dict.fromkeys(e.task for e in episodes))


def run_check(cfg: MemoryCheckConfig) -> dict:
    """The whole check (module docstring); writes the page and returns its JSON."""
    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.policy_client.config import MemoryBuildConfig
    from skillmemo.policy_client.dataset import load_episodes
    from skillmemo.policy_client.diagnostics import precheck
    from skillmemo.sim_bridge.evaluate import PolicySpec, evaluate

    from .stats import paired_difference, wilson_interval

    t0 = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    policy, meta = load_checkpoint(cfg.ckpt)
    if policy.cfg.n_experts < 2:
        raise ValueError(f"MemoryCheckConfig.ckpt={cfg.ckpt!r} has n_experts={policy.cfg.n_experts}: with one expert the fused "
                         "gate is the gate and memory is a no-op; check an EGTS policy (n_experts >= 2)")
    policy.eval()
    demos = load_episodes(cfg.demos)
    tasks = list(cfg.tasks) or _tasks_of(demos)
    rep: dict = {"config": cfg.to_dict(), "tasks": tasks, "n_demos": len(demos), "env": cfg.env_factory or "tabletop"}
    if cfg.prechecks:
        from tqdm import tqdm

        with tqdm(total=1, desc="pre-checks P0-P3", unit="run") as bar:
            rep["prechecks"] = precheck(policy, demos, cfg.unseen_demos or None, MemoryBuildConfig(segment_len=policy.cfg.horizon),
                                        lam=cfg.lam, delta=-1.0, top_n=cfg.top_n, n_sensitivity=cfg.n_sensitivity,
                                        n_boot=cfg.n_boot, seed=cfg.seed)
            bar.update(1)
        rep["p3_defined_on"] = "unseen pairs (--unseen-demos)" if cfg.unseen_demos else \
            "held-out demos of the training tasks (no unseen pairs given)"
    rep["demo_states"] = demo_state_retrieval(policy, demos, cfg.delta, cfg.top_n)
    tabletop = not cfg.env_factory
    ev = {"episodes": cfg.episodes, "seeds": cfg.seeds, "seed_offset": cfg.seed_offset, "workers": cfg.workers,
          "env_factory": cfg.env_factory or None, "env_args": None if tabletop else dict(cfg.env_args),
          "env_overrides": dict(cfg.env_args) if tabletop else None}
    arms, outcomes = {}, {}
    for arm in ("off", "on"):
        spec = PolicySpec(FACTORY, {"ckpt": str(cfg.ckpt), "demos": str(cfg.demos), "memory": arm == "on", "lam": cfg.lam,
                                    "delta": cfg.delta, "top_n": cfg.top_n, "seed": cfg.seed})
        r = evaluate(spec, tasks, policy_name=f"memory {arm}", progress=True, **ev)
        outcomes[arm] = {t.task: {str(s): bool(v) for s, v in t.outcomes().items()} for t in r.tasks}
        succ, n = sum(t.successes for t in r.tasks), sum(t.episodes for t in r.tasks)
        chunks = sum((t.memory or {}).get("chunks", 0) for t in r.tasks)
        used = sum((t.memory or {}).get("used_fraction", 0.0) * (t.memory or {}).get("chunks", 0) for t in r.tasks)
        sims = [(t.memory or {}).get("mean_similarity") for t in r.tasks]
        w = [(t.memory or {}).get("chunks", 0) for t in r.tasks]
        sim = sum(s * k for s, k in zip(sims, w) if s is not None) / max(sum(k for s, k in zip(sims, w) if s is not None), 1)
        arms[arm] = {"successes": succ, "n": n, "success": succ / n, "wilson": list(wilson_interval(succ, n)),
                     "per_task": {t.task: [t.successes, t.episodes] for t in r.tasks},
                     "fused_share": used / chunks if chunks and arm == "on" else None,
                     "mean_similarity": sim if arm == "on" and chunks else None, "chunks": chunks, "seconds": r.wall_time}
    pairs = [(outcomes["on"][t][s], outcomes["off"][t][s]) for t in outcomes["on"] for s in outcomes["on"][t]]
    paired = paired_difference(pairs)
    rep.update(arms=arms, outcomes=outcomes, paired=paired, verdict=verdict_of(paired),
               n_to_tell=n_to_tell(paired, cfg.min_effect), reading=READING, seconds=round(time.perf_counter() - t0, 1))
    (out / "memory_check.json").write_text(json.dumps(rep, indent=1))
    png = plot(rep, out / "memory_check.png")
    (out / "memory_check.md").write_text(to_markdown(rep, png))
    return rep


# ---------------------------------------------------------------------------- the page
def _pts(x) -> str:
    return "-" if x is None else f"{100 * x:+.1f}"


def _f(x, fmt="{:.3f}") -> str:
    return "-" if x is None else fmt.format(x)


def _ci(d: dict) -> str:
    return f"{d['mean']:+.4f} [{d['lo']:+.4f}, {d['hi']:+.4f}]"


def precheck_rows(p: dict) -> list[tuple[str, str, str]]:
    """(figure, value, reading) rows of the pre-checks' JSON."""
    rows = [("P0 open-loop error, held-out demos", f"{p['P0']['held']['mean']:.4f} [{p['P0']['held']['lo']:.4f}, "
             f"{p['P0']['held']['hi']:.4f}]", "P0")]
    r1 = p["P1"]["held"]
    rows.append(("P1 I(top-1; task) / H(task), held-out demos", f"{r1['mi_task_fraction']:.3f} "
                 f"(H(task) {r1['task_entropy_bits']['mean']:.2f} bits; I(top-1; progress) "
                 f"{r1['mi_top1_progress_bits']['mean']:.3f} bits)", "P1"))
    p2 = p["P2"]
    rows.append(("P2 swap / noise, memory / noise", f"{p2['swap_over_noise']:.3f}, {p2['memory_over_noise']:.3f}", "P2"))
    for where in ("held", "unseen"):
        if where in p["P3"]:
            a = p["P3"][where]
            rows.append((f"P3 with - without memory ({'unseen pairs' if where == 'unseen' else 'held-out demos'})",
                         f"{_ci(a['diff'])}, {'passes' if a['passes'] else 'does not pass'}", "P3"))
    return rows


def to_markdown(rep: dict, png: Path | None) -> str:
    a, p, v = rep["arms"], rep["paired"], rep["verdict"]
    ci = f"{_pts(p['diff'])} points [{_pts(p['ci'][0])}, {_pts(p['ci'][1])}]"
    nt = rep["n_to_tell"]
    lines = [f"# Memory check: {rep['env']}, `{rep['config']['ckpt']}`", "",
             f"**Verdict: {v}.** Memory on minus off: {ci} (paired 95% Newcombe interval, n = {p['n']} episodes per arm, "
             f"McNemar p = {_f(p['p_mcnemar'])}).", ""]
    if v == "cannot tell at this n":
        lines += [f"Roughly **{nt['n']}** paired episodes per arm would tell ({nt['basis']}).", ""]
    lines += ["The verdict reads the interval only: above zero = helps, below zero = hurts, across zero = cannot tell.", "",
              "## Closed loop (same checkpoint, same seeds)", "",
              "| arm | success [95% Wilson] | n |", "|---|---|---|"]
    for arm in ("off", "on"):
        x = a[arm]
        lines.append(f"| memory {arm} | {100 * x['success']:.1f}% [{100 * x['wilson'][0]:.1f}, {100 * x['wilson'][1]:.1f}] | {x['n']} |")
    d = rep["demo_states"]
    lines += ["", "| retrieval | closed loop (memory on) | held-out demo states |", "|---|---|---|",
              f"| fused share of chunks | {_f(a['on']['fused_share'])} | {_f(d['fused_share'])} |",
              f"| mean similarity of the top {rep['config']['top_n']} | {_f(a['on']['mean_similarity'])} | "
              f"{_f(d['mean_similarity'])} |", "",
              "| task | off | on |", "|---|---|---|"]
    for t in a["on"]["per_task"]:
        lines.append(f"| {t} | {a['off']['per_task'][t][0]}/{a['off']['per_task'][t][1]} | "
                     f"{a['on']['per_task'][t][0]}/{a['on']['per_task'][t][1]} |")
    if png is not None:
        lines += ["", f"![memory check]({png.name})"]
    if "prechecks" in rep:
        lines += ["", f"## Pre-checks P0-P3 (offline; P3 on {rep['p3_defined_on']})", "",
                  "| figure | value | how it reads |", "|---|---|---|"]
        for name, val, key in precheck_rows(rep["prechecks"]):
            lines.append(f"| {name} | {val} | {READING[key][0]} |")
    lines += ["", "## How each figure reads on a benchmark with one token per task", "",
              "(every task its own token, nothing composed from seen parts, as on Meta-World)", ""]
    for key, (_general, one_token) in READING.items():
        lines.append(f"- **{key}**: {one_token}")
    lines += ["", "## Command", "", "```bash", "skillmemo-study memory-check " + " ".join(command_flags(rep["config"])), "```",
              f"{rep['seconds']:.0f} s in all.", ""]
    return "\n".join(lines)


def command_flags(config: dict) -> list[str]:
    """The flags that rebuild ``config`` (a MemoryCheckConfig's dict): every field that is not its default."""
    import shlex
    from dataclasses import fields

    from skillmemo.protocol.config import field_default, flag_name

    out = []
    for f in fields(MemoryCheckConfig):
        v = config.get(f.name)
        if v == field_default(f) or (isinstance(v, list) and tuple(v) == field_default(f)):
            continue
        if isinstance(v, bool):
            out.append(flag_name(f) if v else "--no-" + flag_name(f)[2:])
            continue
        text = json.dumps(v) if isinstance(v, dict) else ",".join(map(str, v)) if isinstance(v, (list, tuple)) else str(v)
        out += [flag_name(f), shlex.quote(text)]
    return out


def plot(rep: dict, path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a, p = rep["arms"], rep["paired"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(8, 3), gridspec_kw={"width_ratios": [1, 1.4]})
    for i, arm in enumerate(("off", "on")):
        x = a[arm]
        ax1.bar(i, 100 * x["success"], color=f"C{i}")
        ax1.errorbar(i, 100 * x["success"], yerr=[[100 * (x["success"] - x["wilson"][0])], [100 * (x["wilson"][1] - x["success"])]],
                     color="k", capsize=4)
    ax1.set_xticks([0, 1], ["memory off", "memory on"])
    ax1.set_ylabel("success (%)")
    ax1.set_ylim(0, 100)
    if p["n"]:
        ax2.errorbar(100 * p["diff"], 0, xerr=[[100 * (p["diff"] - p["ci"][0])], [100 * (p["ci"][1] - p["diff"])]], fmt="o",
                     capsize=5)
    ax2.axvline(0, color="k", lw=0.8)
    ax2.set_yticks([])
    ax2.set_xlabel("on - off, points (paired 95%)")
    ax2.set_title(rep["verdict"], fontsize=10)
    return save_figure(fig, path)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="skillmemo-study memory-check", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_flags(p, MemoryCheckConfig)
    return p


def main(argv: list[str] | None = None) -> int:
    """``skillmemo-study memory-check ...``; exit 0 with the page written, 2 on a bad configuration."""
    args, cfg = parse_study(build_parser(), MemoryCheckConfig, argv)
    if cfg is None:
        return 2
    try:
        rep = run_check(cfg)
    except ValueError as e:
        print(f"skillmemo-study memory-check: error: {e}", file=sys.stderr)
        return 2
    p = rep["paired"]
    print(f"verdict: {rep['verdict']}: on - off {_pts(p['diff'])} points [{_pts(p['ci'][0])}, {_pts(p['ci'][1])}], n = {p['n']}")
    print(f"page: {Path(cfg.out) / 'memory_check.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
