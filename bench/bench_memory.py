"""Memory-service benchmarks (issue 2), each against a baseline measured in the same run.

    python bench/bench_memory.py            # full run, about 1-2 minutes on 2 cores
    python bench/bench_memory.py --quick    # fewer samples

Bank: M = 1000, d = 256, N = 5, L = 16, top-8.  Prints one line per figure with its target and
writes bench/results/memory.json.

* echo: a bare Zenoh get/reply with the same request and reply sizes (python queryable replying
  from its callback, in its own process) — the transport floor;
* retrieval round trip p50/p99 through MemoryClient to a real skillmemo-memd, and its ratio to
  the echo;
* server-side retrieval latency (what memd's stats report) and the bare in-process compute;
* throughput with 8 concurrent client processes;
* durable single-insert acknowledgement, batched insert rate;
* start-up time of memd with 100,000 stored entries.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

from _common import save, summary_us, verdict

from skillmemo.memory_server.process import MemdProcess, free_port
from skillmemo.memory_server.local import LocalMemory
from skillmemo.protocol import codec
from skillmemo.protocol.client import MemoryClient
from skillmemo.protocol.schema import BankSchema, Provenance

M, D, N, L, TOP = 1000, 256, 5, 16, 8

ECHO_SERVER = textwrap.dedent(
    """
    import queue, sys, threading, zenoh
    from skillmemo.protocol.session import ZenohArgs
    ep, size, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    reply = b"x" * size
    s = ZenohArgs(mode="router", listen=[ep]).open()
    if mode == "callback":          # the floor: reply from Zenoh's own thread
        def cb(q):
            with q:
                q.reply(q.key_expr, reply)
    else:                           # the same hand-over to a worker thread as memd
        jobs = queue.SimpleQueue()
        def work():
            while True:
                q = jobs.get()
                with q:
                    q.reply(q.key_expr, reply)
        for _ in range(4):
            threading.Thread(target=work, daemon=True).start()
        cb = jobs.put
    qa = s.declare_queryable("echo/**", cb)
    print("ready", flush=True)
    sys.stdin.read()
    """
)

LOAD_CLIENT = textwrap.dedent(
    """
    import sys, time, json, numpy as np
    from skillmemo.protocol.client import MemoryClient
    ep, dur, d = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
    rng = np.random.default_rng(int(sys.argv[4]))
    qs = rng.normal(size=(64, d)).astype(np.float32)
    with MemoryClient(ep, mode="peer", timeout=5) as c:
        c.retrieve("bench", qs[0], 8, "fs")
        print("ready", flush=True)
        sys.stdin.readline()
        n, t0, lat = 0, time.perf_counter(), []
        while time.perf_counter() - t0 < dur:
            t = time.perf_counter()
            c.retrieve("bench", qs[n % 64], 8, "fs")
            lat.append(time.perf_counter() - t)
            n += 1
        el = time.perf_counter() - t0
    print(json.dumps({"n": n, "elapsed": el, "p50": float(np.median(lat)), "p99": float(np.percentile(lat, 99))}))
    """
)


def bank_data(rng, m=M):
    keys = rng.normal(size=(m, D)).astype(np.float32)
    vals = rng.dirichlet(np.ones(N), size=(m, L)).astype(np.float32)
    return keys, vals


def time_calls(fn, n, warm=50):
    for _ in range(warm):
        fn()
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def throughput(endpoint: str, dur: float, n_clients: int = 8) -> dict:
    """Closed-loop retrievals from ``n_clients`` processes for ``dur`` seconds."""
    procs = [subprocess.Popen([sys.executable, "-c", LOAD_CLIENT, endpoint, str(dur), str(D), str(s)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for s in range(n_clients)]
    for p in procs:
        assert p.stdout.readline().strip() == "ready"
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    outs = [json.loads(p.communicate(timeout=120)[0]) for p in procs]
    total = sum(o["n"] for o in outs)
    el = max(o["elapsed"] for o in outs)
    return {"qps": total / el, "client_p50_us": float(np.median([o["p50"] for o in outs]) * 1e6),
            "client_p99_us": float(max(o["p99"] for o in outs) * 1e6)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    n_rt = 500 if args.quick else 3000
    rng = np.random.default_rng(0)
    keys, vals = bank_data(rng)
    queries = keys[:64] + 0.3 * rng.normal(size=(64, D)).astype(np.float32)
    res: dict = {"bank": {"M": M, "d": D, "N": N, "L": L, "top_n": TOP}}
    tmp = Path(tempfile.mkdtemp(prefix="skillmemo-bench-"))

    # --- in-process compute (no transport) ----------------------------------------------
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1):
        local = LocalMemory()
        local.create_bank(BankSchema("bench", D, N, L, "fs", capacity=M, delta=0.0))
        local.insert("bench", keys, vals, Provenance("bench"), "fs")
        i = iter(range(10**9))
        comp = time_calls(lambda: local.retrieve("bench", queries[next(i) % 64], TOP, "fs"), n_rt)
    res["inprocess_retrieve"] = summary_us(comp)

    # --- the memd under test ------------------------------------------------------------
    memd = MemdProcess(tmp / "memd").start()
    try:
        client = MemoryClient(memd.endpoint, mode="peer", timeout=5)
        client.create_bank(BankSchema("bench", D, N, L, "fs", capacity=M, delta=0.0))
        t = time.perf_counter()
        client.insert("bench", keys, vals, Provenance("bench"), "fs")
        res["batch_insert_1000_s"] = time.perf_counter() - t
        req_size = len(codec.encode({"q": queries[0], "top_n": TOP, "feature_space": "fs", "delta": None}))
        [r] = client.retrieve("bench", queries[0], TOP, "fs")
        rep_size = len(codec.encode({"results": [r.to_wire()]}))
        res["sizes"] = {"request_bytes": req_size, "reply_bytes": rep_size}

        # bare echoes with the same sizes, in their own processes, measured now, interleaved with
        # the retrievals so all three see the same machine state
        echoes = {}
        for mode in ("callback", "worker"):
            eport = free_port()
            proc = subprocess.Popen([sys.executable, "-c", ECHO_SERVER, f"tcp/127.0.0.1:{eport}", str(rep_size), mode],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            assert proc.stdout.readline().strip() == "ready"
            echoes[mode] = (proc, MemoryClient(f"tcp/127.0.0.1:{eport}", mode="peer", timeout=5))
        payload = b"q" * req_size

        def echo_call(ec):
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                for rep in ec.session.get("echo/bench", payload=payload, timeout=5):
                    return rep.ok.payload.to_bytes()
                time.sleep(0.005)  # no route yet
            raise RuntimeError("no echo")

        lat = {"callback": [], "worker": [], "retrieve": []}
        k = iter(range(10**9))
        for _ in range(5):
            for mode, (_, ec) in echoes.items():
                lat[mode] += time_calls(lambda: echo_call(ec), n_rt // 5, warm=20)
            lat["retrieve"] += time_calls(lambda: client.retrieve("bench", queries[next(k) % 64], TOP, "fs"), n_rt // 5, warm=20)
        for proc, ec in echoes.values():
            ec.close()
            proc.terminate()
            proc.wait(10)
        res["echo"] = summary_us(lat["callback"])
        res["echo_worker_handover"] = summary_us(lat["worker"])
        res["retrieve_roundtrip"] = summary_us(lat["retrieve"])
        res["roundtrip_ratio_p50"] = res["retrieve_roundtrip"]["p50_us"] / res["echo"]["p50_us"]
        st = client.stats("bench")
        res["server_side_retrieve"] = st["latency_us"]

        res["throughput_8_clients"] = throughput(memd.endpoint, 3.0 if args.quick else 6.0)

        # durable single insert ack
        client.create_bank(BankSchema("ins", D, N, L, "fs", capacity=100_000))
        j = iter(range(10**9))
        ins = time_calls(lambda: client.insert("ins", keys[next(j) % M], vals[0], Provenance("bench"), "fs"), 300 if args.quick else 1000, warm=20)
        res["single_insert_ack"] = summary_us(ins)
        # batched insert rate (5 batches of 5000 through the wire)
        bk, bv = bank_data(rng, 5000)
        t = time.perf_counter()
        for _ in range(5):
            client.insert("ins", bk, bv, Provenance("bench"), "fs")
        res["batch_insert_entries_per_s"] = 25_000 / (time.perf_counter() - t)
        client.close()
    finally:
        memd.close()

    # --- BLAS threads: the same load against a memd allowed two BLAS threads ---------------
    with MemdProcess(tmp / "memd", extra_args=("--blas-threads", "2")).start() as memd2:
        c2 = memd2.client()
        k2 = iter(range(10**9))
        rt2 = time_calls(lambda: c2.retrieve("bench", queries[next(k2) % 64], TOP, "fs"), n_rt // 2, warm=20)
        res["blas2"] = {"retrieve_roundtrip": summary_us(rt2), "throughput_8_clients": throughput(memd2.endpoint, 3.0 if args.quick else 6.0)}

    # --- start-up with 100k stored entries ----------------------------------------------
    big = tmp / "big"
    with LocalMemory(big) as m:
        m.create_bank(BankSchema("big", D, N, L, "fs", capacity=100_000))
        bk, bv = bank_data(rng, 10_000)
        for _ in range(10):
            m.insert("big", bk, bv, Provenance("bench"), "fs")
    starts = []
    for _ in range(2 if args.quick else 3):
        mp = MemdProcess(big)
        t = time.perf_counter()
        mp.start()
        starts.append(time.perf_counter() - t)
        c = mp.client()
        assert c.stats("big")["entries"] == 100_000
        mp.close()
    t0 = time.perf_counter()
    LocalMemory(big).close()
    res["startup_100k_s"] = {"process_to_ready": min(starts), "load_only": time.perf_counter() - t0}

    # --- report ---------------------------------------------------------------------------
    rt, ec_ = res["retrieve_roundtrip"], res["echo"]
    lines = [
        f"bare zenoh echo ({res['sizes']['request_bytes']} B -> {res['sizes']['reply_bytes']} B)  p50 {ec_['p50_us']:.0f} us  p99 {ec_['p99_us']:.0f} us",
        f"echo via worker thread   p50 {res['echo_worker_handover']['p50_us']:.0f} us  p99 {res['echo_worker_handover']['p99_us']:.0f} us  (memd's hand-over, no work)",
        f"retrieval round trip     p50 {rt['p50_us']:.0f} us  p99 {rt['p99_us']:.0f} us   ratio p50 {res['roundtrip_ratio_p50']:.2f}x echo  "
        f"[target <= 1.25x: {verdict(res['roundtrip_ratio_p50'], 1.25)}; p99 <= 2000 us: {verdict(rt['p99_us'], 2000)}]",
        f"server-side retrieval    p50 {res['server_side_retrieve']['p50']:.0f} us  p99 {res['server_side_retrieve']['p99']:.0f} us  "
        f"(in-process compute p50 {res['inprocess_retrieve']['p50_us']:.0f} us) [target p50 <= 100 us: {verdict(res['server_side_retrieve']['p50'], 100)}]",
        f"8 client processes       {res['throughput_8_clients']['qps']:.0f} retrievals/s  [target >= 3000: {verdict(res['throughput_8_clients']['qps'], 3000, False)}]",
        f"durable single insert    p50 {res['single_insert_ack']['p50_us'] / 1e3:.2f} ms  p99 {res['single_insert_ack']['p99_us'] / 1e3:.2f} ms  "
        f"[target p50 <= 5 ms: {verdict(res['single_insert_ack']['p50_us'], 5000)}]",
        f"batched insert           {res['batch_insert_entries_per_s']:.0f} entries/s  [target >= 20000: {verdict(res['batch_insert_entries_per_s'], 20000, False)}]",
        f"BLAS threads 2 vs 1      round trip p99 {res['blas2']['retrieve_roundtrip']['p99_us']:.0f} vs {rt['p99_us']:.0f} us, "
        f"8-client {res['blas2']['throughput_8_clients']['qps']:.0f} vs {res['throughput_8_clients']['qps']:.0f} retrievals/s",
        f"start-up, 100k entries   {res['startup_100k_s']['process_to_ready']:.2f} s to ready (store load {res['startup_100k_s']['load_only']:.2f} s)  "
        f"[target <= 3 s: {verdict(res['startup_100k_s']['process_to_ready'], 3)}]",
    ]
    res["report"] = lines
    print("\n".join(lines))
    print(f"wrote {save('memory', res)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
