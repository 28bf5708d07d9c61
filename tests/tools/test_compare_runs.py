"""tools/compare_runs.py: two study runs paired episode by episode, the same figure as pairing by hand."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from skillmemo.sim_bridge.evaluate import EvalReport, TaskResult, wilson_interval
from skillmemo.study.stats import paired_difference

ROOT = Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location("compare_runs", ROOT / "tools" / "compare_runs.py")
C = importlib.util.module_from_spec(spec)
spec.loader.exec_module(C)

TASKS = (("a->b", "seen"), ("c->d", "unseen"))


def _eval(path: Path, outcomes: dict, seed_range: str = "test") -> None:
    """An eval file as the study writes it (``EvalReport.to_json``): per task its test seeds and the failed ones."""
    tasks = []
    for t, g in TASKS:
        seeds = sorted(outcomes[t])
        wins = sum(outcomes[t][sd] for sd in seeds)
        lo, hi = wilson_interval(wins, len(seeds))
        tasks.append(TaskResult(t, t, g, len(seeds), wins, wins / len(seeds), lo, hi, 50.0, 0.1, seeds,
                                [sd for sd in seeds if not outcomes[t][sd]]))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(EvalReport("dp", "comp1", seed_range, 0, tasks, 1.0).to_json()))


def _runs(tmp_path: Path, rng) -> dict:
    """Runs A and B, dp seeds 0 and 1 in both (B also has seed 2); the pairs by hand per group."""
    by_hand = {"seen": [], "unseen": []}
    for s in range(3):
        oc = {}
        for run, p in (("A", 0.8), ("B", 0.5)):
            oc[run] = {t: {2_000_000 + i: bool(rng.random() < p) for i in range(12)} for t, _ in TASKS}
            if run == "A" and s == 2:
                continue  # A lacks seed 2: not paired
            _eval(tmp_path / run / "eval" / "comp1" / f"dp-s{s}.json", oc[run])
        if s < 2:
            for t, g in TASKS:
                by_hand[g] += [(oc["A"][t][k], oc["B"][t][k]) for k in sorted(oc["A"][t])]
    return by_hand


def test_paired_over_shared_training_seeds(tmp_path, capsys):
    by_hand = _runs(tmp_path, np.random.default_rng(0))
    out = tmp_path / "cmp.json"
    assert C.main([str(tmp_path / "A"), str(tmp_path / "B"), "--split", "comp1", "--out", str(out)]) == 0
    got = json.loads(out.read_text())["methods"]["dp"]
    assert got["training_seeds"] == [0, 1]
    for g in ("seen", "unseen"):
        ref = paired_difference(by_hand[g])
        assert got[g]["n"] == 24 == ref["n"]
        assert got[g]["diff"] == pytest.approx(ref["diff"]) and got[g]["ci"] == pytest.approx(ref["ci"])
    assert "dp unseen" in capsys.readouterr().out


def test_runs_on_other_seed_ranges_or_without_the_split_are_refused(tmp_path, capsys):
    _runs(tmp_path, np.random.default_rng(1))
    with pytest.raises(SystemExit):
        C.main([str(tmp_path / "A"), str(tmp_path / "B"), "--split", "comp2"])
    assert "no eval/comp2 folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        C.main([str(tmp_path / "A"), str(tmp_path / "B"), "--split", "comp1", "--methods", "egts"])
    assert "'egts': no training seed evaluated in both" in capsys.readouterr().err
    _eval(tmp_path / "B" / "eval" / "comp1" / "dp-s0.json", {t: {1: True} for t, _ in TASKS}, seed_range="val")
    with pytest.raises(SystemExit):
        C.main([str(tmp_path / "A"), str(tmp_path / "B"), "--split", "comp1"])
    assert "run A evaluated on test seeds, run B on val" in capsys.readouterr().err


def test_the_committed_paper_runs_pair_240_episodes_a_cell():
    """The study's own eval files (results/experiments): detour demos against plain, comp1."""
    res = C.compare(ROOT / "results/experiments/paper", ROOT / "results/experiments/paper-plain", "comp1", ["dp", "egts"])
    for m in ("dp", "egts"):
        assert res["methods"][m]["training_seeds"] == [0, 1, 2]
        assert res["methods"][m]["seen"]["n"] == 240 and res["methods"][m]["unseen"]["n"] == 240
    single = C.compare(ROOT / "results/experiments/paper", ROOT / "results/experiments/paper-3k", "single", ["dp"])["methods"]["dp"]
    assert set(single) == {"training_seeds", "all"} and single["all"]["n"] == 600  # no seen / unseen split: one group
