"""tools/pool_memory_checks.py: runs pooled pair by pair, the same figure as the pairs pooled by hand."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from skillmemo.study.stats import paired_difference

spec = importlib.util.spec_from_file_location("pool_memory_checks", Path(__file__).resolve().parents[2] / "tools" / "pool_memory_checks.py")
P = importlib.util.module_from_spec(spec)
spec.loader.exec_module(P)


def _run(path: Path, rng, p_on: float, p_off: float) -> list[tuple[bool, bool]]:
    oc = {"on": {}, "off": {}}
    pairs = []
    for task in ("a->b", "c->d"):
        for arm, p in (("on", p_on), ("off", p_off)):
            oc[arm][task] = {str(2_000_000 + i): bool(rng.random() < p) for i in range(10)}
        pairs += [(oc["on"][task][s], oc["off"][task][s]) for s in sorted(oc["on"][task])]
    path.mkdir(parents=True)
    (path / "memory_check.json").write_text(json.dumps({"outcomes": oc, "arms": {"on": {"fused_share": 1.0}}}))
    return pairs


def test_pooled_over_runs_pair_by_pair(tmp_path, capsys):
    rng = np.random.default_rng(0)
    a = _run(tmp_path / "s0", rng, 0.7, 0.5)
    b = _run(tmp_path / "s1", rng, 0.4, 0.6)
    out = tmp_path / "pool.json"
    assert P.main([str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(out)]) == 0
    got = json.loads(out.read_text())
    ref = paired_difference(a + b)
    assert got["on_minus_off"]["n"] == 40 and got["on_minus_off"]["diff"] == pytest.approx(ref["diff"])
    assert got["on_minus_off"]["ci"] == pytest.approx(ref["ci"])
    assert got["per_run"]["s1"]["diff"] == pytest.approx(paired_difference(b)["diff"])
    assert set(got["per_task"]) == {"a->b", "c->d"} and got["per_task"]["a->b"]["n"] == 20
    assert "pooled over 2 runs" in capsys.readouterr().out


def test_a_folder_without_a_run_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        P.main([str(tmp_path)])
