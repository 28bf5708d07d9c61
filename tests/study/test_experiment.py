"""The whole study at its smallest: demos, training, a real memd, evaluation, fleet, report;
then a rerun that resumes and redoes nothing."""

import json
import subprocess
import sys

import pytest

pytest.importorskip("pybullet")
pytest.importorskip("torch")

# Sized for a loaded machine (it ran past 300 s at load 3-23 with 40 steps, 2 test episodes and 4
# demos a task): the plumbing needs one episode of each kind, not statistics.  Most of its time is
# start-up (every spawned worker imports torch); with 2 workers it still exercises the parallel paths.
TINY = ["--train-steps", "20", "--eval-episodes", "1", "--val-episodes", "1", "--fleet-episodes", "1", "--demos-per-task", "3",
        "--precheck-unseen-demos", "1"]


def run(out, *extra):
    return subprocess.run([sys.executable, "-m", "skillmemo.study.cli", "--preset", "smoke", "--out", str(out), *TINY,
                           *extra], capture_output=True, text=True, timeout=900)


@pytest.mark.slow
@pytest.mark.timeout(1200)  # three runs (the study, the resume, --report-only); about 4 min at load 10 on 2 cores
def test_smoke_experiment_end_to_end_and_resume(tmp_path):
    out = tmp_path / "smoke"
    p = run(out)
    assert p.returncode == 0, p.stderr[-3000:]
    res = out / "results"
    report = (res / "report.md").read_text()
    assert "| skillmemo |" in report and "| dp |" in report and "| egts |" in report
    for m in ("dp", "egts", "skillmemo"):
        ev = json.loads((res / "eval" / "comp1" / f"{m}-s0.json").read_text())
        assert ev["summary"]["all"]["episodes"] == 4 * 1  # comp1: 2 seen + 2 unseen tasks, 1 episode each
        assert {t["group"] for t in ev["tasks"]} == {"seen", "unseen"}
    sm = json.loads((res / "eval" / "comp1" / "skillmemo-s0.json").read_text())["tasks"]
    answered = sum(t["memory"]["status"].get("ok", 0) + t["memory"]["status"].get("unreliable", 0) for t in sm)
    assert answered > 0 and all(t["memory"]["chunks"] > 0 for t in sm)  # every chunk's retrieval is accounted for
    eg = json.loads((res / "eval" / "comp1" / "egts-s0.json").read_text())["tasks"]
    assert all(set(t["memory"]["status"]) == {"off"} for t in eg)  # memory off: never queried
    diag = json.loads((res / "diagnostics" / "comp1-s0.json").read_text())
    assert diag["routing"]["steps"] > 0 and 0 <= diag["routing"]["mi_top1_task_bits"] <= diag["routing"]["task_entropy_bits"] + 1e-9
    sens = diag["sensitivity"]
    assert sens["d_noise"] > 0 and len(sens["d_expert"]) == 5 and "d_memory" in sens["memory"]
    pc = json.loads((res / "prechecks" / "comp1" / "egts-s0.json").read_text())  # offline P0-P3, before the test rollouts
    assert pc["P0"]["held"]["n"] > 0 and pc["P0"]["unseen"]["n"] == 2 * 1  # comp1: 2 unseen pairs x 1 demo
    assert pc["P3"]["unseen"]["diff"]["lo"] <= pc["P3"]["unseen"]["diff"]["mean"] <= pc["P3"]["unseen"]["diff"]["hi"]
    assert "Pre-checks P0-P3" in report and "| comp1 dp s0 |" in report and "| comp1 egts s0 |" in report
    bank = json.loads((res / "memory" / "comp1-s0.json").read_text())
    assert bank["entries"] > 0 and bank["bank"]["feature_space"] == bank["feature_space"]
    fleet = json.loads((res / "fleet" / "fleet.json").read_text())
    assert len(fleet["episodes"]) == 2 * 1 and fleet["final"]["retrievals"] > 0
    assert {e["robot"] for e in fleet["episodes"]} == {"robot-0", "robot-1"}
    windows = json.loads((res / "summary.json").read_text())["fleet"]["windows"]
    assert sum(w["success"]["episodes"] for w in windows) == 2 and windows[-1]["entries"] is not None
    # skillmemo really queried memd over Zenoh each chunk
    assert sum(e["status"].get("ok", 0) + e["status"].get("unreliable", 0) for e in fleet["episodes"]) > 0
    for png in ("success_rates.png", "gate_weights.png", "fleet.png"):
        assert (res / png).stat().st_size > 1000
    assert (res / "rrd" / "skillmemo.rrd").stat().st_size > 1000
    before = {p: p.stat().st_mtime for p in res.rglob("*.json") if p.parent.name in ("eval", "comp1", "train", "memory")}
    p = run(out)
    assert p.returncode == 0, p.stderr[-3000:]
    after = {p: p.stat().st_mtime for p in before}
    assert before == after
    invocations = json.loads((res / "config.json").read_text())["invocations"]
    assert len(invocations) == 2  # the resumed run adds its own time
    (res / "report.md").unlink()
    p = run(out, "--report-only")
    assert p.returncode == 0, p.stderr[-3000:]
    assert "| skillmemo |" in (res / "report.md").read_text()
    assert json.loads((res / "config.json").read_text())["invocations"] == invocations
