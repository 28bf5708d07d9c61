"""Run every benchmark, one after the other, and print their reports.

    python bench/run_all.py            # memory service (hot path, kernel, fairness, shards, index, encoder keys), policy, training, few-shot, simulation, robot loop
    python bench/run_all.py --quick    # fewer samples (passed to each script that takes it)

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
SCRIPTS = ["bench_memory.py", "bench_kernel.py", "bench_fairness.py", "bench_shards.py", "bench_index.py", "bench_encoder_keys.py",
           "bench_policy.py", "bench_train.py", "bench_fewshot.py", "bench_sim.py", "bench_robot.py"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("only", nargs="*", help="run only these scripts (e.g. bench_memory.py)")
    args = ap.parse_args(argv)
    failed = []
    for name in args.only or SCRIPTS:
        cmd = [sys.executable, str(HERE / name)]
        if args.quick:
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
