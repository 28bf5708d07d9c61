"""Memory-service benchmarks (issue 2), each against a baseline measured in the same run.

    python bench/bench_memory.py            # full run, about 1-2 minutes on 2 cores
    python bench/bench_memory.py --quick    # fewer samples
    python bench/bench_memory.py --quick --serve workers hybrid   # memd --serve modes to compare
    python bench/bench_memory.py --roundtrip-only                 # the interleaved round trips only (~1 min)
    python bench/bench_memory.py --throughput-only                # 8 clients: memd against a bare echo served alike (~1 min)

Bank: M = 1000, d = 256, N = 5, L = 16, top-8.  Prints one line per figure with its target and
writes bench/results/memory.json.

* echo: a bare Zenoh get/reply with the same request and reply sizes (python queryable replying
  from its callback, in its own process) — the transport floor;
* retrieval round trip p50/p99 through MemoryClient to a real skillmemo-memd, and its ratio to
  the echo;
* server-side retrieval latency (what memd's stats report) and the bare in-process compute;
* server CPU per retrieval (memd's own thread-CPU count) and MemoryClient CPU per retrieval
  (the calling thread; a bare get of the echo beside it);
* throughput with 8 concurrent client processes (and the server's and clients' CPU per query),
  against a bare Zenoh echo served the same way (a router-mode queryable handing each query to a
  worker thread, as memd does, with memd's request and reply sizes) in interleaved rounds: the
  ratio memd / echo;
* zenoh's low-latency transport (``--low-latency``, QoS off) side by side: a second memd and a
  second echo with it, interleaved in the same rounds as the ordinary ones;
* ``session.get`` per call against a ``session.declare_querier`` declared once per key (the
  querier fixes its timeout and congestion control at declaration), on the bare echo and on
  the same encoded retrieval sent straight to memd, interleaved in the same rounds;
* the other ``--serve`` modes of memd, each in its own memd, with the same load;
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
import zenoh

from skillmemo.protocol import keys as keys_mod
from skillmemo.protocol import wire
from skillmemo.client.client import MemoryClient
from skillmemo.protocol.errors import MemoryUnavailable
from skillmemo.protocol.schema import BankSchema, Provenance
from skillmemo.client.session import ZenohArgs

M, D, N, L, TOP = 1000, 256, 5, 16, 8

ECHO_SERVER = textwrap.dedent(
    """
    import queue, sys, threading, zenoh
    from skillmemo.client.session import ZenohArgs
    ep, size, mode, ll = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4] == "1"
    reply = b"x" * size
    s = ZenohArgs(mode="router", listen=[ep], low_latency=ll).open()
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
    import sys, time, json, numpy as np, zenoh
    from skillmemo.client.client import MemoryClient
    from skillmemo.protocol.errors import MemoryUnavailable
    ep, dur, d, kind, req_size = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), sys.argv[5], int(sys.argv[6])
    rng = np.random.default_rng(int(sys.argv[4]))
    qs = rng.normal(size=(64, d)).astype(np.float32)
    payload = b"q" * req_size
    DROP = zenoh.CongestionControl.DROP

    def echo(c, timeout):  # the bare echo: the same session, request size, deadline and congestion control
        for rep in c.session.get("echo/bench", payload=payload, timeout=timeout, congestion_control=DROP):
            if rep.ok is None:
                raise MemoryUnavailable("echo: no answer within the deadline")
            return rep.ok.payload.to_bytes()
        raise MemoryUnavailable("echo: no route yet")

    with MemoryClient(ep, mode="peer", timeout=5) as c:
        if kind == "memd":
            c.retrieve("bench", qs[0], 8, "fs")
            c.timeout = RETRIEVE_TIMEOUT  # a robot's deadline (sent from the calling thread, CongestionControl.DROP)
            call = lambda i: c.retrieve("bench", qs[i % 64], 8, "fs")
        else:
            t_end = time.monotonic() + 10
            while True:  # until the route to the echo is known
                try:
                    echo(c, 5.0)
                    break
                except MemoryUnavailable:
                    if time.monotonic() > t_end:
                        raise
                    time.sleep(0.01)
            call = lambda i: echo(c, RETRIEVE_TIMEOUT)
        missed = 0
        print("ready", flush=True)
        sys.stdin.readline()
        n, t0, lat = 0, time.perf_counter(), []
        c0, tc0 = time.process_time(), time.thread_time()
        while time.perf_counter() - t0 < dur:
            t = time.perf_counter()
            try:
                call(n)
            except MemoryUnavailable:
                missed += 1
            lat.append(time.perf_counter() - t)
            n += 1
        el = time.perf_counter() - t0
        cpu, tcpu = time.process_time() - c0, time.thread_time() - tc0
    print(json.dumps({"n": n, "elapsed": el, "p50": float(np.median(lat)), "p99": float(np.percentile(lat, 99)),
                      "cpu_s": cpu, "thread_cpu_s": tcpu, "missed": missed}))
    """
).replace("RETRIEVE_TIMEOUT", "0.1")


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


def _load(endpoint: str, dur: float, n_clients: int, kind: str, req_size: int) -> list[dict]:
    """Closed-loop calls from ``n_clients`` processes for ``dur`` seconds: each client's counts."""
    procs = [subprocess.Popen([sys.executable, "-c", LOAD_CLIENT, endpoint, str(dur), str(D), str(s), kind, str(req_size)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for s in range(n_clients)]
    try:
        for p in procs:
            if p.stdout.readline().strip() != "ready":
                raise RuntimeError(f"a load client of {endpoint} ({kind}) exited with {p.wait()} before it was ready")
        for p in procs:
            p.stdin.write("go\n")
            p.stdin.flush()
        return [json.loads(p.communicate(timeout=120)[0]) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


def _load_summary(rounds: list[list[dict]]) -> dict:
    """One figure from one or more rounds of :func:`_load` (the rounds' calls over their wall times)."""
    outs = [o for r in rounds for o in r]
    total = sum(o["n"] for o in outs)
    el = sum(max(o["elapsed"] for o in r) for r in rounds)
    return {"qps": total / el, "client_p50_us": float(np.median([o["p50"] for o in outs]) * 1e6),
            "client_p99_us": float(max(o["p99"] for o in outs) * 1e6),
            # CPU of the client processes (every thread, Zenoh's included) and of the calling threads
            "client_cpu_us_per_query": sum(o["cpu_s"] for o in outs) / total * 1e6,
            "client_thread_cpu_us_per_query": sum(o["thread_cpu_s"] for o in outs) / total * 1e6,
            "missed_deadline": sum(o["missed"] for o in outs), "rounds": len(rounds)}


def throughput(endpoint: str, dur: float, n_clients: int = 8) -> dict:
    """Closed-loop retrievals from ``n_clients`` processes for ``dur`` seconds."""
    return _load_summary([_load(endpoint, dur, n_clients, "memd", 0)])


def throughput_vs_echo(memd_endpoint: str, req_size: int, rep_size: int, dur: float, rounds: int = 2,
                       n_clients: int = 8) -> dict:
    """``n_clients`` throughput of memd against a bare Zenoh echo served the same way (a router-mode
    session listening on its own port, the query handed to one of 4 worker threads as memd hands
    it over, a reply of memd's reply size; its clients send the request size from the calling
    thread with the same 100 ms deadline and CongestionControl.DROP), in ``rounds`` interleaved
    rounds of ``dur / rounds`` s each, the order reversed every other round.  ``ratio``: memd's
    retrievals per second over the echo's calls per second."""
    eport = free_port()
    echo_ep = f"tcp/127.0.0.1:{eport}"
    proc = subprocess.Popen([sys.executable, "-c", ECHO_SERVER, echo_ep, str(rep_size), "worker", "0"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        if proc.stdout.readline().strip() != "ready":
            raise RuntimeError(f"the echo server on {echo_ep} exited with {proc.wait()} before it was ready")
        got = {"memd": [], "echo": []}
        for r in range(rounds):
            for kind in (("echo", "memd") if r % 2 == 0 else ("memd", "echo")):
                got[kind].append(_load(memd_endpoint if kind == "memd" else echo_ep, dur / rounds, n_clients, kind, req_size))
    finally:
        proc.stdin.close()
        proc.terminate()
        proc.wait(10)
    memd, echo = _load_summary(got["memd"]), _load_summary(got["echo"])
    return {"memd": memd, "echo_worker": echo, "ratio": memd["qps"] / echo["qps"], "clients": n_clients,
            "request_bytes": req_size, "reply_bytes": rep_size}


def message_sizes(client, q) -> tuple[int, int]:
    """Bytes of one retrieval request (``q`` (d,), top-8) and of memd's reply to it."""
    req = len(wire.encode(wire.RetrieveRequest(v=wire.SCHEMA_VERSION, q=wire.array(q), top_n=TOP,
                                               feature_space="fs", deadline_ms=5000.0, sent_at=time.time())))
    [r] = client.retrieve("bench", q, TOP, "fs")
    return req, len(wire.encode(wire.RetrieveReply(results=[wire.result_wire(r)])))


def server_cpu(client) -> dict:
    """memd's own count: thread CPU time spent handling small requests, and how many."""
    s = client.server_stats()["server"]
    return {"cpu_s": s["cpu_s"], "requests": s["cpu_requests"]}


def cpu_per_request(before: dict, after: dict) -> float:
    n = after["requests"] - before["requests"]
    return (after["cpu_s"] - before["cpu_s"]) / max(n, 1) * 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--serve", nargs="+", default=["hybrid", "workers", "inline"],
                    help="memd --serve modes to compare (the first is the one under test)")
    ap.add_argument("--roundtrip-only", action="store_true",
                    help="only the interleaved round trips (echo, get vs querier, retrieval); results in memory-roundtrip.json")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds of the round-trip measurement")
    ap.add_argument("--throughput-only", action="store_true",
                    help="only the 8-client throughput of memd against a bare echo served the same way, interleaved; "
                         "results in memory-throughput.json")
    ap.add_argument("--seconds", type=float, default=20.0,
                    help="with --throughput-only: seconds of load on each side, split over --rounds rounds (default 20)")
    ap.add_argument("--clients", type=int, default=8, help="with --throughput-only: client processes on each side (default 8)")
    args = ap.parse_args(argv)
    if args.throughput_only:
        return _throughput_only(args)
    res_load = {"loadavg_start": os.getloadavg()}
    n_rt = 500 if args.quick else 3000
    rng = np.random.default_rng(0)
    keys, vals = bank_data(rng)
    queries = keys[:64] + 0.3 * rng.normal(size=(64, D)).astype(np.float32)
    res: dict = {"bank": {"M": M, "d": D, "N": N, "L": L, "top_n": TOP}, **res_load}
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
    memd = MemdProcess(tmp / "memd", extra_args=("--serve", args.serve[0])).start()
    ll_memd = MemdProcess(tmp / "memd-ll", extra_args=("--serve", args.serve[0], "--low-latency")).start()
    try:
        # the low-latency memd: its bank loaded by an ordinary client (the link negotiates the
        # ordinary transport, which fragments), queried by a low-latency one, as a robot would
        with ll_memd.client() as c_ll:
            c_ll.create_bank(BankSchema("bench", D, N, L, "fs", capacity=M, delta=0.0))
            c_ll.insert("bench", keys, vals, Provenance("bench"), "fs")
        ll_client = MemoryClient(zenoh_args=ZenohArgs(mode="peer", connect=[ll_memd.endpoint], low_latency=True), timeout=0.1)
        for _ in range(50):
            ll_client.retrieve("bench", queries[0], TOP, "fs", timeout=5)
        client = MemoryClient(memd.endpoint, mode="peer", timeout=5)
        # retrievals go out as a robot's do: a 100 ms deadline, so from the calling thread with
        # CongestionControl.DROP (a deadline >= BLOCK_FROM_S would route every call through the
        # client's sender thread, a hand-over that costs ~100 us of client CPU)
        rclient = MemoryClient(memd.endpoint, mode="peer", timeout=0.1)
        client.create_bank(BankSchema("bench", D, N, L, "fs", capacity=M, delta=0.0))
        t = time.perf_counter()
        client.insert("bench", keys, vals, Provenance("bench"), "fs")
        res["batch_insert_1000_s"] = time.perf_counter() - t
        req_size, rep_size = message_sizes(client, queries[0])
        rclient.retrieve("bench", queries[0], TOP, "fs")
        res["sizes"] = {"request_bytes": req_size, "reply_bytes": rep_size}

        # bare echoes with the same sizes, in their own processes, measured now, interleaved with
        # the retrievals so all three see the same machine state
        echoes = {}
        for mode in ("callback", "worker", "callback-ll"):
            eport = free_port()
            ll = mode.endswith("-ll")
            proc = subprocess.Popen([sys.executable, "-c", ECHO_SERVER, f"tcp/127.0.0.1:{eport}", str(rep_size), mode.removesuffix("-ll"),
                                     "1" if ll else "0"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
            assert proc.stdout.readline().strip() == "ready"
            echoes[mode] = (proc, MemoryClient(zenoh_args=ZenohArgs(mode="peer", connect=[f"tcp/127.0.0.1:{eport}"], low_latency=ll),
                                               timeout=5))
        payload = b"q" * req_size
        # the same calls through a querier declared once per key (timeout and congestion control
        # fixed at declaration: Querier.get takes neither)
        echo_q = echoes["callback"][1].session.declare_querier("echo/bench", timeout=5,
                                                               congestion_control=zenoh.CongestionControl.DROP)
        raw_session = rclient.session
        rkey = keys_mod.bank_key("bench", "retrieve")
        raw_q = raw_session.declare_querier(rkey, timeout=0.1, congestion_control=zenoh.CongestionControl.DROP)
        raw_reqs = [wire.encode(wire.RetrieveRequest(v=wire.SCHEMA_VERSION, q=wire.array(queries[j]), top_n=TOP, feature_space="fs"))
                    for j in range(64)]

        missed = {"retrieve": 0, "raw": 0}

        def first_reply(replies):
            for rep in replies:
                if rep.ok is None:  # Zenoh's timeout (100 ms) on a loaded machine: counted, not fatal
                    missed["raw"] += 1
                    return None
                return wire.decode_reply(wire.RetrieveReply, rep.ok.payload.to_bytes())
            missed["raw"] += 1
            return None

        def robot_call(c):
            """A robot's retrieval: a 100 ms deadline; a miss (a loaded machine) is counted, not fatal."""
            try:
                c.retrieve("bench", queries[next(k) % 64], TOP, "fs")
            except MemoryUnavailable:
                missed["retrieve"] += 1

        def echo_querier():
            for rep in echo_q.get(payload=payload):
                return rep.ok.payload.to_bytes()
            raise RuntimeError("no echo")

        def echo_call(ec):
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                for rep in ec.session.get("echo/bench", payload=payload, timeout=5):
                    return rep.ok.payload.to_bytes()
                time.sleep(0.005)  # no route yet
            raise RuntimeError("no echo")

        lat = {"callback": [], "worker": [], "callback-ll": [], "retrieve": [], "retrieve-ll": [],
               "echo-querier": [], "raw-get": [], "raw-querier": []}
        k = iter(range(10**9))
        first_reply(raw_q.get(payload=raw_reqs[0]))  # the querier's route
        cpu0 = server_cpu(client)
        ccpu = ecpu = 0.0
        R = args.rounds
        for _ in range(R):
            for mode, (_, ec) in echoes.items():
                e0 = time.thread_time()
                lat[mode] += time_calls(lambda: echo_call(ec), n_rt // R, warm=0)
                if mode == "callback":
                    ecpu += time.thread_time() - e0
            lat["echo-querier"] += time_calls(echo_querier, n_rt // R, warm=0)
            c0 = time.thread_time()
            lat["retrieve"] += time_calls(lambda: robot_call(rclient), n_rt // R, warm=0)
            ccpu += time.thread_time() - c0
            lat["raw-get"] += time_calls(lambda: first_reply(raw_session.get(
                rkey, payload=raw_reqs[next(k) % 64], timeout=0.1, congestion_control=zenoh.CongestionControl.DROP)), n_rt // R, warm=0)
            lat["raw-querier"] += time_calls(lambda: first_reply(raw_q.get(payload=raw_reqs[next(k) % 64])), n_rt // R, warm=0)
            lat["retrieve-ll"] += time_calls(lambda: robot_call(ll_client), n_rt // R, warm=0)
        echo_q.undeclare()
        raw_q.undeclare()
        res["missed_100ms_deadline"] = missed["retrieve"]
        res["missed_100ms_deadline_raw"] = missed["raw"]
        res["server_cpu_us_per_retrieval"] = cpu_per_request(cpu0, server_cpu(client))
        res["client_thread_cpu_us_per_retrieval"] = ccpu / (n_rt // R * R) * 1e6
        res["echo_client_thread_cpu_us"] = ecpu / (n_rt // R * R) * 1e6  # the same for a bare get: the floor
        # get per call vs one querier per key: the bare echo, and the encoded retrieval straight to memd
        res["querier"] = {"echo_get": summary_us(lat["callback"]), "echo_querier": summary_us(lat["echo-querier"]),
                          "retrieve_raw_get": summary_us(lat["raw-get"]), "retrieve_raw_querier": summary_us(lat["raw-querier"])}
        for proc, ec in echoes.values():
            ec.close()
            proc.terminate()
            proc.wait(10)
        res["echo"] = summary_us(lat["callback"])
        res["echo_worker_handover"] = summary_us(lat["worker"])
        res["retrieve_roundtrip"] = summary_us(lat["retrieve"])
        res["roundtrip_ratio_p50"] = res["retrieve_roundtrip"]["p50_us"] / res["echo"]["p50_us"]
        res["low_latency"] = {"echo": summary_us(lat["callback-ll"]), "retrieve_roundtrip": summary_us(lat["retrieve-ll"])}
        res["low_latency"]["roundtrip_ratio_p50"] = res["low_latency"]["retrieve_roundtrip"]["p50_us"] / res["echo"]["p50_us"]
        res["low_latency"]["vs_ordinary_p50"] = res["low_latency"]["retrieve_roundtrip"]["p50_us"] / res["retrieve_roundtrip"]["p50_us"]
        ll_client.close()
        st = client.stats("bench")
        res["server_side_retrieve"] = st["latency_us"]
        if args.roundtrip_only:
            client.close()
            rclient.close()
            return _report_roundtrip(res, args)

        cpu0 = server_cpu(client)
        tv = throughput_vs_echo(memd.endpoint, req_size, rep_size, 3.0 if args.quick else 6.0)
        res["throughput_8_clients"] = {**tv["memd"], "server_cpu_us_per_query": cpu_per_request(cpu0, server_cpu(client)),
                                       "echo_worker": tv["echo_worker"], "ratio_to_echo": tv["ratio"]}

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
        rclient.close()
    finally:
        memd.close()
        ll_memd.close()

    # --- the other serve modes, measured now with the same load (memd --serve) -------------
    res["serve_modes"] = {}
    for i, mode in enumerate(args.serve[1:]):
        with MemdProcess(tmp / f"memd-{mode}", extra_args=("--serve", mode)).start() as m2:
            c2 = m2.client()
            c2.create_bank(BankSchema("bench", D, N, L, "fs", capacity=M, delta=0.0))
            c2.insert("bench", keys, vals, Provenance("bench"), "fs")
            c2.retrieve("bench", queries[0], TOP, "fs")
            c2.timeout = 0.1
            k2 = iter(range(10**9))
            cpu0 = server_cpu(c2)
            rt2 = time_calls(lambda: c2.retrieve("bench", queries[next(k2) % 64], TOP, "fs"), n_rt // 2, warm=20)
            cpu1 = server_cpu(c2)
            tp = throughput(m2.endpoint, 3.0 if args.quick else 6.0)
            tp["server_cpu_us_per_query"] = cpu_per_request(cpu1, server_cpu(c2))
            res["serve_modes"][mode] = {"retrieve_roundtrip": summary_us(rt2), "server_cpu_us_per_retrieval": cpu_per_request(cpu0, cpu1),
                                        "throughput_8_clients": tp}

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
    tp = res["throughput_8_clients"]
    res["loadavg_end"] = os.getloadavg()
    lines = [
        f"load average at start {res['loadavg_start'][0]:.1f}, at end {res['loadavg_end'][0]:.1f}; memd --serve {args.serve[0]}",
        f"bare zenoh echo ({res['sizes']['request_bytes']} B -> {res['sizes']['reply_bytes']} B)  p50 {ec_['p50_us']:.0f} us  p99 {ec_['p99_us']:.0f} us",
        f"echo via worker thread   p50 {res['echo_worker_handover']['p50_us']:.0f} us  p99 {res['echo_worker_handover']['p99_us']:.0f} us  (memd's hand-over, no work)",
        f"retrieval round trip     p50 {rt['p50_us']:.0f} us  p99 {rt['p99_us']:.0f} us   ratio p50 {res['roundtrip_ratio_p50']:.2f}x echo  "
        f"[target <= 1.5x: {verdict(res['roundtrip_ratio_p50'], 1.5)}; p99 <= 1000 us: {verdict(rt['p99_us'], 1000)}]",
        f"server-side retrieval    p50 {res['server_side_retrieve']['p50']:.0f} us  p99 {res['server_side_retrieve']['p99']:.0f} us  "
        f"(in-process compute p50 {res['inprocess_retrieve']['p50_us']:.0f} us)",
        f"server CPU per retrieval {res['server_cpu_us_per_retrieval']:.0f} us (thread CPU inside memd, closed loop) "
        f"[target <= 120 us: {verdict(res['server_cpu_us_per_retrieval'], 120)}]",
        f"client CPU per retrieval {res['client_thread_cpu_us_per_retrieval']:.0f} us (calling thread) "
        f"(a bare echo get: {res['echo_client_thread_cpu_us']:.0f} us) [target <= 50 us: {verdict(res['client_thread_cpu_us_per_retrieval'], 50)}]",
        f"8 client processes       {tp['qps']:.0f} retrievals/s (p50 {tp['client_p50_us']:.0f} us; server CPU {tp['server_cpu_us_per_query']:.0f} us/query, "
        f"client CPU {tp['client_cpu_us_per_query']:.0f} us/query all threads, {tp['client_thread_cpu_us_per_query']:.0f} calling thread; "
        f"{tp['missed_deadline']} past the 100 ms deadline)  "
        f"[target >= 4000: {verdict(tp['qps'], 4000, False)}]; a bare echo served the same way {tp['echo_worker']['qps']:.0f}/s: "
        f"memd / echo {tp['ratio_to_echo']:.2f}",
        f"durable single insert    p50 {res['single_insert_ack']['p50_us'] / 1e3:.2f} ms  p99 {res['single_insert_ack']['p99_us'] / 1e3:.2f} ms  "
        f"[target p50 <= 5 ms: {verdict(res['single_insert_ack']['p50_us'], 5000)}]",
        f"batched insert           {res['batch_insert_entries_per_s']:.0f} entries/s  [target >= 20000: {verdict(res['batch_insert_entries_per_s'], 20000, False)}]",
        f"low-latency transport    echo p50 {res['low_latency']['echo']['p50_us']:.0f} us p99 {res['low_latency']['echo']['p99_us']:.0f} us; "
        f"retrieval p50 {res['low_latency']['retrieve_roundtrip']['p50_us']:.0f} us p99 {res['low_latency']['retrieve_roundtrip']['p99_us']:.0f} us "
        f"= {res['low_latency']['roundtrip_ratio_p50']:.2f}x the ordinary echo, {res['low_latency']['vs_ordinary_p50']:.2f}x the ordinary retrieval "
        f"[target <= 1.5x echo: {verdict(res['low_latency']['roundtrip_ratio_p50'], 1.5)}]",
        *[f"--serve {mode:8s}       round trip p50 {r['retrieve_roundtrip']['p50_us']:.0f} us p99 {r['retrieve_roundtrip']['p99_us']:.0f} us, "
          f"server CPU {r['server_cpu_us_per_retrieval']:.0f} us; 8 clients {r['throughput_8_clients']['qps']:.0f}/s "
          f"(server CPU {r['throughput_8_clients']['server_cpu_us_per_query']:.0f} us/query)" for mode, r in res["serve_modes"].items()],
        f"start-up, 100k entries   {res['startup_100k_s']['process_to_ready']:.2f} s to ready (store load {res['startup_100k_s']['load_only']:.2f} s)  "
        f"[target <= 3 s: {verdict(res['startup_100k_s']['process_to_ready'], 3)}]",
    ]
    res["report"] = lines
    print("\n".join(lines))
    print(f"wrote {save('memory', res)}")
    return 0


def _throughput_only(args) -> int:
    """The --throughput-only run: memd (the first --serve mode) with the bench bank, 8 client
    processes against it and against a bare echo served the same way, in interleaved rounds."""
    rng = np.random.default_rng(0)
    keys, vals = bank_data(rng)
    res: dict = {"bank": {"M": M, "d": D, "N": N, "L": L, "top_n": TOP}, "serve": args.serve[0], "loadavg_start": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="skillmemo-bench-") as tmp, \
            MemdProcess(Path(tmp) / "memd", extra_args=("--serve", args.serve[0])).start() as memd:
        client = memd.client()
        client.create_bank(BankSchema("bench", D, N, L, "fs", capacity=M, delta=0.0))
        client.insert("bench", keys, vals, Provenance("bench"), "fs")
        req_size, rep_size = message_sizes(client, keys[0])
        cpu0 = server_cpu(client)
        tv = throughput_vs_echo(memd.endpoint, req_size, rep_size, args.seconds, rounds=args.rounds, n_clients=args.clients)
        tv["memd"]["server_cpu_us_per_query"] = cpu_per_request(cpu0, server_cpu(client))
    res.update(tv)
    res["loadavg_end"] = os.getloadavg()
    m, e = tv["memd"], tv["echo_worker"]
    lines = [
        f"load average at start {res['loadavg_start'][0]:.1f}, at end {res['loadavg_end'][0]:.1f}; memd --serve {args.serve[0]}; "
        f"{args.rounds} interleaved rounds, {args.seconds:g} s of load on each side",
        f"{args.clients} client processes, closed loop, 100 ms deadline ({req_size} B -> {rep_size} B):",
        f"  memd (MemoryClient.retrieve)   {m['qps']:.0f} retrievals/s  (client p50 {m['client_p50_us']:.0f} us; server CPU "
        f"{m['server_cpu_us_per_query']:.0f} us/query; {m['missed_deadline']} past the deadline)  "
        f"[target >= 4000: {verdict(m['qps'], 4000, False)}]",
        f"  bare Zenoh echo, served alike   {e['qps']:.0f} calls/s  (client p50 {e['client_p50_us']:.0f} us; {e['missed_deadline']} past the deadline)",
        f"  memd / echo                     {tv['ratio']:.2f}",
    ]
    res["report"] = lines
    print("\n".join(lines))
    print(f"wrote {save('memory-throughput', res)}")
    return 0


def _report_roundtrip(res: dict, args) -> int:
    """The --roundtrip-only report: echo, get vs querier, retrieval, side by side."""
    res["loadavg_end"] = os.getloadavg()
    rt, ec_, q = res["retrieve_roundtrip"], res["echo"], res["querier"]
    lines = [
        f"load average at start {res['loadavg_start'][0]:.1f}, at end {res['loadavg_end'][0]:.1f}; memd --serve {args.serve[0]}; "
        f"{args.rounds} interleaved rounds",
        f"bare zenoh echo ({res['sizes']['request_bytes']} B -> {res['sizes']['reply_bytes']} B)  get p50 {ec_['p50_us']:.0f} us p99 {ec_['p99_us']:.0f} us; "
        f"querier p50 {q['echo_querier']['p50_us']:.0f} us p99 {q['echo_querier']['p99_us']:.0f} us",
        f"encoded retrieval straight to memd  get p50 {q['retrieve_raw_get']['p50_us']:.0f} us p99 {q['retrieve_raw_get']['p99_us']:.0f} us; "
        f"querier p50 {q['retrieve_raw_querier']['p50_us']:.0f} us p99 {q['retrieve_raw_querier']['p99_us']:.0f} us",
        f"retrieval round trip (MemoryClient)  p50 {rt['p50_us']:.0f} us  p99 {rt['p99_us']:.0f} us   ratio p50 {res['roundtrip_ratio_p50']:.2f}x echo  "
        f"[target <= 1.5x: {verdict(res['roundtrip_ratio_p50'], 1.5)}]",
        f"low-latency retrieval p50 {res['low_latency']['retrieve_roundtrip']['p50_us']:.0f} us = {res['low_latency']['roundtrip_ratio_p50']:.2f}x the ordinary echo",
        f"server-side retrieval p50 {res['server_side_retrieve']['p50']:.0f} us; server CPU per retrieval {res['server_cpu_us_per_retrieval']:.0f} us; "
        f"client CPU {res['client_thread_cpu_us_per_retrieval']:.0f} us (bare echo get {res['echo_client_thread_cpu_us']:.0f} us); "
        f"{res['missed_100ms_deadline']} retrievals past their 100 ms deadline",
    ]
    res["report"] = lines
    print("\n".join(lines))
    print(f"wrote {save('memory-roundtrip', res)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
