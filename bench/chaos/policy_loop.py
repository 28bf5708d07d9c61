"""A policy's control loop against a frozen and a killed memd.

``SkillMemoPolicy`` (the tiny synthetic EGTS policy of ``tests/policy_client/policy_synth.py``)
runs chunk after chunk against a real memd through a real ``MemoryClient`` with a 20 ms
deadline, while memd is frozen (SIGSTOP, then SIGCONT), killed (SIGKILL) and restarted on the
same data directory.  Checked:

* no chunk waits for the memory past its deadline + 5 ms (the time from submitting the
  retrieval to the decision to fuse or fall back: ``gate`` + ``wait`` of the chunk's timing);
* while memd is gone every chunk falls back to policy-only gating, and the robot never stalls;
* after memd restarts the same client (no new session, no intervention) fuses again on its own.

    .venv/bin/python bench/chaos/policy_loop.py          # 5 freeze + 5 kill cycles, writes RELIABILITY.md
    .venv/bin/python bench/chaos/policy_loop.py --cycles 1 --no-report

``tests/chaos/test_policy_loop.py`` runs a short variant (marked ``slow``).
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from _report import finish  # a sibling module: bench/chaos is on sys.path when a drill runs

ROOT = Path(__file__).resolve().parents[2]
REPORT_BEGIN = "<!-- policy:begin -->"
REPORT_END = "<!-- policy:end -->"
DEADLINE_S = 0.02
BAR_S = DEADLINE_S + 0.005


@dataclass
class PolicyLoopResult:
    cycles: int
    chunks: int = 0
    statuses: dict = field(default_factory=dict)
    max_wait_ms: float = 0.0  # submit -> fuse-or-fall-back, worst chunk
    p99_wait_ms: float = 0.0
    over_bar: int = 0  # chunks later than deadline + 5 ms
    fused_while_down: int = 0  # must be 0
    recovered: int = 0  # restarts after which the same client fused again
    recover_s: list = field(default_factory=list)
    restarts: int = 0

    def ok(self) -> bool:
        return self.over_bar == 0 and self.fused_while_down == 0 and self.recovered == self.restarts and self.chunks > 0


def run_policy_loop(workdir: str | Path, cycles: int = 5, down_s: float = 1.0, seed: int = 0) -> PolicyLoopResult:
    import torch

    sys.path.insert(0, str(ROOT / "tests" / "policy_client"))
    from policy_synth import TINY_MODEL, make_episodes

    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.policy_client.config import FusionConfig, MemoryBuildConfig, ModelConfig
    from skillmemo.policy_client.memory import build_memory
    from skillmemo.policy_client.model import EGTSPolicy
    from skillmemo.policy_client.runtime import SkillMemoPolicy

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    work = Path(workdir)
    res = PolicyLoopResult(cycles)
    waits: list[float] = []
    statuses: Counter = Counter()
    pol = EGTSPolicy(ModelConfig(**TINY_MODEL, horizon=8, action_steps=4)).eval()
    eps = make_episodes(2)
    memd = MemdProcess(work / "data", log_path=work / "memd.log").start(wait=60)
    try:
        setup = memd.client(timeout=10)
        build_memory(pol, eps, setup, MemoryBuildConfig(bank="loop", segment_len=8, robot_id="demo"))
        client = memd.client(timeout=1.0)  # the robot's one client for the whole run
        rt = SkillMemoPolicy(pol, client, FusionConfig(bank="loop", delta=-1.0, top_n=3, deadline_s=DEADLINE_S, log_every_s=60.0))
        e = eps[0]
        rt.reset(e.task, e.task_tokens)
        step = [0]

        def chunk() -> tuple[str, bool]:
            rt.act(e.obs[step[0] % len(e.obs)])  # plans the chunk (and queries the memory)
            tm, tel = rt.last_timing_ms, rt.telemetry()
            for j in range(1, rt.action_steps):  # execute the rest of it
                rt.act(e.obs[(step[0] + j) % len(e.obs)])
            step[0] += rt.action_steps
            waits.append((tm["gate"] + tm["wait"]) / 1e3)
            statuses[tel["memory_status"]] += 1
            res.chunks += 1
            return tel["memory_status"], bool(tel["memory_used"])

        def until_fused(limit_s: float = 20.0) -> float | None:
            t0 = time.monotonic()
            while time.monotonic() - t0 < limit_s:
                if chunk()[1]:
                    return time.monotonic() - t0
                time.sleep(0.01)
            return None

        until_fused()
        for c in range(cycles):
            for kind in ("freeze", "kill"):
                if kind == "freeze":
                    memd.proc.send_signal(signal.SIGSTOP)
                else:
                    memd.kill()
                t_end = time.monotonic() + down_s
                while time.monotonic() < t_end:
                    _, used = chunk()
                    res.fused_while_down += int(used)
                    time.sleep(0.005)
                if kind == "freeze":
                    memd.proc.send_signal(signal.SIGCONT)
                else:
                    memd.start(wait=60)
                res.restarts += 1
                took = until_fused()
                if took is not None:
                    res.recovered += 1
                    res.recover_s.append(round(took, 3))
                for _ in range(10):  # and runs on, fused
                    chunk()
        rt.close()
    finally:
        memd.close()
    w = np.asarray(waits)
    res.statuses = dict(statuses)
    res.max_wait_ms = round(float(w.max()) * 1e3, 2)
    res.p99_wait_ms = round(float(np.percentile(w, 99)) * 1e3, 2)
    res.over_bar = int((w > BAR_S).sum())
    return res


def report_section(r: PolicyLoopResult, command: str) -> str:
    rec = f"{np.median(r.recover_s):.2f} s median, {max(r.recover_s):.2f} s max" if r.recover_s else "-"
    lines = [
        REPORT_BEGIN,
        f"Measured {time.strftime('%Y-%m-%d')} on this machine with `{command}`:",
        "",
        "| policy control loop, 20 ms deadline | value |",
        "|---|---|",
        f"| freeze + kill cycles / chunks | {r.cycles} + {r.cycles} / {r.chunks} |",
        f"| chunk statuses | {', '.join(f'{k} {v}' for k, v in sorted(r.statuses.items()))} |",
        f"| wait for the memory, worst / p99 | {r.max_wait_ms} ms / {r.p99_wait_ms} ms |",
        f"| chunks later than deadline + 5 ms | **{r.over_bar}** |",
        f"| chunks fused while memd was down | {r.fused_while_down} |",
        f"| restarts after which the same client fused again on its own | **{r.recovered} / {r.restarts}** ({rec}) |",
        REPORT_END,
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cycles", type=int, default=5)
    p.add_argument("--down", type=float, default=1.0, help="seconds memd stays frozen or dead per cycle")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workdir", default=None)
    p.add_argument("--report", default=str(ROOT / "RELIABILITY.md"))
    p.add_argument("--no-report", action="store_true")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="skillmemo-policy-") as tmp:
        res = run_policy_loop(Path(args.workdir or tmp), args.cycles, args.down, args.seed)
    return finish(res, report_section, "policy_loop.py", argv, args.report, args.no_report, REPORT_BEGIN, REPORT_END, res.ok())


if __name__ == "__main__":
    sys.exit(main())
