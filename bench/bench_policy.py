"""Policy-side benchmarks: chunk inference latency, memory-fusion overhead, training throughput.

Run: ``python bench/bench_policy.py`` (add ``--quick`` for a short smoke run).  Prints the figures
and writes ``bench/results/policy.json``.

* Chunk inference: one chunk = encode + gate + DDIM sampling (``ModelConfig.ddim_steps``) at the
  default model size, batch 1, torch pinned to 1 thread; target p50 <= 20 ms.  Also for N in
  {1, 2, 3, 5, 8} experts (N = 1 is the plain DP baseline).
* Fusion overhead, excluding network, in the same run and interleaved with the memory-off chunk
  (bank M = 1000, d = 256, N = 5, L = 16, top-4, in-process LocalMemory):
  (a) the target figure: the client-side cost of memory through the deadline worker thread (the
      path used for a remote memory), i.e. the chunk time minus the time blocked waiting for the
      answer (which stands for network + server), minus the memory-off chunk (paired median);
  (b) the whole chunk with the bank searched inline in the control thread, minus memory off, so
      (b) also includes the bank's validation and search;
  (c) the whole chunk through the worker thread, wait included;
  (d) the fusion math alone (align + mean + convex mix + top-k renorm) in a warm loop.
* The same through a real ``skillmemo-memd`` on loopback (MemoryClient, worker thread, 50 ms
  deadline): the target figure is the chunk minus the time blocked on the answer, against memory
  off (paired median); the round trip itself is reported beside it.
* Mid-episode chunks (``bench_remote_steady``): memory off, a real memd waited for, and a real
  memd with ``FusionConfig.prefetch`` (the last chunk's answer, never waited for), round-robin in
  one episode each: the chunk with memory against memory off, paired (target <= +10 %).
* Training throughput: samples/s of the full loss (DDPM + load balancing + z + PID) at the
  default size, batch 64, 1 thread and 2 threads.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from skillmemo.memory_server.local import LocalMemory  # noqa: E402
from skillmemo.policy_client.config import FusionConfig, ModelConfig, TrainConfig  # noqa: E402
from skillmemo.policy_client.dataset import EpisodeDataset  # noqa: E402
from skillmemo.policy_client.fusion import fuse, memory_prior  # noqa: E402
from skillmemo.policy_client.runtime import SkillMemoPolicy  # noqa: E402
from skillmemo.policy_client.trainer import Trainer, build_policy  # noqa: E402
from skillmemo.protocol.episodes import Episode  # noqa: E402
from skillmemo.protocol.schema import BankSchema, Provenance  # noqa: E402

_DEFAULT = ModelConfig()
OBS_DIM, ACT_DIM, VOCAB = _DEFAULT.obs_dim, _DEFAULT.action_dim, _DEFAULT.task_vocab  # sim_bridge's sizes (ModelConfig defaults)
RESULTS = Path(__file__).parent / "results" / "policy.json"


def fill_bench_bank(mem, pol, cfg, fs, rng, L: int = 16, M: int = 1000) -> np.ndarray:
    """Bank "bench" with M entries whose keys scatter around the policy's latent q of a zero
    observation; returns q (d,)."""
    mem.create_bank(BankSchema("bench", key_dim=cfg.latent_dim, n_experts=cfg.n_experts, segment_len=L, feature_space=fs, capacity=M))
    with torch.no_grad():
        q = pol.encode(torch.zeros(1, cfg.obs_steps, OBS_DIM), torch.zeros(1, len(VOCAB), dtype=torch.long))[0].numpy()
    keys = (q[None] + rng.normal(0, 0.3, (M, cfg.latent_dim))).astype(np.float32)  # (M, d)
    vals = rng.dirichlet(np.ones(cfg.n_experts), (M, L)).astype(np.float32)  # (M, L, N)
    mem.insert("bench", keys, vals, [Provenance("bench")] * M, fs)
    return q


def pct(xs, q) -> float:
    return float(np.percentile(np.asarray(xs) * 1e3, q))


def summary(xs) -> dict:
    return {"p50_ms": pct(xs, 50), "p90_ms": pct(xs, 90), "p99_ms": pct(xs, 99), "n": len(xs)}


def synthetic_episodes(n: int, T: int = 60, seed: int = 0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        obs = np.cumsum(rng.normal(0, 0.05, (T, OBS_DIM)), 0).astype(np.float32)
        act = np.tanh(rng.normal(0, 1, (T, ACT_DIM))).astype(np.float32)
        tok = np.array([i % VOCAB[0], (i // VOCAB[0]) % VOCAB[1]])
        eps.append(Episode(obs, act, f"task{tok[0]}-{tok[1]}", tok, True, np.arange(T) * 0.1, f"e{i}"))
    return eps


def model_cfg(**kw) -> ModelConfig:
    return ModelConfig(**{"obs_dim": OBS_DIM, "action_dim": ACT_DIM, "task_vocab": VOCAB, **kw})


def time_runtime_chunk(rt: SkillMemoPolicy, obs: np.ndarray) -> float:
    """Seconds for the act() that plans a new chunk (the first act after a reset)."""
    rt.reset("t", np.zeros(len(VOCAB), np.int64))
    t0 = time.perf_counter()
    rt.act(obs)
    return time.perf_counter() - t0


def bench_inference(reps: int) -> dict:
    """Chunk latency for N in {1, 2, 3, 5, 8}, round-robin so machine load hits every N alike."""
    obs = np.zeros(OBS_DIM, np.float32)
    runtimes, cfgs, params = {}, {}, {}
    for n in (1, 2, 3, 5, 8):
        cfgs[n] = model_cfg(n_experts=n, top_k=min(2, n))
        pol = build_policy(cfgs[n], seed=0).eval()
        params[n] = sum(p.numel() for p in pol.parameters())
        runtimes[n] = SkillMemoPolicy(pol, None, FusionConfig(use_memory=False))
        for _ in range(5):
            time_runtime_chunk(runtimes[n], obs)
    times: dict[int, list[float]] = {n: [] for n in runtimes}
    for _ in range(reps):
        for n, rt in runtimes.items():
            times[n].append(time_runtime_chunk(rt, obs))
    out = {}
    for n in runtimes:
        r = out[f"N={n}"] = summary(times[n]) | {"params": params[n], "ddim_steps": cfgs[n].ddim_steps}
        print(f"  chunk inference N={n}: p50 {r['p50_ms']:.2f} ms  p90 {r['p90_ms']:.2f} ms  p99 {r['p99_ms']:.2f} ms"
              f"  ({r['params'] / 1e6:.2f} M params, {r['ddim_steps']} DDIM steps)")
    return out


def bench_fusion(reps: int) -> dict:
    cfg = model_cfg()
    pol = build_policy(cfg, seed=0).eval()
    fs = pol.feature_space()
    mem = LocalMemory()
    rng = np.random.default_rng(0)
    obs = np.zeros(OBS_DIM, np.float32)
    q = fill_bench_bank(mem, pol, cfg, fs, rng)

    off = SkillMemoPolicy(pol, None, FusionConfig(use_memory=False))
    inline = SkillMemoPolicy(pol, mem, FusionConfig(bank="bench", delta=-1.0, top_n=4, deadline_s=0.0))
    threaded = SkillMemoPolicy(pol, mem, FusionConfig(bank="bench", delta=-1.0, top_n=4, deadline_s=0.05))
    for rt in (off, inline, threaded):
        for _ in range(5):
            time_runtime_chunk(rt, obs)
    t_off, t_in, t_th, t_client, t_wait, t_fuse = [], [], [], [], [], []
    for _ in range(reps):  # interleaved, so machine load affects all three alike
        t_off.append(time_runtime_chunk(off, obs))
        t_in.append(time_runtime_chunk(inline, obs))
        t_th.append(time_runtime_chunk(threaded, obs))
        tm = threaded.last_timing_ms
        t_wait.append(tm["wait"] / 1e3)
        t_fuse.append(tm["fuse"] / 1e3)
        t_client.append(t_th[-1] - tm["wait"] / 1e3)  # the chunk minus the time blocked on the answer
    assert inline.counters["ok"] > 0 and threaded.counters["ok"] > 0, (inline.counters, threaded.counters)
    # (a) client-side fusion math alone, on a result already received
    [res] = mem.retrieve("bench", q, 4, fs, -1.0)
    with torch.no_grad():
        gate = pol.moe.gate(torch.from_numpy(q[None]))
    t_math = []
    for _ in range(reps * 20):
        t0 = time.perf_counter()
        prior = memory_prior(res.values, cfg.horizon)
        fused = fuse(gate.probs, torch.from_numpy(prior), 0.5)
        pol.moe.weights_for(gate, fused)
        t_math.append(time.perf_counter() - t0)
    # the bank's own retrieval (validation + search), for reference
    t_ret = []
    for _ in range(reps * 5):
        t0 = time.perf_counter()
        mem.retrieve("bench", q, 4, fs, -1.0)
        t_ret.append(time.perf_counter() - t0)
    p_off = pct(t_off, 50)
    out = {
        "chunk_memory_off": summary(t_off),
        "chunk_inline_local_memory": summary(t_in),
        "chunk_threaded_local_memory": summary(t_th),
        "fusion_math": summary(t_math),
        "local_retrieve": summary(t_ret),
        "overhead_fusion_math_pct": 100 * pct(t_math, 50) / p_off,
        "overhead_inline_pct": 100 * (pct(t_in, 50) - p_off) / p_off,
        "overhead_threaded_pct": 100 * (pct(t_th, 50) - p_off) / p_off,
        # median of the paired differences (each rep runs off / inline / threaded back to back)
        "overhead_inline_paired_pct": 100 * float(np.median(np.subtract(t_in, t_off))) * 1e3 / p_off,
        "overhead_threaded_paired_pct": 100 * float(np.median(np.subtract(t_th, t_off))) * 1e3 / p_off,
        # client side only (excluding the wait for the answer, i.e. network + server search), threaded path
        "threaded_wait": summary(t_wait),
        "threaded_fuse_in_chunk": summary(t_fuse),
        "overhead_client_paired_pct": 100 * float(np.median(np.subtract(t_client, t_off))) * 1e3 / p_off,
        "bank": {"M": 1000, "d": cfg.latent_dim, "N": cfg.n_experts, "L": 16, "top_n": 4},
    }
    print(f"  chunk, memory off:              p50 {p_off:.2f} ms")
    print(f"  chunk, LocalMemory inline:      p50 {pct(t_in, 50):.2f} ms  overhead {out['overhead_inline_pct']:+.1f} %"
          f" (paired median {out['overhead_inline_paired_pct']:+.1f} %)")
    print(f"  chunk, LocalMemory via thread:  p50 {pct(t_th, 50):.2f} ms  overhead {out['overhead_threaded_pct']:+.1f} %"
          f" (paired median {out['overhead_threaded_paired_pct']:+.1f} %)")
    print(f"  client side, excluding the wait for the answer (threaded): paired median "
          f"{out['overhead_client_paired_pct']:+.1f} %  (wait p50 {pct(t_wait, 50) * 1e3:.0f} us, fusion in the chunk p50 {pct(t_fuse, 50) * 1e3:.0f} us)")
    print(f"  fusion math alone, warm loop:   p50 {pct(t_math, 50) * 1e3:.1f} us  = {out['overhead_fusion_math_pct']:.2f} % of a chunk")
    print(f"  LocalMemory.retrieve (M=1000):  p50 {pct(t_ret, 50) * 1e3:.1f} us")
    for rt in (off, inline, threaded):
        rt.close()
    return out


@contextlib.contextmanager
def bench_memd(pol, cfg, fs, rng):
    """A real skillmemo-memd on loopback holding fill_bench_bank's bank; yields its MemoryClient."""
    import tempfile

    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.protocol.errors import MemoryUnavailable

    with tempfile.TemporaryDirectory() as tmp, MemdProcess(Path(tmp) / "memd").start() as memd:
        mem = memd.client(timeout=1.0)
        for _ in range(100):  # a fresh session may not have the route yet
            try:
                mem.list_banks()
                break
            except MemoryUnavailable:
                time.sleep(0.05)
        fill_bench_bank(mem, pol, cfg, fs, rng)
        yield mem


def bench_remote(reps: int) -> dict:
    """The same bank behind a real skillmemo-memd on loopback, queried through MemoryClient.

    ``wait`` is the time the control thread blocks on the answer (network + server); the
    client-side overhead is the chunk minus that wait, against the memory-off chunk (paired).
    """
    cfg = model_cfg()
    pol = build_policy(cfg, seed=0).eval()
    fs = pol.feature_space()
    rng = np.random.default_rng(0)
    obs = np.zeros(OBS_DIM, np.float32)
    with bench_memd(pol, cfg, fs, rng) as mem:
        off = SkillMemoPolicy(pol, None, FusionConfig(use_memory=False))
        remote = SkillMemoPolicy(pol, mem, FusionConfig(bank="bench", delta=-1.0, top_n=4, deadline_s=0.05))
        for rt in (off, remote):
            for _ in range(5):
                time_runtime_chunk(rt, obs)
        t_off, t_rem, t_wait, t_client, c_off, c_rem = [], [], [], [], [], []
        for _ in range(reps):
            c0 = time.process_time()
            t_off.append(time_runtime_chunk(off, obs))
            c1 = time.process_time()
            t_rem.append(time_runtime_chunk(remote, obs))
            c2 = time.process_time()
            c_off.append(c1 - c0)
            c_rem.append(c2 - c1)
            w = remote.last_timing_ms["wait"] / 1e3
            t_wait.append(w)
            t_client.append(t_rem[-1] - w)
        counters = dict(remote.counters)
        lat = list(remote.latencies_s)
        off.close()
        remote.close()
    p_off = pct(t_off, 50)
    out = {
        "chunk_memory_off": summary(t_off),
        "chunk_remote_memd": summary(t_rem),
        "wait": summary(t_wait),
        "retrieval_round_trip": summary(lat),
        "overhead_total_paired_pct": 100 * float(np.median(np.subtract(t_rem, t_off))) * 1e3 / p_off,
        "overhead_client_paired_pct": 100 * float(np.median(np.subtract(t_client, t_off))) * 1e3 / p_off,
        # CPU time of this process (all its threads, Zenoh's included) per chunk: what memory
        # costs the robot's computer, independent of waiting and of the server's own CPU
        "cpu_memory_off": summary(c_off),
        "cpu_remote_memd": summary(c_rem),
        "overhead_client_cpu_pct": 100 * (float(np.median(c_rem)) - float(np.median(c_off))) / float(np.median(c_off)),
        "statuses": counters,
    }
    print(f"  chunk, remote memd (loopback):  p50 {pct(t_rem, 50):.2f} ms  total overhead {out['overhead_total_paired_pct']:+.1f} %"
          f"  retrieval round trip p50 {pct(lat, 50) * 1e3:.0f} us, blocked wait p50 {pct(t_wait, 50) * 1e3:.0f} us")
    print(f"  client side excluding the wait (remote): paired median {out['overhead_client_paired_pct']:+.1f} %  statuses {counters}")
    print(f"  client CPU time per chunk: off {pct(c_off, 50):.2f} ms, with memd {pct(c_rem, 50):.2f} ms"
          f"  ({out['overhead_client_cpu_pct']:+.1f} %)")
    return out


def bench_remote_steady(reps: int, gap_s: float) -> dict:
    """Chunks in the middle of an episode, as a robot plans them: memory off, a real memd waited
    for (the default), and a real memd with ``FusionConfig.prefetch`` (the answer to the last
    chunk's query, never waited for), round-robin, ``gap_s`` between one runtime's chunks for the
    robot executing its Ta actions (0.4 s at 10 Hz and Ta 4 in the simulation; shorter here).
    Each chunk is the planning ``act()``; the other Ta - 1 ``act()`` calls pop the queue."""
    cfg = model_cfg()
    pol = build_policy(cfg, seed=0).eval()
    fs = pol.feature_space()
    rng = np.random.default_rng(0)
    obs = np.zeros(OBS_DIM, np.float32)
    ta = cfg.action_steps
    with bench_memd(pol, cfg, fs, rng) as mem:
        fc = dict(bank="bench", delta=-1.0, top_n=4, deadline_s=0.05)
        rts = {"off": SkillMemoPolicy(pol, None, FusionConfig(use_memory=False)),
               "memd": SkillMemoPolicy(pol, mem, FusionConfig(**fc)),
               "memd_prefetch": SkillMemoPolicy(pol, mem, FusionConfig(**fc, prefetch=True))}
        for rt in rts.values():
            rt.reset("t", np.zeros(len(VOCAB), np.int64))
        times: dict[str, list[float]] = {k: [] for k in rts}

        def chunk(rt) -> float:
            t0 = time.perf_counter()
            rt.act(obs)  # plans the chunk
            t = time.perf_counter() - t0
            for _ in range(ta - 1):
                rt.act(obs)
            return t

        for _ in range(5):
            for rt in rts.values():
                chunk(rt)
        for r in range(reps):
            for name in (list(rts) if r % 2 == 0 else list(rts)[::-1]):
                times[name].append(chunk(rts[name]))
                time.sleep(gap_s / len(rts))
        counters = {k: dict(rt.counters) for k, rt in rts.items() if k != "off"}
        lat = {k: list(rts[k].latencies_s) for k in counters}
        for rt in rts.values():
            rt.close()
    p_off = pct(times["off"], 50)
    out = {"gap_s": gap_s, "chunks": reps, "chunk": {k: summary(v) for k, v in times.items()}, "statuses": counters,
           "retrieval_round_trip": {k: summary(v) for k, v in lat.items()}}
    for k in counters:
        out[f"overhead_{k}_paired_pct"] = 100 * float(np.median(np.subtract(times[k], times["off"]))) * 1e3 / p_off
        print(f"  mid-episode chunk, {k}: p50 {pct(times[k], 50):.2f} ms against {p_off:.2f} ms off: "
              f"{out[f'overhead_{k}_paired_pct']:+.1f} % (paired median; target <= +10 %)  statuses {counters[k]}")
    return out


def bench_training(steps: int) -> dict:
    eps = synthetic_episodes(24)
    cfg = model_cfg()
    ds = EpisodeDataset(eps, cfg.obs_steps, cfg.horizon)
    out = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        for n in (5, 1):
            c = model_cfg(n_experts=n, top_k=min(2, n))
            pol = build_policy(c, ds, seed=0)
            Trainer(pol, ds, TrainConfig(steps=3, batch_size=64, progress=False)).train()  # warm-up
            res = Trainer(pol, ds, TrainConfig(steps=steps, batch_size=64, progress=False)).train()
            key = f"N={n},threads={threads}"
            out[key] = {"samples_per_s": res.samples_per_s, "steps": steps, "batch_size": 64}
            print(f"  training {key}: {res.samples_per_s:.0f} samples/s ({res.seconds / steps * 1e3:.1f} ms/step)")
    torch.set_num_threads(1)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    ap.add_argument("--out", default=str(RESULTS), help="where to write the JSON figures")
    ap.add_argument("--gap-ms", type=float, default=30.0, help="pause between one runtime's mid-episode chunks, the "
                    "robot executing its actions (default 30 ms; the simulation's 4 actions at 10 Hz take 400)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    reps = 30 if args.quick else 200
    print(f"policy benchmarks (torch {torch.__version__}, {os.cpu_count()} CPUs, 1 torch thread unless noted)")
    results = {
        "machine": {"python": sys.version.split()[0], "torch": torch.__version__, "cpus": os.cpu_count(), "platform": platform.platform()},
        "model": model_cfg().to_dict(),
        "inference": bench_inference(reps),
    }
    results["fusion"] = bench_fusion(reps)
    results["fusion_remote"] = bench_remote(reps)
    results["fusion_remote_steady"] = bench_remote_steady(reps, args.gap_ms / 1e3)
    results["training"] = bench_training(10 if args.quick else 40)
    p50 = results["inference"]["N=5"]["p50_ms"]
    results["targets"] = {
        "chunk_p50_le_20ms": p50 <= 20.0,
        "fusion_overhead_le_5pct": results["fusion_remote"]["overhead_client_paired_pct"] <= 5.0,
        "chunk_with_memd_le_10pct": results["fusion_remote_steady"]["overhead_memd_paired_pct"] <= 10.0,
        "chunk_with_memd_prefetch_le_10pct": results["fusion_remote_steady"]["overhead_memd_prefetch_paired_pct"] <= 10.0,
    }
    print(f"  targets: chunk p50 {p50:.2f} ms <= 20 ms: {results['targets']['chunk_p50_le_20ms']}; "
          f"client-side overhead with memd, excluding network {results['fusion_remote']['overhead_client_paired_pct']:.1f} % <= 5 %: {results['targets']['fusion_overhead_le_5pct']}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2))
    print(f"  wrote {out}")
    return results


if __name__ == "__main__":
    main()
