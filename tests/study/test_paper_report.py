"""The committed paper results re-render byte for byte: the report reads what the evaluation
wrote, and a refactor of the study may not change a figure of it."""

import shutil
from pathlib import Path

import pytest

pytest.importorskip("matplotlib")

PAPER = Path(__file__).resolve().parents[2] / "results" / "experiments" / "paper"


def test_paper_report_rerenders_identically(tmp_path):
    from skillmemo.study.cli import main

    res = tmp_path / "paper"
    shutil.copytree(PAPER, res)
    assert main(["--preset", "paper", "--out", str(tmp_path / "work"), "--results", str(res), "--report-only"]) == 0
    for name in ("summary.json", "report.md"):
        assert (res / name).read_bytes() == (PAPER / name).read_bytes(), name
