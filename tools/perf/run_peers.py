"""memd against the vector stores a lab could start instead: the same work on each, in one run.

    python tools/perf/run_peers.py                                   # memd, chroma, milvus at M = 1e3 and 1e5
    python tools/perf/run_peers.py --sizes 1000 --queries 500 --peers memd,chroma
    python tools/perf/run_peers.py --out /tmp/peers.json --rounds 5

Every peer is a real server process on loopback, started in a work directory and stopped at the
end whatever happens: memd (skillmemo-memd, through MemoryClient), a Chroma server (``chroma
run``, through chromadb.HttpClient) and Milvus Lite's standalone server (``milvus-lite server``,
through pymilvus).  They get the same seeded keys (clustered unit vectors, d = 256), the same L x N
gating sequences as values (memd's values; a payload field on the others, returned with every
hit) and the same queries, with cosine similarity everywhere.  For each bank size M:

1. inserts of M entries in batches of ``--batch``, batch by batch across the peers in turn
   (the order reversed every other batch): entries/s;
2. ``settle``: what each peer needs before its index covers every row (memd: its background index
   rebuild; Milvus: flush and indexing; Chroma: nothing), timed apart;
3. recall@8 of each peer against exact brute force over the same keys (a fast but wrong peer
   shows here), and a check that the values returned are the ones stored;
4. one client: top-8 latency p50/p99, query by query across the peers in turn (order reversed
   every other query), so that load drift hits them alike;
5. ``--clients`` client processes at once, closed loop, ``--queries`` searches each: aggregate
   throughput, p50 and p99 over every search; ``--rounds`` rounds, the peers' order reversed
   every other round, the median round reported;
6. single-entry inserts (a robot appending one segment), ``--single-inserts`` of them, interleaved.

Prints the load average at the start and the end, a table per M with each peer's ratio to memd
measured in the same run, and writes everything to ``--out`` (JSON).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm


HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from peers import PEERS, BankSpec, peer_class  # noqa: E402
from peers.workload import exact_top, make_bank, make_queries, recall_at_k  # noqa: E402

K = 8
N_EXPERTS, SEG_LEN = 5, 16  # the paper's preset: N = 5 experts, segments of L = 16 steps


def _csv(kind):
    def parse(s: str):
        try:
            return [kind(x) for x in s.split(",") if x.strip()]
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"{s!r}: {e}") from None
    return parse


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=_csv(lambda x: int(float(x))), default=[1000, 100000], help="bank sizes M (default 1000,100000)")
    ap.add_argument("--peers", type=_csv(str), default=list(PEERS), help=f"peers to run (default {','.join(PEERS)})")
    ap.add_argument("--clients", type=int, default=8, help="client processes of the concurrent phase (default 8)")
    ap.add_argument("--queries", type=int, default=2000, help="timed searches of the single client, and of each concurrent client (default 2000)")
    ap.add_argument("--warmup", type=int, default=50, help="untimed searches before each timed phase, per client (default 50)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the concurrent phase, the median reported (default 3)")
    ap.add_argument("--batch", type=int, default=1000, help="entries per insert call (default 1000)")
    ap.add_argument("--single-inserts", type=int, default=200, help="one-entry inserts timed after the searches (default 200)")
    ap.add_argument("--distinct-queries", type=int, default=256, help="distinct queries, cycled; recall is taken over all of them (default 256)")
    ap.add_argument("--dim", type=int, default=256, help="key dim d (default 256)")
    ap.add_argument("--clusters", type=int, default=64, help="clusters of the keys (default 64)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--memd-index", default="auto", choices=["auto", "exact", "ivf"], help="memd's bank index (default auto)")
    ap.add_argument("--memd-arg", action="append", default=[], metavar="FLAG",
                    help="a skillmemo-memd flag, repeatable (e.g. --memd-arg=--serve --memd-arg=workers)")
    ap.add_argument("--milvus-index", default="AUTOINDEX", help="Milvus Lite's index type (default AUTOINDEX; FLAT is exact)")
    ap.add_argument("--workdir", type=Path,
                    help="where the servers keep their data and logs (default: a new temp dir, removed after a run that "
                         "succeeds, kept after one that fails)")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "peers.json", help="JSON results (default tools/perf/results/peers.json)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars (they are off anyway when stderr is not a terminal)")
    args = ap.parse_args(argv)
    unknown = [p for p in args.peers if p not in PEERS]
    if unknown or not args.peers:
        ap.error(f"--peers: unknown {unknown} (known: {', '.join(PEERS)})" if unknown else "--peers: none given")
    if not args.sizes or min(args.sizes) < K:
        ap.error(f"--sizes: each M must be at least {K}")
    for name in ("clients", "queries", "rounds", "batch", "distinct_queries"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be at least 1")
    if args.warmup < 0 or args.single_inserts < 0:
        ap.error("--warmup and --single-inserts must be at least 0")
    return args


def _summary(lat_s) -> dict:
    us = np.asarray(lat_s, dtype=np.float64) * 1e6
    return {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
            "mean_us": float(us.mean()), "n": int(us.size)}


def _bar(args, **kw):
    return tqdm(disable=True if args.no_progress else None, leave=False, **kw)


def _start_peers(args, stack: contextlib.ExitStack, workdir: Path) -> dict:
    """Start every peer (each stopped when ``stack`` closes) and connect one client to each."""
    options = {"memd": {"index": args.memd_index, "extra_args": tuple(args.memd_arg)}, "milvus": {"index": args.milvus_index}}
    out = {}
    for name in args.peers:
        try:
            cls = peer_class(name)
        except ImportError as e:
            raise SystemExit(f"peer {name!r} needs its client library ({e}): pip install -e '.[peers]'") from None
        peer = stack.enter_context(cls(**options.get(name, {})))
        (workdir / name).mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        address = peer.start(workdir / name)
        started = time.perf_counter() - t
        client = stack.enter_context(cls.connect(address))
        out[name] = {"peer": peer, "address": address, "client": client, "start_s": started}
        print(f"  started {name}: {address} in {started:.1f} s", flush=True)
    return out


def _interleaved(names: list[str], n: int, step, bar=None) -> None:
    """``step(name, i)`` for i in range(n), every peer in turn, the order reversed every other i."""
    for i in range(n):
        for name in (names if i % 2 == 0 else names[::-1]):
            step(name, i)
        if bar is not None:
            bar.update(1)


def _insert_phase(args, peers, bank, keys, values) -> tuple[dict, dict]:
    names = list(peers)
    m = len(keys)
    starts = list(range(0, m, args.batch))
    times = {n: [] for n in names}
    ids = {n: np.empty(m, dtype=np.int64) for n in names}

    def step(name, i):
        s = starts[i]
        rows = np.arange(s, min(s + args.batch, m), dtype=np.int64)
        t = time.perf_counter()
        got = peers[name]["client"].insert(bank, rows, keys[rows], values[rows])
        times[name].append(time.perf_counter() - t)
        if len(got) != len(rows):
            raise RuntimeError(f"{name} returned {len(got)} ids for {len(rows)} rows inserted into {bank.name!r}")
        ids[name][rows] = got

    with _bar(args, total=len(starts), desc=f"M={m} insert", unit="batch") as bar:
        _interleaved(names, len(starts), step, bar)
    out = {}
    for name in names:
        total = float(sum(times[name]))
        out[name] = {"entries": m, "batch": args.batch, "seconds": total, "entries_per_s": m / total,
                     "batch_ms": {k.replace("_us", "_ms"): v / 1e3 for k, v in _summary(times[name]).items()}}
    return out, ids


def _row_maps(ids: dict) -> dict:
    """peer -> {peer id: workload row}."""
    return {name: dict(zip(a.tolist(), range(len(a)))) for name, a in ids.items()}


def _recall_phase(args, peers, bank, values, queries, exact, rows_of) -> dict:
    out = {}
    for name, p in peers.items():
        found = np.full((len(queries), K), -1, dtype=np.int64)
        values_ok = True
        for j, q in enumerate(queries):
            got, vals = p["client"].search(bank, q, K)
            if len(got) != K:
                raise RuntimeError(f"{name} returned {len(got)} hits for top-{K} in {bank.name!r}")
            rows = np.asarray([rows_of[name][int(i)] for i in got], dtype=np.int64)
            found[j] = rows
            values_ok &= bool(np.array_equal(vals, values[rows]))
        out[name] = {"recall_at_8": recall_at_k(exact, found), "values_match": values_ok, "queries": len(queries)}
    return out


def _single_client_phase(args, peers, bank, queries) -> dict:
    names = list(peers)
    lat = {n: [] for n in names}
    nq = len(queries)

    def warm(name, i):
        peers[name]["client"].search(bank, queries[i % nq], K)

    def step(name, i):
        t = time.perf_counter()
        peers[name]["client"].search(bank, queries[i % nq], K)
        lat[name].append(time.perf_counter() - t)

    _interleaved(names, args.warmup, warm)
    with _bar(args, total=args.queries, desc=f"{bank.name} 1 client", unit="q") as bar:
        _interleaved(names, args.queries, step, bar)
    out = {}
    for name in names:
        s = _summary(lat[name])
        out[name] = {**s, "qps": 1e6 / s["mean_us"]}
    return out


def _concurrent_once(args, name, address, bank, qpath: Path, workdir: Path, round_no: int) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), *filter(None, [os.environ.get("PYTHONPATH")])])}
    procs, logs = [], []
    try:
        for c in range(args.clients):
            spec = {"address": address, "bank": bank.to_json(), "queries": str(qpath), "k": K, "n": args.queries,
                    "warmup": args.warmup, "offset": c * 37}
            log = open(workdir / f"client-{name}-{bank.name}-r{round_no}-{c}.log", "wb")
            logs.append(log)
            procs.append(subprocess.Popen([sys.executable, "-m", "peers.loadgen", json.dumps(spec)], env=env, cwd=str(HERE),
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True))
        for c, p in enumerate(procs):
            line = p.stdout.readline().strip()
            if line != "ready":
                p.wait(30)
                raise RuntimeError(f"{name} client {c} did not get ready (exit {p.returncode}, said {line!r}): "
                                   f"{Path(logs[c].name).read_text(errors='replace')[-2000:]}")
        for p in procs:
            p.stdin.write("go\n")
            p.stdin.flush()
        outs = []
        for c, p in enumerate(procs):
            text, _ = p.communicate(timeout=3600)
            if p.returncode != 0:
                raise RuntimeError(f"{name} client {c} failed with exit {p.returncode}: "
                                   f"{Path(logs[c].name).read_text(errors='replace')[-2000:]}")
            outs.append(json.loads(text))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        for log in logs:
            log.close()
    wall = max(o["end"] for o in outs) - min(o["start"] for o in outs)
    lat = np.concatenate([o["lat_s"] for o in outs])
    return {**_summary(lat), "qps": lat.size / wall, "wall_s": wall, "clients": args.clients}


def _concurrent_phase(args, peers, bank, qpath, workdir) -> dict:
    names = list(peers)
    rounds = {n: [] for n in names}
    with _bar(args, total=args.rounds * len(names), desc=f"{bank.name} {args.clients} clients",
              unit="run") as bar:
        for r in range(args.rounds):
            for name in (names if r % 2 == 0 else names[::-1]):
                rounds[name].append(_concurrent_once(args, name, peers[name]["address"], bank, qpath, workdir, r))
                bar.update(1)
    out = {}
    for name, rs in rounds.items():
        mid = sorted(rs, key=lambda x: x["qps"])[len(rs) // 2]  # the median round by throughput
        out[name] = {"clients": args.clients, "qps": mid["qps"], "p50_us": mid["p50_us"], "p99_us": mid["p99_us"],
                     "rounds": rs}
    return out


def _single_insert_phase(args, peers, bank, m, rng_seed) -> dict:
    if args.single_inserts == 0:
        return {}
    keys, values = make_bank(args.single_inserts, args.dim, N_EXPERTS, SEG_LEN, clusters=args.clusters, seed=rng_seed)
    names = list(peers)
    lat = {n: [] for n in names}

    def step(name, i):
        row = np.asarray([m + i], dtype=np.int64)
        t = time.perf_counter()
        peers[name]["client"].insert(bank, row, keys[i:i + 1], values[i:i + 1])
        lat[name].append(time.perf_counter() - t)

    with _bar(args, total=args.single_inserts, desc=f"M={m} single inserts", unit="insert") as bar:
        _interleaved(names, args.single_inserts, step, bar)
    return {name: _summary(lat[name]) for name in names}


RATIO_FIELDS = [  # (label, path into a peer's results, higher is better)
    ("insert entries/s", ("insert", "entries_per_s"), True),
    ("1 client p50 us", ("single_client", "p50_us"), False),
    ("1 client p99 us", ("single_client", "p99_us"), False),
    ("1 client qps", ("single_client", "qps"), True),
    ("N concurrent qps", ("concurrent", "qps"), True),
    ("N concurrent p99 us", ("concurrent", "p99_us"), False),
    ("single insert p50 us", ("single_insert", "p50_us"), False),
]


def _get(d: dict, path):
    for p in path:
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d


def ratios(per_peer: dict) -> dict:
    """peer -> {field: peer's value / memd's}, for every peer, memd included (1.0); {} without memd."""
    if "memd" not in per_peer:
        return {}
    base = per_peer["memd"]
    out = {}
    for name, r in per_peer.items():
        out[name] = {}
        for label, path, _ in RATIO_FIELDS:
            a, b = _get(r, path), _get(base, path)
            out[name][label] = (a / b) if a is not None and b else None
    return out


def format_table(m: int, per_peer: dict, rat: dict, clients: int) -> str:
    """One row per figure, one column per peer: its value and its ratio to memd."""
    names = list(per_peer)
    w = 22
    note = ("x: the peer's value / memd's, same run; a latency below 1 or a throughput above 1 beats memd" if rat
            else "no memd in this run: no ratios")
    lines = [f"M = {m}  ({note})",
             f"{'':<24}" + "".join(f"{n:>{w}}" for n in names)]
    for label, path, _ in RATIO_FIELDS:
        cells = []
        for n in names:
            v, x = _get(per_peer[n], path), rat.get(n, {}).get(label)
            cell = "-" if v is None else f"{v:,.0f}" + ("" if x is None or n == "memd" else f" (x{x:.2f})")
            cells.append(f"{cell:>{w}}")
        lines.append(f"{label.replace('N concurrent', f'{clients} concurrent'):<24}" + "".join(cells))
    lines.append(f"{'recall@8 vs exact':<24}" + "".join(f"{per_peer[n]['recall']['recall_at_8']:>{w}.3f}" for n in names))
    return "\n".join(lines)


def run(args) -> dict:
    load_start = os.getloadavg()
    print(f"load average at start: {load_start[0]:.2f} {load_start[1]:.2f} {load_start[2]:.2f} "
          f"({os.cpu_count()} CPUs)", flush=True)
    workdir = args.workdir
    workdir.mkdir(parents=True, exist_ok=True)
    print(f"work dir (server data and logs): {workdir}", flush=True)
    res = {"benchmark": "peers", "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "platform": platform.platform()},
           "config": {"sizes": args.sizes, "peers": args.peers, "clients": args.clients, "queries": args.queries,
                      "warmup": args.warmup, "rounds": args.rounds, "batch": args.batch, "single_inserts": args.single_inserts,
                      "distinct_queries": args.distinct_queries, "dim": args.dim, "n_experts": N_EXPERTS, "seg_len": SEG_LEN,
                      "k": K, "clusters": args.clusters, "seed": args.seed, "metric": "cosine",
                      "memd_index": args.memd_index, "memd_args": args.memd_arg, "milvus_index": args.milvus_index},
           "loadavg_start": list(load_start), "sizes": {}}
    with contextlib.ExitStack() as stack:
        peers = _start_peers(args, stack, workdir)
        res["peers"] = {n: {**p["peer"].info(), "address": p["address"], "start_s": p["start_s"]} for n, p in peers.items()}
        for m in args.sizes:
            keys, values = make_bank(m, args.dim, N_EXPERTS, SEG_LEN, clusters=args.clusters, seed=args.seed + m)
            queries = make_queries(keys, args.distinct_queries, seed=args.seed + m + 1)
            exact = exact_top(keys, queries, K)
            qpath = workdir / f"queries-{m}.npy"
            np.save(qpath, queries)
            bank = BankSpec(f"skills_{m}", args.dim, N_EXPERTS, SEG_LEN, capacity=m + args.single_inserts)
            for p in peers.values():
                p["client"].create(bank)
            print(f"M = {m}: inserting", flush=True)
            inserted, ids = _insert_phase(args, peers, bank, keys, values)
            per = {n: {"insert": inserted[n]} for n in peers}
            for n, p in peers.items():
                t = time.perf_counter()
                p["client"].settle(bank)
                per[n]["settle_s"] = time.perf_counter() - t
                if (c := p["client"].count(bank)) != m:
                    raise RuntimeError(f"{n} holds {c} entries in {bank.name!r} after inserting {m}")
            print(f"M = {m}: recall, then 1 client, then {args.clients} clients", flush=True)
            for n, r in _recall_phase(args, peers, bank, values, queries, exact, _row_maps(ids)).items():
                per[n]["recall"] = r
            for n, r in _single_client_phase(args, peers, bank, queries).items():
                per[n]["single_client"] = r
            for n, r in _concurrent_phase(args, peers, bank, qpath, workdir).items():
                per[n]["concurrent"] = r
            for n, r in _single_insert_phase(args, peers, bank, m, args.seed + 2 * m + 7).items():
                per[n]["single_insert"] = r
            for n, p in peers.items():
                if (c := p["client"].count(bank)) != m + args.single_inserts:
                    raise RuntimeError(f"{n} holds {c} entries in {bank.name!r}, expected {m + args.single_inserts}")
            rat = ratios(per)
            res["sizes"][str(m)] = {"peers": per, "ratios_to_memd": rat}
            print(format_table(m, per, rat, args.clients), flush=True)
    load_end = os.getloadavg()
    res["loadavg_end"] = list(load_end)
    print(f"load average at end: {load_end[0]:.2f} {load_end[1]:.2f} {load_end[2]:.2f}", flush=True)
    return res


def _terminated(signum, frame):
    raise SystemExit(128 + signum)  # unwinds the stack: every server and client is stopped on the way out


def main(argv=None) -> int:
    args = parse_args(argv)
    signal.signal(signal.SIGTERM, _terminated)  # `kill PID` stops the servers as Ctrl-C does
    tmp = args.workdir is None
    if tmp:
        args.workdir = Path(tempfile.mkdtemp(prefix="skillmemo-peers-"))
    try:
        res = run(args)
    except BaseException:
        print(f"failed: the servers' data and logs are kept in {args.workdir}", file=sys.stderr)
        raise
    if tmp:
        shutil.rmtree(args.workdir)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
