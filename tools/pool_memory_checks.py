"""Pool several ``skillmemo-study memory-check`` runs (one per training seed) into one paired figure.

    python tools/pool_memory_checks.py results/memory-on/comp1-s0 results/memory-on/comp1-s1 ... --out results/memory-on/comp1.json

Each run's episodes are paired within the run (same task, same test seed, memory on and off);
the pool keeps every pair (keyed by run, task and seed) and gives memory on minus off with
Newcombe's paired interval (``study/stats.py``), pooled and per run and per task.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from skillmemo.study.common import write_json
from skillmemo.study.stats import paired_difference, paired_text


def pool(runs: list[Path]) -> dict:
    pairs, per_run, per_task = [], {}, {}
    fused = []
    for run in runs:
        d = json.loads((run / "memory_check.json").read_text())
        on, off = d["outcomes"]["on"], d["outcomes"]["off"]
        mine = []
        for task in sorted(set(on) & set(off)):
            for seed in sorted(set(on[task]) & set(off[task])):
                p = (bool(on[task][seed]), bool(off[task][seed]))
                mine.append(p)
                per_task.setdefault(task, []).append(p)
        pairs += mine
        per_run[run.name] = paired_difference(mine)
        fused.append(d["arms"]["on"].get("fused_share"))
    return {"runs": [str(r) for r in runs], "on_minus_off": paired_difference(pairs),
            "on_rate": sum(a for a, _ in pairs) / len(pairs), "off_rate": sum(b for _, b in pairs) / len(pairs),
            "per_run": per_run, "per_task": {t: paired_difference(v) for t, v in per_task.items()}, "fused_share": fused}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="memory-check output folders")
    ap.add_argument("--out", type=Path, help="JSON of the pooled figures")
    args = ap.parse_args(argv)
    missing = [r for r in args.runs if not (r / "memory_check.json").is_file()]
    if missing:
        ap.error(f"no memory_check.json in {', '.join(map(str, missing))}")
    res = pool(args.runs)
    print(f"memory on - off, pooled over {len(args.runs)} runs: {paired_text(res['on_minus_off'])} "
          f"(on {100 * res['on_rate']:.1f}%, off {100 * res['off_rate']:.1f}%)")
    for k, v in res["per_run"].items():
        print(f"  {k}: {paired_text(v)}")
    for k, v in res["per_task"].items():
        print(f"  {k}: {paired_text(v)}")
    if args.out:
        write_json(args.out, res)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
