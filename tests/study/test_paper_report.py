"""The committed paper results re-render byte for byte: the report reads what the evaluation
wrote, and a refactor of the study may not change a figure of it."""

import shutil
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")

EXPERIMENTS = Path(__file__).resolve().parents[2] / "results" / "experiments"
# each committed run with the flags that ran it, on top of today's paper preset (its config.json says how it ran)
RUNS = {
    # the 3,000-step run, made before the converged recipe
    "paper-3k": ["--demos-per-task", "100", "--train-steps", "3000", "--train", "{}", "--checkpoint-every", "500",
                 "--expert-counts", "1,2,3,5,8", "--detour", "0"],
    # the converged recipe on plain demos (comp1 and comp2; stopped before single)
    "paper-plain": ["--detour", "0"],
}


@pytest.mark.parametrize("run", sorted(RUNS))
def test_paper_report_rerenders_identically(tmp_path, run):
    from skillmemo.study.cli import main

    res = tmp_path / "paper"
    shutil.copytree(EXPERIMENTS / run, res)
    assert main(["--preset", "paper", *RUNS[run], "--out", str(tmp_path / "work"), "--results", str(res), "--report-only"]) == 0
    for name in ("summary.json", "report.md"):
        assert (res / name).read_bytes() == (EXPERIMENTS / run / name).read_bytes(), name
