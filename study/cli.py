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

Ctrl-C (or SIGTERM, as ``kill PID`` or a job scheduler sends it) stops it within seconds, worker
processes, fleet robots and the memd it started included: the steps already finished stay in OUT
(each writes its result file when it is done), and the same command resumes from there.

Exit status: 0 on success, 2 on bad usage or a bad configuration value, 130 when interrupted,
143 when terminated.
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import os
import signal
import sys


def build_parser() -> argparse.ArgumentParser:
    from skillmemo.protocol.config import ArgumentParser, add_config_flags

    from .experiment import PRESETS, ExperimentConfig

    p = ArgumentParser(prog="skillmemo-study", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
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


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_received: list[int] = []  # the signal that stopped the run, for the exit status


def _interrupt(signum, frame) -> None:
    """Ctrl-C or SIGTERM: stop the worker processes now (they ignore SIGINT, so that none prints a
    traceback, and a process pool would otherwise finish its running jobs first), then unwind,
    which stops the fleet robots and memd."""
    for s in STOP_SIGNALS:  # a second signal must not break the clean-up
        signal.signal(s, signal.SIG_IGN)
    _received.append(signum)
    for child in multiprocessing.active_children():
        child.terminate()
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    from skillmemo.protocol.config import os_error_text

    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["memory-check"]:
        from .memory_check import main as memory_check

        return memory_check(argv[1:])
    args = build_parser().parse_args(argv)
    before = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    ours = [s for s, h in before.items() if h in (signal.default_int_handler, signal.SIG_DFL)]  # (not when started ignoring one)
    for s in ours:
        signal.signal(s, _interrupt)
    _received.clear()
    try:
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
        signum = _received[0] if _received else signal.SIGINT
        what = "terminated" if signum == signal.SIGTERM else "interrupted"
        print(f"\nskillmemo-study: {what}; the finished steps are kept in {args.out} (results in {results}); "
              "run the same command again to resume from them", file=sys.stderr)
        return 128 + signum
    finally:
        for s in ours:
            signal.signal(s, before[s])


if __name__ == "__main__":
    sys.exit(main())
