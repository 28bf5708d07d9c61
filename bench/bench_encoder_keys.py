"""Retrieval on keys from a trained policy's encoder: exact vs IVF (vs faiss when installed).

    python bench/bench_encoder_keys.py            # grown to 1e5 and 1e6 keys; ~6-10 min on 2 cores, first run
    python bench/bench_encoder_keys.py --quick    # 1e5 only
    python bench/bench_encoder_keys.py --sizes 100000,300000 --alpha 0.25

What it does (everything cached under ``runs/bench-encoder-keys/``, which is not in git):

1. demos: ``skillmemo-sim collect`` of every all_pairs task (the key episodes, which are also
   the policy's training set: 20 pairs, ``--key-episodes`` each, train seeds) and held-out
   episodes of every pair (2 each, train seeds from 500: the queries);
2. a small policy (study/research/prechecks.py's SMALL model at latent_dim 256, the default key size)
   trained for ``--steps`` steps on one thread on the key episodes; a checkpoint already there
   is loaded instead;
3. real keys: every key episode through the encoder, cut into segments of L = horizon steps with
   stride 1 (overlapping; key = the segment's mean latent, the paper's layout); queries: the
   per-step latents h_t of the held-out episodes, as the runtime queries at a chunk start;
4. growth to M keys by perturbing: each grown key is a random real key plus Gaussian noise of
   expected norm ``alpha`` x the median nearest-neighbour distance between the real keys (each
   real key kept once, as is); values are the source key's;
5. per M, in-process through ``Bank.retrieve`` with the lock held (1 BLAS thread): single-query
   p50 of exact and IVF and recall@8 of IVF against exact; then the recall / latency curve over
   ``--nprobes`` of ours and of faiss-cpu ``IndexIVFFlat`` with the same nlist (search call
   only), query by query in turn, and the latency of each at recall@8 0.95 and 0.99, when
   ``import faiss`` works (never a dependency).

The real keys alone (M = the real count) are measured too.  Writes
bench/results/encoder_keys.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from _common import at_recall, faiss_ivf, p50_interleaved, recall_at, save, verdict

from skillmemo.memory_server.bank import Bank
from skillmemo.protocol.schema import BankSchema

ROOT = Path(__file__).resolve().parent.parent
WORK = ROOT / "runs" / "bench-encoder-keys"
TOP = 8
MODEL = {"latent_dim": 256, "channels": 32, "n_blocks": 2, "encoder_hidden": 128, "expert_hidden": 64, "router_hidden": 64,
         "moe_after_block": 0}  # study/research/prechecks.py SMALL, with the default key size


def collect(out: Path, tasks: str, episodes: int, seed_offset: int) -> Path:
    if not (out / "collect.json").exists():
        subprocess.run([sys.executable, "-m", "skillmemo.sim_bridge.cli", "collect", "--tasks", tasks, "--episodes",
                        str(episodes), "--seed-offset", str(seed_offset), "--out", str(out), "--quiet"], check=True)
    return out


def checkpoint(demos: Path, steps: int, episodes: int) -> Path:
    ckpt = WORK / f"policy-{steps}-e{episodes}.pt"
    if ckpt.exists():
        return ckpt
    from skillmemo.policy_client.checkpoint import save_checkpoint
    from skillmemo.policy_client.config import TrainConfig
    from skillmemo.policy_client.trainer import train_policy

    tc = TrainConfig(steps=steps, seed=0, progress=False, num_threads=1, log_every=100)
    res, ds = train_policy(str(demos), MODEL, tc)
    save_checkpoint(ckpt, res.policy, tc, ds.task_names, extra={"history": res.history, "seconds": res.seconds})
    print(f"trained {steps} steps in {res.seconds:.0f} s (final mse {res.history[-1]['mse']:.4f})", flush=True)
    return ckpt


def encoder_keys(ckpt: Path, key_demos: Path, query_demos: Path) -> dict:
    """Real keys (S, d) / values (S, L, N) from the key episodes and queries (Q, d), cached."""
    cache = WORK / f"keys-{ckpt.stem}.npz"
    if cache.exists():
        z = np.load(cache)
        return {k: z[k] for k in z.files}
    import torch

    from skillmemo.policy_client.checkpoint import load_checkpoint
    from skillmemo.policy_client.dataset import load_episodes
    from skillmemo.policy_client.memory import segment, trajectory_features

    torch.set_num_threads(1)
    policy, _ = load_checkpoint(ckpt)
    L = policy.cfg.horizon
    keys, values, queries = [], [], []
    for ep in load_episodes(str(key_demos)):
        h, g = trajectory_features(policy, ep.obs, ep.task_tokens)  # (T, d), (T, N)
        k, v, _ = segment(h, g, L, stride=1)  # (S_e, d), (S_e, L, N)
        keys.append(k)
        values.append(v)
    for ep in load_episodes(str(query_demos)):
        h, _ = trajectory_features(policy, ep.obs, ep.task_tokens)  # (T, d)
        queries.append(h)
    out = {"keys": np.concatenate(keys), "values": np.concatenate(values), "queries": np.concatenate(queries)}
    np.savez(cache, **out)
    return out


def nn_distance(keys: np.ndarray, rng, sample: int = 2000) -> float:
    """Median Euclidean distance from a sample of keys to their nearest other key."""
    pick = rng.choice(len(keys), min(sample, len(keys)), replace=False)
    sq = (keys**2).sum(axis=1)  # (S,)
    d2 = sq[pick, None] + sq[None] - 2.0 * keys[pick] @ keys.T  # (P, S)
    d2[np.arange(len(pick)), pick] = np.inf
    return float(np.median(np.sqrt(np.maximum(d2.min(axis=1), 0.0))))


def grow(keys: np.ndarray, values: np.ndarray, m: int, scale: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """m keys: the real ones once, then random real keys plus N(0, (scale / sqrt(d))^2 I) noise."""
    S, d = keys.shape
    if m <= S:
        return keys[:m], values[:m]
    src = np.concatenate([np.arange(S), rng.integers(0, S, m - S)])  # (m,)
    out = keys[src]  # (m, d)
    for a in range(S, m, 100_000):
        b = min(m, a + 100_000)
        out[a:b] += (scale / np.sqrt(d)) * rng.standard_normal((b - a, d), dtype=np.float32)
    return out, values[src]


def make_bank(kind: str, keys: np.ndarray, values: np.ndarray) -> Bank:
    m, d = keys.shape
    _, L, N = values.shape
    b = Bank(BankSchema(f"b-{kind}", d, N, L, "fs", capacity=m, delta=-1.0, index=kind))
    b.load_arrays(np.arange(1, m + 1), keys, values, np.full(m, time.time()), np.zeros(m), np.zeros(m, np.int64),
                  np.zeros(m, np.int64), np.zeros(m, np.int64), np.zeros(m, np.int64),
                  np.full(m, "r", object), np.full(m, "t", object), np.full(m, "e", object))
    return b


def p50_us(fn, qs: np.ndarray, n: int) -> float:
    return p50_interleaved([fn], qs, n)[0]


def one_size(keys: np.ndarray, values: np.ndarray, qs: np.ndarray, n_q: int, nprobes: list[int], rng) -> dict:
    """Exact and IVF banks over ``keys``; the IVF's default nprobe, then the recall / latency
    curve over ``nprobes`` of ours (``Bank.retrieve`` and ``IVFIndex.search``) and of faiss
    IndexIVFFlat at the same nlist, query by query in turn."""
    m = len(keys)
    t = time.perf_counter()
    ivf = make_bank("ivf", keys, values)
    out: dict = {"M": m, "ivf_build_s": time.perf_counter() - t, "ivf_info": ivf.index.info()}
    ex = make_bank("exact", keys, values)
    out["exact_p50_us"] = p50_us(lambda q: ex.retrieve(q, TOP, -1.0, 1.0), qs, n_q if m < 1_000_000 else max(30, n_q // 10))
    out["ivf_p50_us"] = p50_us(lambda q: ivf.retrieve(q, TOP, -1.0, 1.0), qs, n_q)
    ref = ex._ids[ex.index.search(qs, TOP, ex._ids[:m])[0]]  # (Q, 8) entry ids
    ids = ivf._ids[:m]
    out["recall_at_8"] = recall_at(ref, ivf._ids[ivf.index.search(qs, TOP, ids)[0]])
    del ex
    default_np = ivf.index.nprobe
    try:
        fi, fb = faiss_ivf(keys, ivf.index.nlist, rng)  # optional, never a dependency
    except ImportError:
        fi, out["faiss"] = None, None
    else:
        out["faiss"] = {"build_s": fb}
    ours, theirs = [], []
    for p in nprobes:  # ours and faiss query by query in turn, so load drift hits both curves alike
        ivf.index.nprobe = p
        fns = [lambda q: ivf.retrieve(q, TOP, -1.0, 1.0), lambda q: ivf.index.search(q, TOP, ids)]
        if fi is not None:
            fi.nprobe = p
            fns.append(lambda q: fi.search(q, TOP))
        us = p50_interleaved(fns, qs, n_q)
        ours.append({"nprobe": p, "bank_p50_us": us[0], "search_p50_us": us[1],
                     "recall_at_8": recall_at(ref, ivf._ids[ivf.index.search(qs, TOP, ids)[0]])})
        if fi is not None:
            theirs.append({"nprobe": p, "search_p50_us": us[2], "recall_at_8": recall_at(ref, fi.search(qs, TOP)[1] + 1)})
        print(f"    nprobe {p:>3}: ours bank {ours[-1]['bank_p50_us']:6.0f} us search {ours[-1]['search_p50_us']:6.0f} us "
              f"recall {ours[-1]['recall_at_8']:.3f}" + (f" | faiss {theirs[-1]['search_p50_us']:6.0f} us recall "
                                                         f"{theirs[-1]['recall_at_8']:.3f}" if theirs else ""), flush=True)
    out["curve"] = {"ours": ours, "faiss": theirs}
    if theirs:
        d = next(x for x in theirs if x["nprobe"] == default_np) if default_np in nprobes else None
        out["faiss"].update({"p50_us": d["search_p50_us"], "recall_at_8": d["recall_at_8"]} if d else {})
        out["at_recall"] = {}
        for target in (0.95, 0.99):
            f, o = at_recall(theirs, target, "search_p50_us"), at_recall(ours, target, "search_p50_us")
            ob = at_recall(ours, target, "bank_p50_us")
            out["at_recall"][str(target)] = {"faiss": f, "ours_search": o, "ours_bank": ob,
                                             "ratio_search": o["interp_us"] / f["interp_us"] if o and f else None,
                                             "ratio_bank": ob["interp_us"] / f["interp_us"] if ob and f else None}
    del ivf, fi
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="grow to 1e5 only")
    ap.add_argument("--sizes", default=None, help="comma list of grown sizes (default 100000,1000000)")
    ap.add_argument("--alpha", type=float, default=0.5, help="perturbation norm / median nearest-neighbour distance")
    ap.add_argument("--steps", type=int, default=300, help="training steps of the policy")
    ap.add_argument("--key-episodes", type=int, default=20, help="key episodes per all_pairs task")
    ap.add_argument("--queries", type=int, default=256, help="query latents measured")
    ap.add_argument("--nprobes", default="1,2,4,8,16,32", help="nprobe values of the recall / latency curve")
    ap.add_argument("--out", default="encoder_keys", help="results name: bench/results/<out>.json")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")] if args.sizes else ([100_000] if args.quick else [100_000, 1_000_000])
    n_q = 100 if args.quick else 300
    nprobes = [int(x) for x in args.nprobes.split(",")]
    WORK.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    key_demos = collect(WORK / f"demos-keys-{args.key_episodes}", "all_pairs", args.key_episodes, 0)
    query_demos = collect(WORK / "demos-queries", "all_pairs", 2, 500)
    t1 = time.perf_counter()
    ckpt = checkpoint(key_demos, args.steps, args.key_episodes)
    t2 = time.perf_counter()
    data = encoder_keys(ckpt, key_demos, query_demos)
    t3 = time.perf_counter()
    rng = np.random.default_rng(0)
    real, vals = data["keys"], data["values"]  # (S, d), (S, L, N)
    qs = data["queries"][rng.choice(len(data["queries"]), min(args.queries, len(data["queries"])), replace=False)]
    qs = (qs / np.linalg.norm(qs, axis=1, keepdims=True)).astype(np.float32)  # (Q, d) unit
    nn = nn_distance(real, rng)
    norms = np.linalg.norm(real, axis=1)
    res: dict = {"d": int(real.shape[1]), "L": int(vals.shape[1]), "N": int(vals.shape[2]), "top_n": TOP, "blas_threads": 1,
                 "real_keys": int(len(real)), "queries": int(len(qs)), "alpha": args.alpha, "nn_median": nn,
                 "key_norm_median": float(np.median(norms)), "steps": args.steps, "checkpoint": str(ckpt.relative_to(ROOT)),
                 "seconds": {"collect": t1 - t0, "train": t2 - t1, "features": t3 - t2}, "sizes": []}
    lines = [f"{len(real)} real keys (d={real.shape[1]}) from {args.key_episodes} episodes x 20 pairs, {len(qs)} queries; "
             f"median NN distance {nn:.3f} (median key norm {np.median(norms):.2f}); grown by noise of norm {args.alpha} x NN"]
    print(lines[-1], flush=True)
    res["load_start"] = open("/proc/loadavg").read().split()[:3]
    with threadpool_limits(1):
        for m in [len(real)] + sizes:
            keys, values = grow(real, vals, m, args.alpha * nn, rng)
            print(f"M={m}:", flush=True)
            r = one_size(keys, values, qs, n_q, nprobes, rng)
            del keys, values
            res["sizes"].append(r)
            f = r["faiss"]
            lines.append(
                f"M={m:>8}: exact p50 {r['exact_p50_us']:8.0f} us  ivf p50 {r['ivf_p50_us']:6.0f} us "
                f"({r['ivf_p50_us'] / r['exact_p50_us']:.3f}x) at nprobe {r['ivf_info']['nprobe']}  recall@8 "
                f"{r['recall_at_8']:.3f}  nlist {r['ivf_info']['nlist']}  build {r['ivf_build_s']:.1f} s  | "
                + (f"faiss build {f['build_s']:.1f} s" if f else "faiss: not installed"))
            for t, row in (r.get("at_recall") or {}).items():
                def fmt(x):
                    return f"{x['interp_us']:.0f} us" if x else "not reached"
                goal = 1.25 if t == "0.95" else 1.5
                lines.append(f"    at recall@8 {t}: faiss {fmt(row['faiss'])}, ours search {fmt(row['ours_search'])}, "
                             f"bank {fmt(row['ours_bank'])}" + (f"; ours / faiss: search {row['ratio_search']:.2f}x "
                             f"[<= {goal}x: {verdict(row['ratio_search'], goal)}], bank {row['ratio_bank']:.2f}x"
                             if row["ratio_search"] is not None else ""))
            print("\n".join(lines[-3:]), flush=True)
    res["load_end"] = open("/proc/loadavg").read().split()[:3]
    res["seconds"]["total"] = time.perf_counter() - t0
    res["report"] = lines
    print(f"total {res['seconds']['total']:.0f} s")
    print(f"wrote {save(args.out, res)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
