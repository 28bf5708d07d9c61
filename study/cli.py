"""``skillmemo-study``: every study of the project, one subcommand each; with none, the main study.

Examples::

    skillmemo-study --out runs/quick                        # the main study, preset quick: a working policy, about 10 minutes on 2 cores
    skillmemo-study --preset smoke --out runs/smoke         # the plumbing check the tests run: about 2 minutes
    skillmemo-study --preset paper --out runs/paper         # hours; resumable, finished steps are skipped
    skillmemo-study --preset paper --out runs/paper --results results/experiments/paper --report-only
    skillmemo-study --out runs/x --train-steps 40 --seeds 0,1 --model '{"latent_dim": 64}'
    skillmemo-study memory-check --ckpt p.pt --demos demos --out runs/memcheck   # does memory help MY policy?
    skillmemo-study fewshot --help                          # each study's flags

With no subcommand it runs the main study (``study/experiment.py``): every
:class:`~skillmemo.study.experiment.ExperimentConfig` field is a flag; the preset gives the
values of the flags not given.  Each subcommand's flags are its config dataclass's fields.

Ctrl-C (or SIGTERM, as ``kill PID`` or a job scheduler sends it) stops it within seconds, worker
processes, fleet robots and the memd it started included: the steps already finished stay in OUT
(each writes its result file when it is done), and the same command resumes from there.

Exit status: 0 on success, 2 on bad usage or a bad configuration value, 130 when interrupted,
143 when terminated.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import multiprocessing
import os
import sys

# subcommand -> (module under skillmemo.study with build_parser() and main(argv), one line on what it studies);
# the product study's own (memory-check), then the research studies (study/research/)
STUDIES: dict[str, tuple[str, str]] = {
    "curve": ("curve", "a learning curve: success on validation seeds against training steps and CPU-hours, resumable"),
    "memory-check": ("memory_check", "does memory help MY policy? pre-checks P0-P3, memory on/off paired on any env, a verdict page"),
    "fewshot": ("research.fewshot", "few-shot composition from demos in-process: memory mechanisms on held-out pairs, offline then closed loop"),
    "fewshot-study": ("research.fewshot_study", "the few-shot lifelong study: k demos of unseen pairs in memory vs fine-tuning, test seeds, a fleet run"),
    "prechecks": ("research.prechecks", "small models, offline pre-checks P0-P3 per training variant and memory layout, no rollouts"),
    "selffill": ("research.selffill", "a memory that fills itself with the robot's own successes, against frozen memory and none, in sequence"),
    "objective": ("research.fewshot_objective", "retrieval-conditioned training (regent-goal-m, memory off) against base-m over training seeds"),
}


def studies_help() -> str:
    """One line per subcommand, for ``skillmemo-study --help``."""
    w = max(map(len, STUDIES))
    return ("studies (skillmemo-study STUDY --help for each one's flags):\n"
            f"  {'(none)':<{w}}  the main study: SkillMemo against Diffusion Policy, demos to report (study/experiment.py)\n"
            + "\n".join(f"  {name:<{w}}  {line}" for name, (_, line) in STUDIES.items()))


def build_parser() -> argparse.ArgumentParser:
    """The main study's parser (no subcommand)."""
    from skillmemo.protocol.config import ArgumentParser, add_config_flags

    from .experiment import PRESETS, ExperimentConfig

    p = ArgumentParser(prog="skillmemo-study", usage="skillmemo-study [STUDY] [flags]   (no STUDY: the main study)",
                       description=f"{__doc__}\n{studies_help()}", formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(PRESETS), default="quick",
                   help="quick (the default): a working policy, memory on and off, about 10 minutes on 2 cores; smoke: "
                        "the plumbing check the tests run (minutes, no result); paper: the full grid (hours)")
    p.add_argument("--out", required=True, help="working directory (demos, checkpoints, memd data, results)")
    p.add_argument("--results", default=None, help="where result files go (default OUT/results)")
    p.add_argument("--report-only", action="store_true", help="only rewrite report.md, summary.json and the PNGs from the result files")
    add_config_flags(p, ExperimentConfig, "the study (ExperimentConfig; defaults shown are smoke's, a preset gives its own)")
    return p


def study_module(name: str):
    """The module of subcommand ``name`` (``skillmemo.study.research.fewshot`` for ``fewshot``)."""
    return importlib.import_module(f"skillmemo.study.{STUDIES[name][0]}")


def parse_args(argv: list[str]) -> tuple[str | None, argparse.Namespace]:
    """(subcommand or None for the main study, its parsed flags): what ``main`` would run."""
    if argv[:1] and argv[0] in STUDIES:
        return argv[0], study_module(argv[0]).build_parser().parse_args(argv[1:])
    return None, build_parser().parse_args(argv)


def run(args: argparse.Namespace) -> int:
    from skillmemo.protocol.config import config_from_args

    from .experiment import PRESETS, Experiment, ExperimentConfig

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    cfg = config_from_args(ExperimentConfig, args, **PRESETS[args.preset].to_dict())
    exp = Experiment(cfg, args.out, args.results)
    report = exp.report(record=False) if args.report_only else exp.run()
    print(f"report: {report}")
    return 0


def _stop_workers() -> None:
    """Ctrl-C or SIGTERM: stop the worker processes now (they ignore SIGINT, so that none prints a
    traceback, and a process pool would otherwise finish its running jobs first); the unwinding
    that follows stops the fleet robots and memd."""
    from skillmemo.sim_bridge.evaluate import terminate_kept_workers

    terminate_kept_workers()  # as a pool: terminating its workers one by one, it would start new ones
    for child in multiprocessing.active_children():
        child.terminate()


def main(argv: list[str] | None = None) -> int:
    from skillmemo.protocol.config import os_error_text
    from skillmemo.sim_bridge.workers import StopSignals

    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] and argv[0] in STUDIES:
        # a subcommand's worker processes stop with it too (SIGTERM to the parent alone would orphan them)
        stop = StopSignals(on_stop=_stop_workers)
        try:
            with stop:
                return study_module(argv[0]).main(argv[1:])
        except KeyboardInterrupt:
            print(f"\nskillmemo-study {argv[0]}: {stop.what}; what it finished is kept; run the same command again to "
                  "resume from it", file=sys.stderr)
            return stop.status
    if argv[:1] and not argv[0].startswith("-"):
        print(f"skillmemo-study: error: unknown study {argv[0]!r}\n{studies_help()}", file=sys.stderr)
        return 2
    args = build_parser().parse_args(argv)
    stop = StopSignals(on_stop=_stop_workers)
    try:
        with stop:
            return run(args)
    except ValueError as e:
        print(f"skillmemo-study: error: {e}", file=sys.stderr)
        return 2
    except (FileExistsError, NotADirectoryError, PermissionError) as e:  # --out (or --results) is a file, under one, not writable
        print(f"skillmemo-study: error: {os_error_text(e)}; --out and --results must be directories this user may write",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        results = args.results or os.path.join(args.out, "results")
        print(f"\nskillmemo-study: {stop.what}; the finished steps are kept in {args.out} (results in {results}); "
              "run the same command again to resume from them", file=sys.stderr)
        return stop.status


if __name__ == "__main__":
    sys.exit(main())
