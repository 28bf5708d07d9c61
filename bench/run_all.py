"""Run every benchmark, one after the other, and print their reports.

    python bench/run_all.py            # memory service (hot path, kernel, fairness, shards, fleet, index, encoder keys), policy, training, few-shot, simulation, robot loop
    python bench/run_all.py --quick    # fewer samples (passed to each script that takes it)

The fleet (bench_fleet.py, 32 robots through a Zenoh router) runs 60 s here, 20 s with
``--quick``, each with its 60 s / 20 s no-router baseline; its 10-minute figure is a separate run:
``python bench/bench_fleet.py`` (see BENCHMARKS.md).

Each script measures its own baseline in the same run and writes bench/results/<name>.json;
BENCHMARKS.md records the figures and the command that made them.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCRIPTS = ["bench_memory.py", "bench_kernel.py", "bench_fairness.py", "bench_shards.py", "bench_fleet.py", "bench_index.py",
           "bench_encoder_keys.py", "bench_policy.py", "bench_train.py", "bench_fewshot.py", "bench_sim.py", "bench_robot.py"]
# scripts whose own defaults are too long for this run: their arguments here, and with --quick
ARGS = {"bench_fleet.py": (["--duration", "60"], ["--duration", "20"])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("only", nargs="*", help="run only these scripts (e.g. bench_memory.py)")
    args = ap.parse_args(argv)
    failed = []
    for name in args.only or SCRIPTS:
        cmd = [sys.executable, str(HERE / name)]
        if name in ARGS:
            cmd += ARGS[name][1 if args.quick else 0]
        elif args.quick:
            help_text = subprocess.run(cmd + ["--help"], capture_output=True, text=True).stdout
            if "--quick" in help_text:
                cmd.append("--quick")
        print(f"\n=== {' '.join(cmd[1:])}", flush=True)
        t = time.perf_counter()
        if subprocess.run(cmd).returncode != 0:
            failed.append(name)
        print(f"=== {name}: {time.perf_counter() - t:.0f} s", flush=True)
    if failed:
        print(f"failed: {failed}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
