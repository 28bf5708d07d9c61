"""Training speed and memory: samples per CPU-second, eager against torch.compile, and peak RSS.

    python bench/bench_train.py            # default model (EGTS, N=5) and DP, batch 64, 1 thread, CPU
    python bench/bench_train.py --quick    # fewer timed steps

Each measurement is a fresh process (so its peak RSS is its own) that trains on the tabletop's
comp1 demonstrations: ``--warmup`` steps first (compilation included there), then ``--steps``
timed steps, CPU time by ``time.process_time`` (every thread of the process).  Eager and
compiled processes alternate ``--rounds`` times, and the ratio is of medians measured in this run.
The CPU-hours to a recipe's final step are steps / (samples per CPU-second / batch) / 3600.

Targets (issue 28): compiled >= 1.2x eager; peak RSS <= 2 GB.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import save, verdict  # noqa: E402

CHILD = r"""
import json, resource, sys, time
import torch
torch.set_num_threads(1)
from skillmemo.policy_client.config import TrainConfig
from skillmemo.policy_client.dataset import EpisodeDataset, load_episodes
from skillmemo.policy_client.trainer import Trainer, build_policy, model_config_for
a = json.loads(sys.argv[1])
ds = EpisodeDataset(load_episodes(a["demos"]), 2, 16)
mc = model_config_for(ds, a["model"])
tc = TrainConfig(steps=a["warmup"] + a["steps"], batch_size=a["batch"], progress=False, num_threads=1, compile=a["compile"],
                 device="cpu", log_every=10**9, **a["train"])
tr = Trainer(build_policy(mc, ds, seed=0), ds, tc, state_path=a["state"])
tr.train(until=a["warmup"])  # compilation (and the allocator's first growth) happens here
c0, w0 = time.process_time(), time.perf_counter()
tr.train()  # resumes from the state at the warm-up's end: the timed steps
cpu, wall = time.process_time() - c0, time.perf_counter() - w0
print(json.dumps({"cpu_s": cpu, "wall_s": wall, "samples_per_cpu_s": a["steps"] * a["batch"] / cpu,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def measure(demos: str, model: dict, train: dict, compile_: bool, steps: int, warmup: int, batch: int) -> dict:
    with tempfile.TemporaryDirectory() as d:
        arg = {"demos": demos, "model": model, "train": train, "compile": compile_, "steps": steps, "warmup": warmup,
               "batch": batch, "state": str(Path(d) / "s.state.pt")}
        p = subprocess.run([sys.executable, "-c", CHILD, json.dumps(arg)], capture_output=True, text=True,
                           env={**os.environ, "OMP_NUM_THREADS": "1"})
    if p.returncode != 0:
        raise RuntimeError(p.stderr[-2000:])
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="60 timed steps, 2 rounds")
    ap.add_argument("--steps", type=int, default=200, help="timed steps per process")
    ap.add_argument("--warmup", type=int, default=30, help="steps before the timing (compilation happens there)")
    ap.add_argument("--rounds", type=int, default=3, help="eager/compiled processes alternated this many times")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--demos", default=None, help="demo folder (default: 20 comp1 demos per task, collected here)")
    ap.add_argument("--recipe-steps", type=int, default=24000, help="the recipe's final step, for the CPU-hours line")
    args = ap.parse_args(argv)
    if args.quick:
        args.steps, args.rounds = 60, 2
    demos = args.demos
    tmp = tempfile.TemporaryDirectory()
    if demos is None:
        from skillmemo.sim_bridge.collect import collect_demos
        from skillmemo.sim_bridge.tasks import get_split

        demos = str(Path(tmp.name) / "demos")
        collect_demos(list(get_split("comp1").train), 20, demos, progress=False, workers=1)
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    arms = {"egts (default model, N=5)": ({"n_experts": 5}, {}),
            "dp (N=1)": ({"n_experts": 1}, {"lb_weight": 0.0, "z_weight": 0.0, "pid_weight": 0.0})}
    rows = {}
    t0 = time.perf_counter()
    for name, (model, train) in arms.items():
        runs = {"eager": [], "compiled": []}
        for _ in range(args.rounds):
            for mode in ("eager", "compiled"):
                runs[mode].append(measure(demos, model, train, mode == "compiled", args.steps, args.warmup, args.batch))
        med = {m: statistics.median(r["samples_per_cpu_s"] for r in rs) for m, rs in runs.items()}
        rss = {m: max(r["peak_rss_mb"] for r in rs) for m, rs in runs.items()}
        rows[name] = {"samples_per_cpu_s": med, "compiled_over_eager": med["compiled"] / med["eager"], "peak_rss_mb": rss,
                      "cpu_h_to_recipe_end": {m: args.recipe_steps * args.batch / v / 3600 for m, v in med.items()},
                      "runs": runs}
    print(f"bench_train: batch {args.batch}, 1 thread, CPU, {args.steps} timed steps after {args.warmup}, {args.rounds} rounds, "
          f"load {load}, {time.perf_counter() - t0:.0f} s")
    print(f"| model | eager samples/CPU-s | compiled | compiled / eager (target >= 1.2) | peak RSS MB eager / compiled (target <= 2048) "
          f"| CPU-h to step {args.recipe_steps} eager / compiled |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        s, rss, h = r["samples_per_cpu_s"], r["peak_rss_mb"], r["cpu_h_to_recipe_end"]
        print(f"| {name} | {s['eager']:.0f} | {s['compiled']:.0f} | {r['compiled_over_eager']:.2f}x "
              f"({verdict(r['compiled_over_eager'], 1.2, lower_is_better=False)}) | {rss['eager']:.0f} / {rss['compiled']:.0f} "
              f"({verdict(max(rss.values()), 2048)}) | {h['eager']:.2f} / {h['compiled']:.2f} |")
    path = save("train", {"args": vars(args), "load": load, "rows": rows})
    print(f"wrote {path}")
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
