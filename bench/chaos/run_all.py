"""Every long chaos drill, one after the other, each rewriting its section of RELIABILITY.md.

    .venv/bin/python bench/chaos/run_all.py          # about 40 minutes on a 2-core machine
    .venv/bin/python bench/chaos/run_all.py --quick  # a few minutes, nothing written

* ``crasher.py``: kill -9 under inserts and retrievals (25 cycles: acknowledged entries, and ids
  shown by a retrieval, checked after every kill) and under retrievals (usage accounting);
* ``crasher.py --shards a,b,c``: the same over three memd shards, one killed per cycle;
* ``wildcard.py``: every write op on a wildcard shard name, refused by every shard, stored nowhere;
* ``import_replay.py``: ``skillmemo-mem import`` replayed, and cut short (CLI or memd killed) and re-run;
* ``fuzz.py``: >= 100,000 hostile wire messages;
* ``soak.py``: 8 robot processes for 120 s on a full bank;
* ``policy_loop.py``: a policy's control loop through 5 freezes and 5 kills of memd;
* ``flood.py``: 40 large requests (32 MB retrievals, 60 MB inserts): memd's RSS bound, small
  retrievals' deadlines alongside;
* ``hol.py``: a small retrieval right behind a 1024-query one;
* ``deadlines.py``: expiry inside memd's queue; short DROP calls on a congested link;
* ``quickcheck.py``: what ``PRAGMA quick_check`` costs at a 1e6-entry open;
* ``routing.py``: how evenly inserts spread over 3 shards with few robots.

Exit status 0 when every drill kept its promises.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import crasher  # noqa: E402
import deadlines  # noqa: E402
import flood  # noqa: E402
import fuzz  # noqa: E402
import import_replay  # noqa: E402
import hol  # noqa: E402
import policy_loop  # noqa: E402
import quickcheck  # noqa: E402
import routing  # noqa: E402
import soak  # noqa: E402
import wildcard  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="short variants, results printed only")
    args = p.parse_args(argv)
    extra = ["--no-report"] if args.quick else []
    runs = [
        ("crasher", crasher.main, ["--cycles", "5", "--usage-trials", "1"] if args.quick else []),
        ("crasher-shards", crasher.main, ["--shards", "a,b,c", "--usage-trials", "0"] + (["--cycles", "5"] if args.quick else [])),
        ("wildcard", wildcard.main, ["--rounds", "2"] if args.quick else []),
        ("import_replay", import_replay.main, ["--entries", "3000", "--cuts", "2"] if args.quick else []),
        ("fuzz", fuzz.main, ["--messages", "5000"] if args.quick else []),
        ("soak", soak.main, ["--seconds", "20"] if args.quick else []),
        ("policy_loop", policy_loop.main, ["--cycles", "1"] if args.quick else []),
        ("flood", flood.main, ["--large", "10"] if args.quick else []),
        ("hol", hol.main, ["--trials", "5"] if args.quick else []),
        ("deadlines", deadlines.main, ["--probes", "50", "--seconds", "5"] if args.quick else []),
        ("quickcheck", quickcheck.main, ["--entries", "100000", "--opens", "1"] if args.quick else []),
        ("routing", routing.main, ["--entries", "3000"] if args.quick else []),
    ]
    failed = []
    for name, fn, a in runs:
        print(f"==== {name} {' '.join(a + extra)}", flush=True)
        if fn(a + extra) != 0:
            failed.append(name)
    print("all drills kept their promises" if not failed else f"FAILED: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
