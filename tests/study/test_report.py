"""The report: pooled rates, paired differences, memory use and the claims it allows itself."""

import json

import pytest

pytest.importorskip("matplotlib")

from skillmemo.sim_bridge.evaluate import EvalReport, TaskResult
from skillmemo.study.stats import wilson_interval
from skillmemo.study.experiment import ExperimentConfig
from skillmemo.study.report import summarise, write_report


def _task(name, group, outcomes, memory=None):
    seeds = list(range(2_000_000, 2_000_000 + len(outcomes)))
    s = sum(outcomes)
    lo, hi = wilson_interval(s, len(outcomes))
    return TaskResult(name, name, group, len(outcomes), s, s / len(outcomes), lo, hi, 100.0, 0.5, seeds,
                      [sd for sd, ok in zip(seeds, outcomes) if not ok], memory or {})


def _write(res, method, seed, seen, unseen, memory=None):
    rep = EvalReport(method, "comp1", "test", 0, [_task("strawberry->bowl", "seen", seen, memory),
                                                  _task("lemon->bowl", "unseen", unseen, memory)], 1.0)
    p = res / "eval" / "comp1" / f"{method}-s{seed}.json"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(rep.to_json()))


def test_paired_claim_made_only_when_its_interval_excludes_zero(tmp_path):
    cfg = ExperimentConfig(seeds=(0, 1))
    n = 40
    base = [i % 2 == 0 for i in range(n)]  # 50%
    better = [b or i % 4 == 1 for i, b in enumerate(base)]  # 75%: wins 10 episodes per seed, loses none
    mem = {"chunks": 30, "status": {"ok": 20, "unreliable": 10}, "used_fraction": 2 / 3, "mean_similarity": 0.9,
           "chunk_ms_p50": 12.0}
    for sd in cfg.seeds:
        _write(tmp_path, "dp", sd, base, base)
        _write(tmp_path, "egts", sd, base, base, {"chunks": 30, "status": {"off": 30}, "used_fraction": 0.0})
        _write(tmp_path, "skillmemo", sd, base, better, mem)
    s = summarise(tmp_path, cfg)
    pd = s["paired"]["comp1"]
    assert pd["skillmemo-egts/unseen"]["diff"] == pytest.approx(0.25)
    assert pd["skillmemo-egts/unseen"]["ci"][0] > 0 and pd["skillmemo-egts/unseen"]["a_only"] == 20
    assert pd["skillmemo-egts/seen"]["diff"] == 0 and pd["egts-dp/all"]["b_only"] == 0
    assert pd["skillmemo-egts/unseen"]["per_seed"] == [pytest.approx(0.25)] * 2
    claims = "\n".join(s["claims"])
    assert "comp1/unseen: skillmemo 75.0% vs egts 50.0%: skillmemo is higher" in claims
    assert "comp1/seen: skillmemo 50.0% vs egts 50.0%: not resolved" in claims
    mu = s["memory_use"]["comp1"]["skillmemo/all"]
    assert mu["chunks"] == 2 * 2 * 30 and mu["status"] == {"ok": 80, "unreliable": 40}
    report = write_report(tmp_path, cfg).read_text()
    assert "paired differences" in report and "memory during the test episodes" in report
    assert (tmp_path / "paired_differences.png").stat().st_size > 1000


def test_unpaired_seeds_are_not_matched(tmp_path):
    """A comparison only uses training seeds that both methods have."""
    cfg = ExperimentConfig(seeds=(0, 1))
    _write(tmp_path, "egts", 0, [True] * 10, [False] * 10)
    _write(tmp_path, "skillmemo", 0, [True] * 10, [True] * 10)
    _write(tmp_path, "skillmemo", 1, [False] * 10, [False] * 10)
    pd = summarise(tmp_path, cfg)["paired"]["comp1"]
    assert pd["skillmemo-egts/all"]["n"] == 20 and pd["skillmemo-egts/unseen"]["diff"] == 1.0
    assert "skillmemo-dp/all" not in pd
