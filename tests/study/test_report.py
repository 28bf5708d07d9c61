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


def _fleet(res):
    """A fleet result as run_fleet writes it: no retrieval in the first samples, no prunes."""
    from skillmemo.study.layout import FleetEpisode, FleetRun, ResultLayout, write_json

    zero = {"age": 0, "unused": 0, "failure": 0, "keep": 0}
    samples = [{"t": float(t), "entries": 22, "prunes": zero, "retrievals": 0 if t < 3 else 10 * t,
                "reliable_fraction": None if t < 3 else 0.9, "robots": {}, "server_p50_us": 300.0} for t in range(1, 8)]
    eps = [FleetEpisode(robot=f"robot-{i % 2}", episode=i // 2, task="lemon->bowl", group="unseen", seed=i, success=False,
                        steps=120, t_end=1000.0 + 3 + i, inserted=0, feedback=None, status={"ok": 14, "late": 1},
                        latency_ms_p50=9.441461000051277, latency_ms_p99=20.0) for i in range(4)]
    run = FleetRun(bank="fleet-comp1", capacity=40, robots=2, final={"entries": 22, "prunes": zero, "reliable_fraction": 0.9},
                   t0=1000.0, samples=samples, episodes=eps, lam=0.5, delta=0.0)
    write_json(ResultLayout(res).fleet, run.to_json())


def test_smoke_report_says_it_is_a_plumbing_check_rounds_and_flags_a_low_fused_share(tmp_path):
    cfg = ExperimentConfig(preset="smoke", seeds=(0,))
    zeros = [False] * 3
    low = {"chunks": 40, "status": {"ok": 10, "late": 26, "error": 4}, "used_fraction": 0.25, "mean_similarity": 0.5,
           "chunk_ms_p50": 12.345678}
    _write(tmp_path, "dp", 0, zeros, zeros)
    _write(tmp_path, "egts", 0, zeros, zeros, {"chunks": 40, "status": {"off": 40}, "used_fraction": 0.0})
    _write(tmp_path, "skillmemo", 0, zeros, zeros, low)
    _fleet(tmp_path)
    report = write_report(tmp_path, cfg).read_text()
    head = report.split("## comp1")[0]
    assert "smoke run: a plumbing check, not a result" in head and "0% for every method is expected" in head
    assert "--preset paper" in head  # and what a real run is
    # the fused share beside the rate, flagged when low; memory-off arms show none
    assert "| skillmemo | 0.0% [0, 56] (n=3) | 0.0% [0, 56] (n=3) | 0.0% [0, 39] (n=6) | 0% | " \
           "**25% of 80: not a measurement of memory** (late 65%, error 10%) |" in report
    assert "| egts | 0.0% [0, 56] (n=3) | 0.0% [0, 56] (n=3) | 0.0% [0, 39] (n=6) | 0% | - |" in report
    assert "those rates are mostly the policy's own and are not a measurement of memory" in report
    # numbers rounded to what they mean, no raw Python dicts
    fleet = report.split("## Lifelong fleet")[1]
    assert "median robot-side retrieval p50 9.4 ms" in fleet and "9.44146" not in report
    assert "90% of retrievals reliable" in fleet and "chunks by memory status: ok 56, late 4" in fleet
    assert "pruned 0 (none)" in fleet
    assert "{'" not in report and "'}" not in report
    for png in ("success_rates.png", "fleet.png"):
        assert (tmp_path / png).stat().st_size > 1000


def test_a_real_preset_has_no_smoke_banner_and_a_high_fused_share_no_flag(tmp_path):
    cfg = ExperimentConfig(preset="paper", seeds=(0,))
    ok = {"chunks": 40, "status": {"ok": 38, "late": 2}, "used_fraction": 0.95, "mean_similarity": 0.5}
    _write(tmp_path, "egts", 0, [True, False], [False, False], {"chunks": 40, "status": {"off": 40}, "used_fraction": 0.0})
    _write(tmp_path, "skillmemo", 0, [True, False], [False, False], ok)
    report = write_report(tmp_path, cfg).read_text()
    assert "plumbing check" not in report and "not a measurement of memory" not in report
    assert "| 95% of 80 |" in report
