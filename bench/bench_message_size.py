"""What one message of a given size costs the process that reads or writes it, with the GIL held.

memd reads each request with zenoh-python's ``ZBytes.to_bytes()`` (eclipse-zenoh 1.10 has no
buffer protocol: it copies into a fresh ``bytes``, holding the GIL), decodes it with msgspec
(``wire.decode_request``, then ``wire.ndarray`` on each array) and encodes its reply (``wire.encode``).  For each size this measures,
on insert requests of d=8192 rows (the flood's), the wall time of each step and the longest gap a
ticker thread saw meanwhile: how long one message of that size keeps every other Python thread
(a small retrieval's) out.  ``protocol/limits.py``'s ``MAX_PAYLOAD_BYTES`` is chosen from it
(BENCHMARKS.md, "One message on the wire").

    .venv/bin/python bench/bench_message_size.py               # 4, 8, 16, 32, 64 MB, 7 repeats
    .venv/bin/python bench/bench_message_size.py --mb 8 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

D, L, N = 8192, 4, 4
RESULTS = Path(__file__).resolve().parent / "results"


class Ticker:
    """A thread that wakes every 0.2 ms and records the gaps it saw: a gap far above that is a
    time some other thread held the GIL."""

    def __init__(self):
        self.gaps: list[float] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        last = time.perf_counter()
        while not self._stop.is_set():
            now = time.perf_counter()
            self.gaps.append(now - last)
            last = now
            time.sleep(0.0002)

    def __enter__(self):
        self._t.start()
        time.sleep(0.02)
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def timed(fn):
    """(result, wall ms, longest gap another thread saw, ms)."""
    with Ticker() as tk:
        n0 = len(tk.gaps)
        t0 = time.perf_counter()
        out = fn()
        wall = time.perf_counter() - t0
        time.sleep(0.005)
        gap = max(tk.gaps[n0:], default=0.0)
    return out, wall * 1e3, gap * 1e3


def one_size(mb: float, rng) -> dict:
    import zenoh

    from skillmemo.protocol import limits, wire
    from skillmemo.protocol.schema import Provenance

    rows = max(1, int(mb * 2**20 // ((D + L * N) * 4)))
    k = rng.normal(size=(rows, D)).astype(np.float32)
    v = np.full((rows, L, N), 1.0 / N, np.float32)
    msg = wire.insert_request(k, v, Provenance("r"), "fs", "rid")
    payload, enc_ms, enc_gap = timed(lambda: wire.encode(msg))
    z = zenoh.ZBytes(payload)
    data, tb_ms, tb_gap = timed(z.to_bytes)
    limit = limits.MAX_PAYLOAD_BYTES
    limits.MAX_PAYLOAD_BYTES = max(limit, len(data))  # what a larger limit would cost: decode it anyway
    try:
        _, dec_ms, dec_gap = timed(lambda: wire.ndarray(wire.decode_request("insert", data).keys, "keys"))
    finally:
        limits.MAX_PAYLOAD_BYTES = limit
    return {"mb": round(len(payload) / 2**20, 2), "rows": rows, "encode_ms": enc_ms, "encode_gap_ms": enc_gap,
            "to_bytes_ms": tb_ms, "to_bytes_gap_ms": tb_gap, "decode_ms": dec_ms, "decode_gap_ms": dec_gap}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mb", type=float, nargs="+", default=[4, 8, 16, 32, 64], help="message sizes, MB")
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--out", default=str(RESULTS / "message-size.json"))
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    load0 = os.getloadavg()[0]
    rows = []
    for mb in args.mb:
        runs = [one_size(mb, rng) for _ in tqdm(range(args.repeats), desc=f"{mb} MB", leave=False)]
        agg = {"mb": runs[0]["mb"], "rows": runs[0]["rows"]}
        for k in ("encode", "to_bytes", "decode"):
            for kind in ("ms", "gap_ms"):
                xs = [r[f"{k}_{kind}"] for r in runs]
                agg[f"{k}_{kind}"] = [round(float(np.median(xs)), 1), round(float(max(xs)), 1)]
        rows.append(agg)
    load1 = os.getloadavg()[0]
    out = {"load": [round(load0, 2), round(load1, 2)], "repeats": args.repeats, "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(f"load {load0:.2f} -> {load1:.2f}; median / max of {args.repeats}, ms")
    print("| message | encode (gap) | to_bytes (gap) | decode (gap) |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['mb']} MB ({r['rows']} rows) | " + " | ".join(
            f"{r[k + '_ms'][0]} / {r[k + '_ms'][1]} ({r[k + '_gap_ms'][0]} / {r[k + '_gap_ms'][1]})"
            for k in ("encode", "to_bytes", "decode")) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
