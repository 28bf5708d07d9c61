"""One client process of run_peers.py's concurrent phase.

    PYTHONPATH=tools/perf python -m peers.loadgen '<spec JSON>'

The spec names the peer's address (from ``Peer.start``), the bank, the queries file (.npy), how
many searches to warm up with and to time, and where in the queries to start.  The process
connects, warms up, prints ``ready``, waits for ``go`` on stdin (so that every client starts
together), runs its searches back to back and prints one JSON line: its start and end on the
monotonic clock (shared by the processes of one machine) and each search's latency in seconds.
Any failure ends it with a traceback on stderr and a non-zero status; nothing is retried.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from . import peer_class
from .base import BankSpec


def main(argv: list[str]) -> int:
    spec = json.loads(argv[0])
    queries = np.load(spec["queries"])
    bank = BankSpec.from_json(spec["bank"])
    k, n, warmup, offset = int(spec["k"]), int(spec["n"]), int(spec["warmup"]), int(spec["offset"])
    nq = len(queries)
    with peer_class(spec["address"]["peer"]).connect(spec["address"]) as client:
        for i in range(warmup):
            client.search(bank, queries[(offset + i) % nq], k)
        print("ready", flush=True)
        if sys.stdin.readline().strip() != "go":
            print("no go from the runner: stopping", file=sys.stderr)
            return 3
        lat = np.empty(n)
        t0 = time.monotonic()
        for i in range(n):
            t = time.perf_counter()
            client.search(bank, queries[(offset + warmup + i) % nq], k)
            lat[i] = time.perf_counter() - t
        t1 = time.monotonic()
    print(json.dumps({"start": t0, "end": t1, "lat_s": lat.tolist()}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
