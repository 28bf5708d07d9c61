"""``skillmemo-study``: the one-command study, SkillMemo against Diffusion Policy.

Examples::

    skillmemo-study --out runs/smoke                        # preset smoke: about 2 minutes on 2 cores
    skillmemo-study --preset paper --out runs/paper         # hours; resumable, finished steps are skipped
    skillmemo-study --preset paper --out runs/paper --results results/experiments/paper --report-only
    skillmemo-study --out runs/x --set train_steps=40 --set 'seeds=[0, 1]'

Exit status: 0 on success, 2 on bad usage or a bad configuration value.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from dataclasses import replace


def build_parser() -> argparse.ArgumentParser:
    from .experiment import PRESETS

    p = argparse.ArgumentParser(prog="skillmemo-study", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(PRESETS), default="smoke")
    p.add_argument("--out", required=True, help="working directory (demos, checkpoints, memd data, results)")
    p.add_argument("--results", default=None, help="where result files go (default OUT/results)")
    p.add_argument("--workers", type=int, default=None, help="parallel processes (default: the preset's)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=JSON", help="override an ExperimentConfig field")
    p.add_argument("--report-only", action="store_true", help="only rewrite report.md, summary.json and the PNGs from the result files")
    return p


def run(args: argparse.Namespace) -> int:
    from .experiment import PRESETS, Experiment

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = PRESETS[args.preset]
    over = {}
    for item in args.set:
        k, _, v = item.partition("=")
        over[k] = json.loads(v)
        if isinstance(over[k], list):
            over[k] = tuple(over[k])
    if args.workers:
        over["workers"] = args.workers
    cfg = replace(cfg, **over)
    exp = Experiment(cfg, args.out, args.results)
    report = exp.report(record=False) if args.report_only else exp.run()
    print(f"report: {report}")
    return 0


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except (ValueError, TypeError, json.JSONDecodeError) as e:
        print(f"skillmemo-study: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
