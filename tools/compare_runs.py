"""Compare two runs of ``skillmemo-study`` method by method, paired on the same test episodes.

    python tools/compare_runs.py results/experiments/paper results/experiments/paper-plain --split comp2

Each run's ``eval/SPLIT/METHOD-sS.json`` holds one training seed's outcomes per task and test
seed.  An episode of run A pairs with B's of the same method, training seed, task and test seed
(the runs trained their own models, so this compares what made the models, such as their demos);
the difference A - B per method and task group (seen, unseen; all where a split has neither) uses Newcombe's paired interval
(``study/stats.py``), pooled over the training seeds the two runs share.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from skillmemo.sim_bridge.evaluate import EvalReport
from skillmemo.study.common import write_json
from skillmemo.study.layout import ResultLayout
from skillmemo.study.stats import paired_difference, paired_text

_FILE = re.compile(r"^(?P<method>[A-Za-z0-9_.-]+)-s(?P<seed>\d+)\.json$")


def outcomes(rep: EvalReport) -> dict:
    """One evaluation -> {(task, test seed): (group, success)}; a split without seen and unseen
    tasks (single) has the one group "all"."""
    return {(t.task, sd): (t.group or "all", ok) for t in rep.tasks for sd, ok in t.outcomes().items()}


def compare(a: Path, b: Path, split: str, methods: list[str] | None = None) -> dict:
    """A - B per method and group, pooled over the training seeds both runs evaluated."""
    layouts = {run: ResultLayout(run) for run in (a, b)}
    evaluated = {}
    for run, lay in layouts.items():
        d = lay.eval(split, "x", 0).parent
        if not d.is_dir():
            raise ValueError(f"{run}: no eval/{split} folder (is it a skillmemo-study results folder with split {split!r}?)")
        evaluated[run] = {(m["method"], int(m["seed"])) for f in d.glob("*.json") if (m := _FILE.match(f.name))}
    shared = sorted(evaluated[a] & evaluated[b])
    wanted = methods or sorted({m for m, _ in shared})
    res = {"a": str(a), "b": str(b), "split": split, "methods": {}}
    for method in wanted:
        seeds = [s for m, s in shared if m == method]
        if not seeds:
            raise ValueError(f"method {method!r}: no training seed evaluated in both runs on {split}")
        pairs = {}
        for s in seeds:
            ra, rb = (layouts[run].load_eval(split, method, s) for run in (a, b))
            if ra.seed_range != rb.seed_range:
                raise ValueError(f"{method} seed {s}: run A evaluated on {ra.seed_range} seeds, run B on {rb.seed_range}: nothing to pair")
            oa, ob = outcomes(ra), outcomes(rb)
            for k in sorted(oa.keys() & ob.keys()):
                pairs.setdefault(oa[k][0], []).append((oa[k][1], ob[k][1]))
        res["methods"][method] = {"training_seeds": seeds, **{g: paired_difference(p) for g, p in pairs.items()}}
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path, help="results folder of run A (the figure is A - B)")
    ap.add_argument("b", type=Path, help="results folder of run B")
    ap.add_argument("--split", required=True, help="the split to compare (comp1, comp2, single)")
    ap.add_argument("--methods", help="comma-separated methods (default: every method both runs evaluated)")
    ap.add_argument("--out", type=Path, help="JSON of the figures")
    args = ap.parse_args(argv)
    try:
        res = compare(args.a, args.b, args.split, args.methods.split(",") if args.methods else None)
    except ValueError as exc:
        ap.error(str(exc))
    print(f"{args.a} - {args.b}, {args.split}, paired on the same test episodes:")
    for method, r in res["methods"].items():
        for group in sorted((g for g in r if g != "training_seeds"), key=lambda g: (g != "seen", g != "unseen", g)):
            print(f"  {method} {group}: {paired_text(r[group])} (training seeds {r['training_seeds']})")
    if args.out:
        write_json(args.out, res)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
