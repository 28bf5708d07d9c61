"""skillmemo-study curve at its smallest: two milestones of one method with an inference-time variant,
the table and plot, then a rerun that trains nothing more and a longer schedule that goes on from
the training state."""

import json
import subprocess
import sys

import pytest

pytest.importorskip("torch")
pytest.importorskip("pybullet")

TINY = ["--methods", "dp", "--val-episodes", "1", "--demos-per-task", "2", "--checkpoint-every", "10", "--workers", "1",
        "--model", json.dumps({"latent_dim": 16, "channels": 16, "n_blocks": 2, "expert_hidden": 16, "router_hidden": 16,
                               "encoder_hidden": 16, "task_embed_dim": 4, "diffusion_steps": 10, "ddim_steps": 2}),
        "--train", json.dumps({"batch_size": 8, "lr_schedule": "constant"}), "--variants", json.dumps({"ta4": {"action_steps": 4}})]


def curve(out, *extra):
    return subprocess.run([sys.executable, "-m", "skillmemo.study.cli", "curve", "--out", str(out), *TINY, *extra],
                          capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_curve_points_variants_resume_and_extension(tmp_path):
    out = tmp_path / "c"
    p = curve(out, "--milestones", "10,20")
    assert p.returncode == 0, p.stderr[-3000:]
    res = out / "results"
    s = json.loads((res / "curve.json").read_text())
    assert [(r["step"], r.get("variant")) for r in s["rows"]] == [(10, None), (10, "ta4"), (20, None), (20, "ta4")]
    assert all(r["all_n"] == 4 for r in s["rows"])  # comp1's 2 seen + 2 unseen tasks, 1 validation episode each
    assert s["rows"][2]["train_cpu_h"] > s["rows"][0]["train_cpu_h"] > 0
    assert (res / "curve.png").exists() and "| dp | 0 | 20 | ta4 |" in (res / "curve.md").read_text()
    point = json.loads((res / "comp1" / "dp-s0" / "step-20.json").read_text())
    assert point["eval"]["seed_range"] == "val" and point["train"]["lr_schedule"] == "constant"
    before = {f.name: f.stat().st_mtime_ns for f in (res / "comp1" / "dp-s0").iterdir()}
    p = curve(out, "--milestones", "10,20")  # nothing left: nothing is redone
    assert p.returncode == 0, p.stderr[-3000:]
    assert {f.name: f.stat().st_mtime_ns for f in (res / "comp1" / "dp-s0").iterdir()} == before
    p = curve(out, "--milestones", "10,20,30")  # a longer schedule resumes from the state at step 20
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads((res / "curve.json").read_text())
    assert [r["step"] for r in s["rows"] if "variant" not in r] == [10, 20, 30]


def test_curve_refuses_a_cosine_recipe_and_a_bad_variant(tmp_path):
    from skillmemo.study.curve import main

    assert main(["--out", str(tmp_path), "--train", '{"lr_schedule": "cosine"}']) == 2
    assert main(["--out", str(tmp_path), "--variants", '{"x": {"use_memory": true}}']) == 2
    assert main(["--out", str(tmp_path), "--variants", '{"x": {"action_stepz": 4}}']) == 2
    assert main(["--out", str(tmp_path), "--milestones", "20,10"]) == 2
    assert not any(tmp_path.iterdir())


def _point(path, failed: list[int], seeds=range(10)):
    tasks = [{"task": "strawberry->bowl", "group": "seen", "episodes": len(seeds), "successes": len(seeds) - len(failed),
              "seeds": list(seeds), "failed_seeds": failed}]
    rate = (len(seeds) - len(failed)) / len(seeds)
    summary = {g: {"rate": rate, "episodes": len(seeds)} for g in ("seen", "all")}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"train_cpu_s": 36.0, "mse": 0.01, "eval": {"summary": summary, "tasks": tasks}}))


def test_report_against_a_baseline_curve_is_paired_on_the_same_episodes(tmp_path):
    from skillmemo.study.curve import CurveConfig, summarise

    base, abl = tmp_path / "base", tmp_path / "abl"
    _point(base / "comp1" / "dp-s0" / "step-10.json", failed=[7, 8, 9])
    _point(base / "comp1" / "dp-s0" / "step-10-ta4.json", failed=[9])
    _point(abl / "comp1" / "dp-s0" / "step-10.json", failed=[0])  # fails one the baseline won, wins 3 it lost
    _point(abl / "comp1" / "dp-s0" / "step-10-ta4.json", failed=[])
    _point(abl / "comp1" / "dp-s0" / "step-20.json", failed=[])  # the baseline has no 20: no comparison
    cfg = CurveConfig(out=str(tmp_path / "w"), results=str(abl), methods=("dp",), milestones=(10, 20),
                      variants={"ta4": {"action_steps": 4}}, baseline=str(base), report_only=True)
    rows = summarise(cfg)["rows"]
    assert [(r["step"], r.get("variant")) for r in rows] == [(10, None), (10, "ta4"), (20, None)]
    vs = rows[0]["vs_baseline"]
    assert vs["n"] == 10 and vs["diff"] == pytest.approx(0.2) and (vs["a_only"], vs["b_only"]) == (3, 1)
    assert rows[1]["vs_baseline"]["diff"] == pytest.approx(0.1) and rows[2]["vs_baseline"] is None
    md = (abl / "curve.md").read_text()
    assert "against baseline" in md and "+20.0 [" in md
    assert summarise(CurveConfig(out=str(tmp_path / "w"), results=str(abl), methods=("dp",), milestones=(10,),
                                 report_only=True))["rows"][0]["vs_baseline"] is None


@pytest.mark.slow
def test_sigterm_to_the_curve_alone_stops_its_training_workers(tmp_path):
    """`kill PID` of `skillmemo-study curve` (not of its group): the pool's training processes go
    with it (they used to be orphaned and train on), and the resume line is printed."""
    import signal

    from running import Running, script

    out = tmp_path / "c"
    # TINY's later flags win: both methods at once, one pool worker each, a milestone never reached
    run = Running([script("skillmemo-study"), "curve", "--out", out, *TINY, "--methods", "dp,egts", "--workers", "2",
                   "--milestones", "100000", "--checkpoint-every", "1000"])
    try:
        run.wait_for("train: step")  # a worker is training (its progress line)
        rc, err = run.stop(signal.SIGTERM, group=False)
        gone = run.group_gone()
    finally:
        run.kill()
    assert rc == 143, err[-3000:]
    assert "skillmemo-study curve: terminated" in err and "run the same command again" in err
    assert gone, "a training worker outlived the curve"
