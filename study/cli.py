"""``skillmemo-study``: the one-command study, SkillMemo against Diffusion Policy.

Examples::

    skillmemo-study --out runs/smoke                        # preset smoke: about 2 minutes on 2 cores
    skillmemo-study --preset paper --out runs/paper         # hours; resumable, finished steps are skipped
    skillmemo-study --preset paper --out runs/paper --results results/experiments/paper --report-only
    skillmemo-study --out runs/x --train-steps 40 --seeds 0,1 --model '{"latent_dim": 64}'
    skillmemo-study memory-check --ckpt p.pt --demos demos --out runs/memcheck   # does memory help MY policy?

Subcommand ``memory-check`` (``study/memory_check.py``): pre-checks P0-P3, then memory on against off,
paired on the same seeds, on any env, with a verdict page; ``skillmemo-study memory-check --help``.

Every :class:`~skillmemo.study.experiment.ExperimentConfig` field is a flag; the preset gives the
values of the flags not given.

Exit status: 0 on success, 2 on bad usage or a bad configuration value.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys


def build_parser() -> argparse.ArgumentParser:
    from skillmemo.protocol.config import add_config_flags

    from .experiment import PRESETS, ExperimentConfig

    p = argparse.ArgumentParser(prog="skillmemo-study", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(PRESETS), default="smoke")
    p.add_argument("--out", required=True, help="working directory (demos, checkpoints, memd data, results)")
    p.add_argument("--results", default=None, help="where result files go (default OUT/results)")
    p.add_argument("--report-only", action="store_true", help="only rewrite report.md, summary.json and the PNGs from the result files")
    add_config_flags(p, ExperimentConfig, "the study (ExperimentConfig; defaults shown are smoke's, a preset gives its own)")
    return p


def run(args: argparse.Namespace) -> int:
    from skillmemo.protocol.config import config_from_args

    from .experiment import PRESETS, Experiment, ExperimentConfig

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = config_from_args(ExperimentConfig, args, **PRESETS[args.preset].to_dict())
    exp = Experiment(cfg, args.out, args.results)
    report = exp.report(record=False) if args.report_only else exp.run()
    print(f"report: {report}")
    return 0


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["memory-check"]:
        from .memory_check import main as memory_check

        return memory_check(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except ValueError as e:
        print(f"skillmemo-study: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
