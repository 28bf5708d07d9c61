"""Few-shot composition from demonstrations, in-process: memory mechanisms on unseen pairs, no retraining.

    skillmemo-study fewshot --work runs/fewshot --out results/fewshot
    skillmemo-study fewshot --work runs/fewshot --out results/fewshot --mechanisms replay-task,regent --no-finetune

Every :class:`FewShotConfig` field is a flag (``skillmemo-study fewshot --help``).

One command, resumable (a result JSON that exists is kept, a checkpoint that exists is reused):

1. Data.  Training demos of ``all_pairs`` minus the four held-out pairs ``HELD`` (30 per pair,
   train seeds 0-..), so every object and every receptacle is seen with three or four partners
   and composition is learnable at all (comp1/comp2 pair each object with one receptacle).  Demos
   of the held-out pairs on other train seeds (from 500): per pair the first 10 are the memory
   pool (k in {0, 1, 3, 10} of them go into memory), the next 10 are the offline test demos.
2. Models (small, as in ``study/research/prechecks.py``; one thread; seed 0): ``base`` (the default
   objective) and ``regent`` (``retrieval_cond=2``: the denoiser sees 2 retrieved chunks of other
   demos of the same task while training).
3. Offline: open-loop action error on the held-out test demos (chunk starts every Ta; same noise
   in every arm), paired per episode against the same model with no memory, 95% bootstrap
   intervals over episodes, for every (mechanism, k) in ``MECHANISMS``; fine-tuning on the k
   demos (fixed budget, its wall time) as the honest baseline.
4. Closed loop on validation seeds (``--val-episodes`` per pair), only for mechanisms whose offline
   interval at k = 3 lies below zero, paired on the same seeds against the policy alone.

Mechanisms (``policy_client.action_memory.Mechanism``)::

    sdedit-mixed-s0.6    base; bank = all training demos + k demos of each held-out pair; latent keys;
                         top-4 mean prior noised to DDIM step round(0.6 S) and denoised (the known baseline)
    sdedit-task-s0.3/0.6 the same prior, retrieval restricted to the query's task (provenance tokens)
    sdedit-task-obs-s0.6 task filter and the fixed observation key instead of the latent
    replay-task          base's chunk replaced by the nearest task-filtered neighbour's (interp_sharpness 0)
    regent               regent model, task-filtered obs-key retrieval of 2 neighbours as denoiser input
    regent-interp        + REGENT's interpolation toward the nearest neighbour, w = exp(-20 (1 - sim))
    *-goal               the same with the "goal" key (TCP height, gripper opening, the 8 task-relative goal
                         features; exp(-L2)): it matches the phase of the task, not the scene; regent-goal is
                         trained with that key (TrainConfig.retrieval_dims); its interpolation uses interp_sharpness 3
    regent-goal-mixed    control: regent-goal with the mixed bank and NO task filter (is it the pair's demos
                         that help, or any demo in the same task-relative state?)
    recovery             base trained on demos with recovery (expert noise 0.3, DART-like; no memory: compare
                         it with the base policy)
    recovery-regent-goal regent-goal trained on the recovery demos; memory = k clean demos of the pair
    m-*                  the same mechanisms on a medium model (latent 128, 64 channels, 3000 steps): base-m, regent-goal-m
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skillmemo.protocol.config import Config, add_config_flags, config_error, opt

from ..common import chunk_windows, parse_study, write_json

log = logging.getLogger("skillmemo.fewshot")

HELD = ("strawberry->plate", "lemon->bowl", "butter->bowl", "chip_bucket->pot")
SMALL = {"latent_dim": 64, "channels": 32, "n_blocks": 2, "encoder_hidden": 128, "expert_hidden": 64, "router_hidden": 64,
         "moe_after_block": 0}
# the "goal" key: TCP height, gripper opening and the 8 task-relative goal features (sim_bridge.env.OBS_NAMES)
GOAL_NAMES = ("ee_z", "gripper_opening", "obj_dx", "obj_dy", "obj_dz", "rec_dx", "rec_dy", "rec_dz", "obj_sin2yaw", "obj_cos2yaw")


def goal_dims() -> tuple[int, ...]:
    from skillmemo.sim_bridge.env import OBS_NAMES

    return tuple(OBS_NAMES.index(n) for n in GOAL_NAMES)


NOISE = 0.3  # the recovery demos: the reactive expert with this action noise (sim_bridge collect --noise)
MEDIUM = {**SMALL, "latent_dim": 128, "channels": 64, "encoder_hidden": 256, "expert_hidden": 128}
# name: (ModelConfig fields on top of SMALL, TrainConfig fields, training demos: "clean" or "noisy" = with recovery)
MODELS: dict[str, tuple[dict, dict, str]] = {
    "base": ({}, {}, "clean"),
    "regent": ({"retrieval_cond": 2}, {}, "clean"),
    "regent-goal": ({"retrieval_cond": 2}, {"retrieval_dims": "goal"}, "clean"),
    "base-noisy": ({}, {}, "noisy"),
    "regent-goal-noisy": ({"retrieval_cond": 2}, {"retrieval_dims": "goal"}, "noisy"),
    "base-m": (MEDIUM, {"steps": 3000}, "clean"),
    "regent-goal-m": ({**MEDIUM, "retrieval_cond": 2}, {"retrieval_dims": "goal", "steps": 3000}, "clean"),
}
KS = (0, 1, 3, 10)
POOL, TEST = 10, 10  # per held-out pair: memory pool, offline test demos
# name: (model, bank "task" (k demos per pair) or "mixed" (+ every training demo), key, Mechanism fields)
MECHANISMS: dict[str, tuple[str, str, str, dict]] = {
    "sdedit-mixed-s0.6": ("base", "mixed", "latent", {"prior_strength": 0.6}),
    "sdedit-task-s0.3": ("base", "task", "latent", {"prior_strength": 0.3, "task_filter": True}),
    "sdedit-task-s0.6": ("base", "task", "latent", {"prior_strength": 0.6, "task_filter": True}),
    "sdedit-task-obs-s0.6": ("base", "task", "obs", {"prior_strength": 0.6, "task_filter": True}),
    "replay-task": ("base", "task", "obs", {"task_filter": True, "interp_sharpness": 0.0, "top_n": 1}),
    "regent": ("regent", "task", "obs", {"task_filter": True, "conditioned": True}),
    "regent-interp": ("regent", "task", "obs", {"task_filter": True, "conditioned": True, "interp_sharpness": 20.0}),
    "sdedit-task-goal-s0.3": ("base", "task", "goal", {"prior_strength": 0.3, "task_filter": True}),
    "sdedit-task-goal-s0.6": ("base", "task", "goal", {"prior_strength": 0.6, "task_filter": True}),
    "replay-task-goal": ("base", "task", "goal", {"task_filter": True, "interp_sharpness": 0.0, "top_n": 1}),
    "regent-goal": ("regent-goal", "task", "goal", {"task_filter": True, "conditioned": True}),
    "regent-goal-interp": ("regent-goal", "task", "goal", {"task_filter": True, "conditioned": True, "interp_sharpness": 3.0}),
    "regent-goal-mixed": ("regent-goal", "mixed", "goal", {"conditioned": True}),
    "recovery": ("base-noisy", "task", "obs", {}),
    "recovery-regent-goal": ("regent-goal-noisy", "task", "goal", {"task_filter": True, "conditioned": True}),
    "m-sdedit-mixed-s0.6": ("base-m", "mixed", "latent", {"prior_strength": 0.6}),
    "m-regent-goal": ("regent-goal-m", "task", "goal", {"task_filter": True, "conditioned": True}),
    "m-regent-goal-interp": ("regent-goal-m", "task", "goal", {"task_filter": True, "conditioned": True, "interp_sharpness": 3.0}),
    "m-regent-goal-mixed": ("regent-goal-m", "mixed", "goal", {"conditioned": True}),
}


DEMO_SETS = ("train", "held", "seen", "noisy")  # the demo directories collect() makes


def collect(work: Path, per_train: int = 30, per_held: int = POOL + TEST, per_seen_test: int = 5,
            only: tuple[str, ...] = DEMO_SETS) -> tuple[Path, Path, Path]:
    """Collect the demo sets ``only`` (of DEMO_SETS) that are missing; returns the train, held-out
    and seen-test directories."""
    from skillmemo.sim_bridge.tasks import ALL_PAIRS

    bad = [x for x in only if x not in DEMO_SETS]
    if bad:
        raise ValueError(f"collect only={only!r}: {bad[0]!r} is not one of {DEMO_SETS}")
    train_tasks = ",".join(t.short for t in ALL_PAIRS if t.short not in HELD)
    demos, held, seen = work / "demos-train", work / "demos-unseen", work / "demos-seen-test"
    for name, out, tasks, n, offset, noise in (("train", demos, train_tasks, per_train, 0, 0.0),
                                               ("held", held, ",".join(HELD), per_held, 500, 0.0),
                                               ("seen", seen, train_tasks, per_seen_test, 500, 0.0),
                                               ("noisy", noisy_demos(work), train_tasks, per_train, 0, NOISE)):
        if name in only and not (out / "collect.json").exists():
            subprocess.run([sys.executable, "-m", "skillmemo.sim_bridge.cli", "collect", "--tasks", tasks, "--episodes", str(n),
                            "--seed-offset", str(offset), "--out", str(out), "--noise", str(noise), "--quiet"], check=True)
    return demos, held, seen


def noisy_demos(work: Path) -> Path:
    return work / f"demos-train-noise{NOISE}"


def split_held(held: Path) -> tuple[dict, dict]:
    """Per held-out pair: (memory pool of POOL demos, TEST offline test demos), in seed order."""
    from skillmemo.policy_client.dataset import load_episodes

    pool, test = {}, {}
    eps = load_episodes(str(held))
    for name in HELD:
        mine = [e for e in eps if _short(e) == name]
        pool[name], test[name] = mine[:POOL], mine[POOL: POOL + TEST]
    return pool, test


def fewshot_data(work: Path, pairs: tuple) -> tuple[list, dict]:
    """The few-shot studies' training demos (``WORK/demos-train``) and, per pair of ``pairs``, its
    memory pool (:func:`split_held` of ``WORK/demos-unseen``, seed order)."""
    from skillmemo.policy_client.dataset import load_episodes

    pool, _ = split_held(work / "demos-unseen")
    return load_episodes(str(work / "demos-train")), {p: pool[p] for p in pairs}


def k_demos(pool: dict, k: int) -> list:
    """The first ``k`` demos of every pair of a memory pool (pair order, then seed order).

    >>> k_demos({"lemon->bowl": ["e0", "e1", "e2"], "butter->bowl": ["f0"]}, 2)
    ['e0', 'e1', 'f0']
    """
    return [e for p in pool for e in pool[p][:k]]


def _short(e) -> str:
    from skillmemo.sim_bridge.tasks import Task

    return Task.from_tokens(e.task_tokens).short


def train(name: str, demos: Path, work: Path, steps: int, seed: int, force_steps: int | None = None) -> Path:
    """The checkpoint of model ``name`` (MODELS), trained if missing: ``steps`` unless the model
    sets its own (the medium ones: 3000); ``force_steps`` overrides both (tiny test runs)."""
    from .prechecks import train_checkpoint

    ckpt = work / "ckpt" / f"{name}.pt"
    if ckpt.exists():
        return ckpt
    model, tr, data = MODELS[name]
    demos = noisy_demos(work) if data == "noisy" else demos
    tr = {**tr, "retrieval_dims": goal_dims()} if tr.get("retrieval_dims") == "goal" else tr
    tr = tr if force_steps is None else {**tr, "steps": force_steps}
    return train_checkpoint(ckpt, name, demos, {**SMALL, **model}, tr, steps, seed)


def chunk_errors(policy, episodes, mech, memory, seed: int = 0, batch: int = 256) -> np.ndarray:
    """Per-episode open-loop error (E,): at chunk starts t = 0, Ta, ..., the mean L2 over the first Ta
    steps (inside the episode) between the mechanism's chunk and the demo's actions, normalised units.
    The initial noise is drawn from ``seed`` in the same order whatever the mechanism."""
    import torch

    from skillmemo.policy_client.diagnostics import chunk_windows

    ta = policy.cfg.action_steps
    obs, tok, act, valid, ep = chunk_windows(episodes, policy.cfg.obs_steps, ta)  # (C, To, D), (C, K), (C, Ta, A), (C, Ta), (C,)
    gen = torch.Generator().manual_seed(seed)
    err = np.zeros(len(ep))  # (C,)
    for s in range(0, len(ep), batch):
        x = mech.chunk(policy, memory, obs[s: s + batch], tok[s: s + batch], gen)[:, :ta]  # (b, Ta, D_act)
        a = policy.action_norm.normalize(torch.from_numpy(act[s: s + batch]))  # (b, Ta, D_act)
        d = (x - a).norm(dim=-1).numpy()  # (b, Ta)
        m = valid[s: s + batch]
        err[s: s + batch] = (d * m).sum(1) / m.sum(1)
    return np.array([err[ep == i].mean() for i in range(len(episodes))])


@dataclass
class FewShotConfig(Config):
    """The few-shot composition study's choices; every field is a flag of ``skillmemo-study fewshot``."""

    mechanisms: tuple = opt(tuple(MECHANISMS), "mechanisms to run offline (of MECHANISMS)", of="str", min_len=1)
    steps: int = opt(2000, "optimiser steps per model", min=1)
    val_episodes: int = opt(20, "closed-loop episodes per held-out pair", min=1)
    closed_loop: tuple = opt(("auto",), "closed-loop mechanisms: 'auto' (those passing offline at k=3), 'none', or a list",
                             of="str", min_len=1)
    closed_loop_k: int = opt(3, "demos per pair in memory in closed loop", choices=KS)
    val_offset: int = opt(0, "offset into the val seed range (a replication on fresh seeds)", min=0)
    finetune: bool = opt(True, "run the fine-tuning baseline (--no-finetune skips it)")
    seed: int = opt(0, "training seed and sampling-noise seed", min=0)

    def __post_init__(self):
        super().__post_init__()
        bad = [n for n in self.mechanisms if n not in MECHANISMS]
        if bad:
            raise config_error(self, "mechanisms", f"names {bad[0]!r}, not one of {tuple(MECHANISMS)}")
        if self.closed_loop not in (("auto",), ("none",)):
            bad = [n for n in self.closed_loop if n not in MECHANISMS]
            if bad:
                raise config_error(self, "closed_loop", f"names {bad[0]!r}: give 'auto', 'none' or some of {tuple(MECHANISMS)}")


def _memory(policy, key: str, bank: str, k: int, pool: dict, train_eps: list):
    from skillmemo.policy_client.action_memory import ActionMemory

    eps = [e for name in HELD for e in pool[name][:k]] + (train_eps if bank == "mixed" else [])
    return ActionMemory.from_episodes(policy, eps, key=key, dims=goal_dims() if key == "goal" else None) if eps else None


def offline(name: str, policies: dict, pool: dict, test_eps: list, train_eps: list, out: Path, seed: int) -> dict:
    from skillmemo.policy_client.action_memory import Mechanism
    from skillmemo.policy_client.diagnostics import bootstrap_mean

    path = out / "offline" / f"{name}.json"
    if path.exists():
        return json.loads(path.read_text())
    model, bank, key, fields = MECHANISMS[name]
    policy = policies[model]
    t0 = time.perf_counter()
    ref = chunk_errors(policy, test_eps, Mechanism(), None, seed)  # the same model, no memory
    base_ref = chunk_errors(policies["base-m" if model.endswith("-m") else "base"], test_eps, Mechanism(), None, seed)
    rep = {"mechanism": name, "model": model, "bank": bank, "key": key, "fields": fields,
           "no_memory": bootstrap_mean(ref, seed=seed), "base_policy": bootstrap_mean(base_ref, seed=seed), "k": {}}
    for k in KS:
        mem = _memory(policy, key, bank, k, pool, train_eps)
        e = chunk_errors(policy, test_eps, Mechanism(**fields), mem, seed)
        rep["k"][str(k)] = {"error": bootstrap_mean(e, seed=seed), "diff_vs_no_memory": bootstrap_mean(e - ref, seed=seed),
                            "diff_vs_base_policy": bootstrap_mean(e - base_ref, seed=seed), "entries": len(mem) if mem else 0,
                            "per_task_diff": {t: float((e - ref)[i * TEST:(i + 1) * TEST].mean()) for i, t in enumerate(HELD)}}
    rep["seconds"] = time.perf_counter() - t0
    write_json(path, rep)
    return rep


def finetune(base_ckpt: Path, pool: dict, test_eps: list, out: Path, seed: int, steps: int = 300) -> dict:
    """The honest baseline: fine-tune ``base`` on the k demos of each held-out pair (fixed budget)."""
    from skillmemo.policy_client.action_memory import Mechanism
    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.policy_client.config import TrainConfig
    from skillmemo.policy_client.dataset import EpisodeDataset
    from skillmemo.policy_client.diagnostics import bootstrap_mean
    from skillmemo.policy_client.trainer import Trainer

    path = out / "offline" / "finetune.json"
    if path.exists():
        return json.loads(path.read_text())
    base, _ = load_checkpoint(base_ckpt)
    ref = chunk_errors(base, test_eps, Mechanism(), None, seed)
    rep = {"mechanism": "finetune", "steps": steps, "lr": 3e-4, "no_memory": bootstrap_mean(ref, seed=seed), "k": {}}
    for k in KS[1:]:
        policy, _ = load_checkpoint(base_ckpt)
        ds = EpisodeDataset([e for n in HELD for e in pool[n][:k]], policy.cfg.obs_steps, policy.cfg.horizon)
        tc = TrainConfig(steps=steps, seed=seed, lr=3e-4, warmup_steps=10, progress=False, num_threads=1, ema_decay=0.0,
                         pid_weight=0.0, log_every=100)
        res = Trainer(policy.train(), ds, tc).train()
        e = chunk_errors(res.policy, test_eps, Mechanism(), None, seed)
        rep["k"][str(k)] = {"error": bootstrap_mean(e, seed=seed), "diff_vs_no_memory": bootstrap_mean(e - ref, seed=seed),
                            "train_seconds": res.seconds}
    write_json(path, rep)
    return rep


def closed_loop(name: str, policies: dict, pool: dict, train_eps: list, test_eps: list, out: Path, episodes: int, k: int,
                seed: int, offset: int = 0) -> dict:
    """Success on validation seeds, paired per (task, seed) against the same model with no memory."""
    from skillmemo.policy_client.action_memory import FewShotPolicy, Mechanism
    from skillmemo.sim_bridge.evaluate import evaluate
    from skillmemo.sim_bridge.tasks import parse_task
    from skillmemo.study.stats import paired_difference

    sfx = f"-off{offset}" if offset else ""  # a replication on later val seeds
    path = out / "closed_loop" / f"{name}-k{k}{sfx}.json"
    if path.exists():
        return json.loads(path.read_text())
    tasks = [parse_task(t) for t in HELD]

    sims: list = []

    def run(policy, mem, mech) -> dict:
        fp = FewShotPolicy(policy, mem, mech, seed=seed)
        rep = evaluate(fp, tasks, episodes=episodes, seeds="val", seed_offset=offset, progress=False)
        sims.extend(fp.similarities)
        return {t.task: {str(s): bool(v) for s, v in t.outcomes().items()} for t in rep.tasks}

    t0 = time.perf_counter()
    model, bank, key, fields = MECHANISMS[name]
    refs = {}
    base_name = "base-m" if model.endswith("-m") else "base"
    for m in sorted({model, base_name}):  # the same model without memory, and the base policy (of the same size)
        ref_path = out / "closed_loop" / f"policy-{m}-{episodes}{sfx}.json"
        if not ref_path.exists():
            write_json(ref_path, run(policies[m], None, Mechanism()))
        refs[m] = json.loads(ref_path.read_text())
    ref, base = refs[model], refs[base_name]
    mem = _memory(policies[model], key, bank, k, pool, train_eps)
    offline_sim = []  # top-1 similarity on the offline test demos' chunk starts (demo states), for the shift
    if mem is not None:
        st: dict = {}
        obs, tok = chunk_windows(policies[model], test_eps)
        Mechanism(**fields).chunk(policies[model], mem, obs, tok, None, st)
        offline_sim = st.get("similarity", np.array([])).tolist()
    sims.clear()
    arm = run(policies[model], mem, Mechanism(**fields))
    pairs = [(arm[t][s], ref[t][s]) for t in arm for s in arm[t]]
    vs_base = [(arm[t][s], base[t][s]) for t in arm for s in arm[t]]
    rep = {"mechanism": name, "model": model, "k": k, "episodes_per_pair": episodes, "seeds": "val", "seed_offset": offset,
           "success": sum(a for a, _ in pairs) / len(pairs), "no_memory_success": sum(b for _, b in pairs) / len(pairs),
           "base_policy_success": sum(b for _, b in vs_base) / len(vs_base),
           "paired": paired_difference(pairs), "paired_vs_base_policy": paired_difference(vs_base),
           "per_task": {t: {"memory": sum(arm[t].values()), "no_memory": sum(ref[t].values()), "base": sum(base[t].values()),
                            "n": len(arm[t])} for t in arm},
           "top1_similarity": {"closed_loop": float(np.nanmean(sims)) if sims and not np.isnan(sims).all() else None,
                               "demo_states": float(np.mean(offline_sim)) if offline_sim else None},
           "outcomes": arm, "seconds": time.perf_counter() - t0}
    write_json(path, rep)
    return rep


SEEN_REF = ("strawberry->bowl", "lemon->plate", "butter->plate", "chip_bucket->bowl")  # training pairs, one per held object


def closed_loop_seen(policies: dict, out: Path, episodes: int, seed: int) -> dict:
    """The reference: the base policy's success on four TRAINING pairs, same val seeds (how good is it at all?)."""
    from skillmemo.policy_client.action_memory import FewShotPolicy, Mechanism
    from skillmemo.sim_bridge.evaluate import evaluate
    from skillmemo.sim_bridge.tasks import parse_task

    path = out / "closed_loop" / f"seen-base-{episodes}.json"
    if path.exists():
        return json.loads(path.read_text())
    rep = evaluate(FewShotPolicy(policies["base"], None, Mechanism(), seed=seed), [parse_task(t) for t in SEEN_REF],
                   episodes=episodes, seeds="val", progress=False)
    res = {"tasks": {t.task: [t.successes, t.episodes] for t in rep.tasks}}
    res["success"] = sum(v[0] for v in res["tasks"].values()) / sum(v[1] for v in res["tasks"].values())
    write_json(path, res)
    return res


def pooled_lines(out: Path, files: list) -> list[str]:
    """Arms run on several val-seed blocks (``--val-offset``), pooled: paired over every episode."""
    from skillmemo.study.stats import paired_difference

    groups: dict = {}
    for p in files:
        r = json.loads(p.read_text())
        groups.setdefault((r["mechanism"], r["k"], r["episodes_per_pair"]), []).append(r)
    lines = []
    for (name, k, n), reps in sorted(groups.items()):
        if len(reps) < 2:
            continue
        model = reps[0]["model"]
        base_name = "base-m" if model.endswith("-m") else "base"
        own, base = [], []
        for r in reps:
            sfx = f"-off{r['seed_offset']}" if r.get("seed_offset") else ""
            ref = json.loads((out / "closed_loop" / f"policy-{model}-{n}{sfx}.json").read_text())
            bref = json.loads((out / "closed_loop" / f"policy-{base_name}-{n}{sfx}.json").read_text())
            arm = r["outcomes"]
            own += [(arm[t][s], ref[t][s]) for t in arm for s in arm[t]]
            base += [(arm[t][s], bref[t][s]) for t in arm for s in arm[t]]
        a, b = paired_difference(own), paired_difference(base)
        lines.append(f"| {name} (pooled over seed offsets {sorted(r.get('seed_offset', 0) for r in reps)}) | {k} | {a['n']} | "
                     f"{sum(x for x, _ in own) / len(own):.3f} | {sum(y for _, y in own) / len(own):.3f} | "
                     f"{a['diff']:+.3f} [{a['ci'][0]:+.3f}, {a['ci'][1]:+.3f}], {a['p_mcnemar']:.3f} | "
                     f"{sum(y for _, y in base) / len(base):.3f} | {b['diff']:+.3f} [{b['ci'][0]:+.3f}, {b['ci'][1]:+.3f}], "
                     f"{b['p_mcnemar']:.3f} | - |")
    return lines


def _f(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def _ci(d: dict, f: str = "{:+.3f}") -> str:
    return f"{f.format(d['mean'])} [{f.format(d['lo'])}, {f.format(d['hi'])}]"


def summarise(out: Path) -> str:
    lines = ["| mechanism | model | error, no memory | " + " | ".join(f"k={k}: with - without" for k in KS) + " |",
             "|---|---|---|" + "---|" * len(KS)]
    for p in sorted((out / "offline").glob("*.json")):
        r = json.loads(p.read_text())
        if r["mechanism"] == "finetune":
            r = {**r, "mechanism": f"finetune ({r['steps']} steps, {max(v['train_seconds'] for v in r['k'].values()):.0f} s)"}
        cells = [(_ci(r["k"][str(k)]["diff_vs_no_memory"]) if str(k) in r["k"] else "-") for k in KS]
        lines.append(f"| {r['mechanism']} | {r.get('model', 'base')} | {_ci(r['no_memory'], '{:.3f}')} | " + " | ".join(cells) + " |")
    if (out / "reference.json").exists():
        ref = json.loads((out / "reference.json").read_text())
        lines = ["Open-loop error without memory (the composition gap): " + "; ".join(
            f"{m}: seen pairs {_ci(r['seen_pairs'], '{:.3f}')}, held-out pairs {_ci(r['held_out_pairs'], '{:.3f}')}"
            for m, r in ref.items()), ""] + lines
    seen = sorted((out / "closed_loop").glob("seen-base-*.json")) if (out / "closed_loop").exists() else []
    if seen:
        r = json.loads(seen[0].read_text())
        lines += ["", f"Closed loop, base policy on four training pairs (same val seeds): {r['success']:.3f} "
                  f"({', '.join(f'{t} {a}/{n}' for t, (a, n) in r['tasks'].items())})"]
    cl = sorted((out / "closed_loop").glob("*-k*.json")) if (out / "closed_loop").exists() else []
    if cl:
        lines += ["", "| closed loop (val seeds) | k, seed offset | n | success | same model, no memory | paired diff [95%], p | "
                  "base policy | paired diff vs base [95%], p | top-1 sim closed loop / demo states |", "|---|---|---|---|---|---|---|---|---|"]
        for p in cl:
            r = json.loads(p.read_text())
            d, b = r["paired"], r["paired_vs_base_policy"]
            lines.append(f"| {r['mechanism']} | {r['k']}, {r.get('seed_offset', 0)} | {d['n']} | {r['success']:.3f} | {r['no_memory_success']:.3f} | "
                         f"{d['diff']:+.3f} [{d['ci'][0]:+.3f}, {d['ci'][1]:+.3f}], {d['p_mcnemar']:.3f} | "
                         f"{r['base_policy_success']:.3f} | {b['diff']:+.3f} [{b['ci'][0]:+.3f}, {b['ci'][1]:+.3f}], {b['p_mcnemar']:.3f} | "
                         f"{_f(r.get('top1_similarity', {}).get('closed_loop'))} / {_f(r.get('top1_similarity', {}).get('demo_states'))} |")
    lines += pooled_lines(out, cl)
    text = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    return text


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="skillmemo-study fewshot", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="runs/fewshot", help="demos and checkpoints (default runs/fewshot)")
    ap.add_argument("--out", default="results/fewshot", help="the JSON results (default results/fewshot)")
    add_config_flags(ap, FewShotConfig, "the study (FewShotConfig)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args, cfg = parse_study(build_parser(), FewShotConfig, argv)
    if cfg is None:
        return 2
    import torch

    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.policy_client.dataset import load_episodes

    torch.set_num_threads(1)
    names = list(cfg.mechanisms)
    work, out = Path(args.work), Path(args.out)
    demos, held, seen = collect(work)
    pool, test = split_held(held)
    test_eps = [e for n in HELD for e in test[n]]
    train_eps = load_episodes(str(demos))
    ckpts = {m: train(m, demos, work, cfg.steps, cfg.seed)
             for m in sorted({MECHANISMS[n][0] for n in names} | {"base"} | {"base-m" for n in names if n.startswith("m-")})}
    policies = {m: load_checkpoint(p)[0] for m, p in ckpts.items()}
    ref_path = out / "reference.json"
    if not ref_path.exists():  # the composition gap: base on seen pairs' new layouts vs the held-out pairs
        from skillmemo.policy_client.action_memory import Mechanism
        from skillmemo.policy_client.diagnostics import bootstrap_mean

        write_json(ref_path, {m: {"seen_pairs": bootstrap_mean(chunk_errors(p, load_episodes(str(seen)), Mechanism(), None, cfg.seed)),
                              "held_out_pairs": bootstrap_mean(chunk_errors(p, test_eps, Mechanism(), None, cfg.seed))}
                          for m, p in policies.items()})
    passed = []
    for n in names:
        t0 = time.perf_counter()
        r = offline(n, policies, pool, test_eps, train_eps, out, cfg.seed)
        log.info("offline %s: %.0fs; k=3 %s", n, time.perf_counter() - t0, _ci(r["k"]["3"]["diff_vs_no_memory"]))
        if r["k"]["3"]["diff_vs_no_memory"]["hi"] < 0:
            passed.append(n)
        summarise(out)
    if cfg.finetune:
        finetune(ckpts["base"], pool, test_eps, out, cfg.seed)
    cl = passed if cfg.closed_loop == ("auto",) else ([] if cfg.closed_loop == ("none",) else list(cfg.closed_loop))
    if cl:
        closed_loop_seen(policies, out, cfg.val_episodes, cfg.seed)
    for n in cl:
        t0 = time.perf_counter()
        r = closed_loop(n, policies, pool, train_eps, test_eps, out, cfg.val_episodes, cfg.closed_loop_k, cfg.seed, cfg.val_offset)
        log.info("closed loop %s: %.0fs; %+.3f %s", n, time.perf_counter() - t0, r["paired"]["diff"], r["paired"]["ci"])
        summarise(out)
    print(summarise(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
