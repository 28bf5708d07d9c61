"""The committed paper results re-render byte for byte: the report reads what the evaluation
wrote, and a refactor of the study may not change a figure of it."""

import shutil
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")

# the 3,000-step run, made before the converged recipe: its own config.json says how it ran
PAPER = Path(__file__).resolve().parents[2] / "results" / "experiments" / "paper-3k"


def test_paper_report_rerenders_identically(tmp_path):
    from skillmemo.study.cli import main

    res = tmp_path / "paper"
    shutil.copytree(PAPER, res)
    # the flags that ran it on the 3k recipe, on top of today's paper preset
    flags = ["--demos-per-task", "100", "--train-steps", "3000", "--train", "{}", "--checkpoint-every", "500",
             "--expert-counts", "1,2,3,5,8", "--detour", "0"]
    assert main(["--preset", "paper", *flags, "--out", str(tmp_path / "work"), "--results", str(res), "--report-only"]) == 0
    for name in ("summary.json", "report.md"):
        assert (res / name).read_bytes() == (PAPER / name).read_bytes(), name
