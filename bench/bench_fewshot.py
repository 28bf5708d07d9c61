"""The hot-path cost of the few-shot mechanism: a chunk with m-regent-goal-mixed against memory off.

Run: ``python bench/bench_fewshot.py`` (``--quick`` for a short run; ``--work`` names the few-shot
study's demos and checkpoints, default ``runs/fewshot``).  Prints the figures and writes
``bench/results/fewshot.json``.

* In-process chunk time, batch 1, torch on 1 thread, p50 over ``--reps`` chunks per arm,
  interleaved (every rep runs every arm once on the same observation, so machine load hits them
  alike); ratios are paired medians of the same run:
  - ``base-m off``: the product's policy (medium EGTS, N = 5) with memory off;
  - ``base-m gate``: the same with in-process gate memory (LocalMemory bank of the training demos
    + 3 demos of each held-out pair, top-4, inline) through SkillMemoPolicy;
  - ``regent-goal-m off``: the mechanism's model with an empty memory;
  - ``regent-goal-m + memory``: m-regent-goal-mixed (2 nearest chunks by the goal key from the
    mixed bank fed to the denoiser), the same bank;
  - the retrieval alone (goal key + exact exp(-L2) top-2 over the bank).
  With the study's checkpoints and demos under ``--work`` the models, bank and queries are the
  study's (queries: states of the held-out pairs' pool demos); without them, untrained models of
  the same sizes, a random bank of ``--entries`` entries and random queries (time does not depend
  on the weights).
* The reply an action channel would add: a memd retrieve reply whose values are top-N x L x A
  float32 action chunks instead of top-N x L x N gates, encoded by ``protocol.wire``'s msgspec
  encoder (``RetrieveReply``), beside the arithmetic.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROOT, pct, save  # noqa: E402

from skillmemo.policy_client.action_memory import ActionMemory, Mechanism  # noqa: E402
from skillmemo.policy_client.config import FusionConfig, ModelConfig  # noqa: E402
from skillmemo.policy_client.runtime import SkillMemoPolicy  # noqa: E402
from skillmemo.policy_client.trainer import build_policy  # noqa: E402
from skillmemo.protocol import wire  # noqa: E402
from skillmemo.protocol.schema import RetrievalResult  # noqa: E402
from skillmemo.study.research import fewshot, fewshot_study  # noqa: E402
from skillmemo.study.common import chunk_windows  # noqa: E402
from skillmemo.study.memory_check import gate_memory  # noqa: E402
from skillmemo.study.research.fewshot import fewshot_data, k_demos  # noqa: E402


def models(work: Path) -> tuple[object, object, bool]:
    """(base-m, regent-goal-m, real?): the study's checkpoints, or untrained models of their sizes."""
    from skillmemo.policy_client.checkpoint import load_checkpoint

    own = fewshot.MECHANISMS[fewshot_study.MECHANISM][0]
    paths = [work / "ckpt" / f"{fewshot_study.BASE}.pt", work / "ckpt" / f"{own}.pt"]
    if all(p.exists() for p in paths):
        return load_checkpoint(paths[0])[0].eval(), load_checkpoint(paths[1])[0].eval(), True
    out = []
    for name in (fewshot_study.BASE, own):
        model, _, _ = fewshot.MODELS[name]
        out.append(build_policy(ModelConfig(**{**fewshot.SMALL, **model}), seed=0).eval())
    return out[0], out[1], False


def banks(base, own, work: Path, real: bool, entries: int, rng) -> tuple[object, ActionMemory, np.ndarray, np.ndarray]:
    """(gate LocalMemory, action memory, query windows (Q, To, D_obs), tokens (Q, K))."""
    from skillmemo.protocol.schema import BankSchema, Provenance
    from skillmemo.client.factory import open_memory

    cfg = own.cfg
    if real and (work / "demos-train" / "collect.json").exists() and (work / "demos-unseen" / "collect.json").exists():
        train_eps, pool = fewshot_data(work, fewshot.HELD)
        eps = k_demos(pool, 3) + train_eps
        mem = ActionMemory.from_episodes(own, eps, key="goal", dims=fewshot.goal_dims())
        gate, _ = gate_memory(base, eps, delta=-1.0)  # every retrieval reliable: fusion always runs
        obs, tok = chunk_windows(own, k_demos(pool, fewshot.POOL))  # (Q, To, D_obs), (Q, K)
        return gate, mem, obs, tok
    d = len(fewshot.goal_dims())
    mem = ActionMemory("goal", rng.normal(0, 1, (entries, d)).astype(np.float32),  # (M, d)
                       rng.normal(0, 1, (entries, cfg.horizon, cfg.action_dim)).astype(np.float32),  # (M, H, A)
                       rng.integers(0, 4, (entries, len(cfg.task_vocab))), np.arange(entries) // 36, fewshot.goal_dims())
    gate = open_memory("local")
    fs = base.feature_space()
    m = max(1000, entries // base.cfg.horizon)
    gate.create_bank(BankSchema("fewshot", key_dim=base.cfg.latent_dim, n_experts=base.cfg.n_experts,
                                segment_len=base.cfg.horizon, feature_space=fs, capacity=m, delta=-1.0))
    gate.insert("fewshot", rng.normal(0, 1, (m, base.cfg.latent_dim)).astype(np.float32),  # (m, d)
                rng.dirichlet(np.ones(base.cfg.n_experts), (m, base.cfg.horizon)).astype(np.float32),  # (m, L, N)
                [Provenance("bench")] * m, fs)
    obs = rng.normal(0, 1, (256, cfg.obs_steps, cfg.obs_dim)).astype(np.float32)  # (Q, To, D_obs)
    return gate, mem, obs, rng.integers(0, 4, (256, len(cfg.task_vocab)))


def bench_chunks(work: Path, reps: int, entries: int) -> dict:
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    base, own, real = models(work)
    gate_mem, mem, obs, tok = banks(base, own, work, real, entries, rng)
    mech = Mechanism(**fewshot.MECHANISMS[fewshot_study.MECHANISM][3])
    gate_rt = SkillMemoPolicy(base, gate_mem, FusionConfig(bank="fewshot", top_n=4, deadline_s=0.0, report_feedback=False))
    off_rt = SkillMemoPolicy(base, None, FusionConfig(use_memory=False))
    gen = torch.Generator().manual_seed(0)

    def runtime_chunk(rt, i) -> float:
        rt.reset("t", tok[i])
        t0 = time.perf_counter()
        rt.predict_action_chunk(obs[i, -1])
        return time.perf_counter() - t0

    def mech_chunk(memory, i) -> float:
        t0 = time.perf_counter()
        mech.chunk(own, memory, obs[i: i + 1], tok[i: i + 1], gen)  # (1, H, A)
        return time.perf_counter() - t0

    def retrieval(i) -> float:
        t0 = time.perf_counter()
        mem.retrieve(mem.query_keys(own, obs[i: i + 1], tok[i: i + 1]), own.cfg.retrieval_cond)  # (1, R)
        return time.perf_counter() - t0

    arms = {"base-m off": lambda i: runtime_chunk(off_rt, i), "base-m gate": lambda i: runtime_chunk(gate_rt, i),
            "regent-goal-m off": lambda i: mech_chunk(None, i), "regent-goal-m + memory": lambda i: mech_chunk(mem, i),
            "retrieval alone": retrieval}
    for i in range(10):  # warm up
        for f in arms.values():
            f(i % len(obs))
    t = {k: [] for k in arms}
    for r in range(reps):
        i = r % len(obs)
        for k, f in arms.items():
            t[k].append(f(i))
    ms = {k: np.asarray(v) * 1e3 for k, v in t.items()}  # (reps,) each
    out = {"real_models_and_bank": real, "bank_entries": len(mem), "gate_bank_entries": gate_mem.stats("fewshot")["entries"],
           "reps": reps, "arms": {k: {"p50_ms": pct(v, 50), "p90_ms": pct(v, 90), "p99_ms": pct(v, 99)} for k, v in ms.items()}}
    out["ratio_mechanism_vs_own_off"] = float(np.median(ms["regent-goal-m + memory"] / ms["regent-goal-m off"]))
    out["ratio_mechanism_vs_base_off"] = float(np.median(ms["regent-goal-m + memory"] / ms["base-m off"]))
    out["ratio_gate_vs_base_off"] = float(np.median(ms["base-m gate"] / ms["base-m off"]))
    gate_rt.close()
    gate_mem.close()
    return out


def reply_bytes(top_n: int, L: int, A: int, N: int) -> dict:
    """Encoded retrieve-reply sizes (protocol.wire): gate values (top_n, L, N) against action values (top_n, L, A)."""
    ids = np.arange(top_n, dtype=np.int64)
    sims = np.full(top_n, 0.9, np.float32)

    def size(values: np.ndarray | None) -> int:
        r = RetrievalResult(ids, sims, 0.9, values is not None, 0.5, values)
        return len(wire.encode(wire.RetrieveReply(results=[wire.result_wire(r)])))

    gate = size(np.zeros((top_n, L, N), np.float32))
    action = size(np.zeros((top_n, L, A), np.float32))
    both = size(np.zeros((top_n, L, N + A), np.float32))  # one values array carrying both, per entry and step
    return {"top_n": top_n, "L": L, "A": A, "N": N, "no_values": size(None), "gate_reply": gate, "action_reply": action,
            "gate_and_action_reply": both, "action_raw_bytes": 4 * top_n * L * A, "added_by_actions": both - gate}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default=str(ROOT / "runs" / "fewshot"), help="the few-shot study's demos and checkpoints")
    ap.add_argument("--reps", type=int, default=400, help="chunks per arm (default 400)")
    ap.add_argument("--entries", type=int, default=17_240, help="bank entries when the study's demos are missing (its size)")
    ap.add_argument("--quick", action="store_true", help="60 chunks per arm")
    args = ap.parse_args(argv)
    if args.reps < 1 or args.entries < 1:
        ap.error(f"--reps {args.reps} and --entries {args.entries} must be >= 1")
    reps = 60 if args.quick else args.reps
    print(f"few-shot hot path ({reps} chunks per arm, interleaved, 1 thread)")
    res = bench_chunks(Path(args.work), reps, args.entries)
    src = "the study's checkpoints and bank" if res["real_models_and_bank"] else "untrained models, random bank"
    print(f"  {src}: action bank {res['bank_entries']} entries, gate bank {res['gate_bank_entries']} entries")
    for k, v in res["arms"].items():
        print(f"  {k:24s} p50 {v['p50_ms']:7.2f} ms  p90 {v['p90_ms']:7.2f} ms  p99 {v['p99_ms']:7.2f} ms")
    print(f"  mechanism / own model off (paired median): {res['ratio_mechanism_vs_own_off']:.2f}x; "
          f"/ base-m off: {res['ratio_mechanism_vs_base_off']:.2f}x; gate memory / base-m off: {res['ratio_gate_vs_base_off']:.2f}x")
    base, own, _ = models(Path(args.work))
    wires = [reply_bytes(n, own.cfg.horizon, own.cfg.action_dim, base.cfg.n_experts) for n in (own.cfg.retrieval_cond, 4)]
    for w in wires:
        print(f"  reply, top-{w['top_n']}: gates only {w['gate_reply']} B, actions only {w['action_reply']} B, gates + actions "
              f"{w['gate_and_action_reply']} B (+{w['added_by_actions']} B; raw actions {w['top_n']} x {w['L']} x {w['A']} x 4 = "
              f"{w['action_raw_bytes']} B); no values {w['no_values']} B")
    path = save("fewshot", {**res, "replies": wires})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
