"""study/research/fewshot_study.py at its smallest: one pair, one episode per arm, k in {0, 1}, a few training
steps, a two-robot fleet against a real memd; every result file, the summary, a resumed run that adds
a method (fine-tuning with rehearsal) and redoes nothing else, a real scale change refused, and bad
input refused before any work.  study/fleet.py's --tasks."""

import json

import pytest

pytest.importorskip("torch")
pytest.importorskip("pybullet")

from skillmemo.study.research import fewshot_study as fs  # noqa: E402
from skillmemo.study.research.fewshot import fewshot_data  # noqa: E402
from skillmemo.study.fleet import build_parser, tasks_from_args  # noqa: E402

PAIR = "strawberry->plate"
TINY = ["--pairs", PAIR, "--ks", "0,1", "--episodes", "1", "--force-steps", "5", "--finetune-steps", "3", "--per-train", "1",
        "--per-held", "1", "--workers", "1", "--fleet-robots", "2", "--fleet-episodes", "1", "--fleet-capacity", "8"]


def test_tiny_study_writes_every_result_and_resumes(tmp_path, capsys):
    work, out = tmp_path / "work", tmp_path / "out"
    args = ["--work", str(work), "--out", str(out), *TINY]
    # first without the rehearsal arm (the study as it first ran) ...
    assert fs.main([*args, "--methods", "none,gate,mechanism,none-own,finetune"]) == 0
    first = {p: p.stat().st_mtime_ns for p in (out / "arms").glob("*.json")}
    assert {p.stem for p in first} == {"none", "none-own", "gate-k0", "gate-k1", "mechanism-k0", "mechanism-k1", "finetune-k1"}
    # ... then resumed with every method: only the new method's arm runs, the others are kept as they are
    assert fs.main(args) == 0
    arms = {p.stem for p in (out / "arms").glob("*.json")}
    # k-free arms once; fine-tuning (either) has no k = 0 arm (it is `none`)
    assert arms == {p.stem for p in first} | {"finetune-mix-k1"}
    assert first == {p: p.stat().st_mtime_ns for p in first}
    for name in arms:
        r = json.loads((out / "arms" / f"{name}.json").read_text())
        assert list(r["outcomes"]) == [PAIR] and len(r["outcomes"][PAIR]) == 1 and r["n"] == 1
        assert int(next(iter(r["outcomes"][PAIR]))) >= 2_000_000  # a test seed (sim_bridge.tasks.SEED_RANGES)
    mem = lambda name: json.loads((out / "arms" / f"{name}.json").read_text())["memory"][PAIR]  # noqa: E731
    for name in ("none", "none-own", "finetune-k1", "finetune-mix-k1"):  # memory off: every chunk says so
        assert mem(name)["status"] == {"off": mem(name)["chunks"]} and mem(name)["chunks"] > 0
    g = mem("gate-k1")
    assert g["chunks"] > 0 and g["status"].get("ok", 0) + g["status"].get("unreliable", 0) == g["chunks"]  # queried every chunk
    assert mem("mechanism-k0")["mean_similarity"] is not None
    assert json.loads((out / "arms" / "finetune-k1.json").read_text())["finetune_seconds"] > 0
    mix = json.loads((out / "arms" / "finetune-mix-k1.json").read_text())
    assert mix["finetune_seconds"] > 0 and mix["finetune_steps"] == 3
    # rehearsal: the one pair demo replicated to about half of the windows, beside the 16 training demos
    train_eps, pool = fewshot_data(work, (PAIR,))
    assert mix["finetune_mix"]["copies"] == fs.mix_copies(pool[PAIR][:1], train_eps) > 1
    assert mix["finetune_mix"]["train_demos"] == len(train_eps) == 16 and mix["finetune_mix"]["k_demos"] == 1
    assert 0.3 < mix["finetune_mix"]["k_window_share"] < 0.7
    assert (work / "ckpt" / "finetune-mix-base-m-k1-s3-strawberry_plate.pt").exists()
    ins = json.loads((out / "insert_seconds.json").read_text())
    assert ins["1"]["gate_entries_added"] >= 1  # the pair's demo really went into the bank
    assert (out / "retrieval_share.json").exists()  # written even when the pair has no offline test demo (here: {})

    s = json.loads((out / "summary.json").read_text())
    assert s["rates"]["finetune"]["0"]["ran"] == "= none" and s["rates"]["gate"]["1"]["n"] == 1
    assert s["rates"]["finetune-mix"]["0"]["ran"] == "= none" and s["rates"]["finetune-mix"]["1"]["ran"] == "own arm"
    got = {(d["a"], d["b"], d["k"]) for d in s["paired"]}
    assert {("gate", "none", 0), ("gate", "none", 1), ("mechanism", "none-own", 1), ("finetune", "none", 1),
            ("gate", "finetune", 1), ("mechanism", "finetune", 1), ("finetune-mix", "none", 1), ("gate", "finetune-mix", 1),
            ("mechanism", "finetune-mix", 1), ("finetune-mix", "finetune", 1)} <= got
    assert not {d for d in got if "finetune-mix" in d[:2] and d[2] == 0}  # at k = 0 it is `none`: no comparison
    assert all(d["n"] == 1 for d in s["paired"])
    assert s["finetune_mix_seconds"]["1"] == mix["finetune_seconds"] and s["finetune_mix"]["1"] == mix["finetune_mix"]
    md = (out / "summary.md").read_text()
    assert "| method | k = 0 | k = 1 |" in md and "| gate | none | 1 | 1 |" in md and "## Fleet from k = 0" in md
    assert "| finetune-mix | " in md and "| mechanism | finetune-mix | 1 | 1 |" in md
    assert (out / "success_vs_k.png").stat().st_size > 1000

    fleet = json.loads((out / "fleet" / "fleet.json").read_text())
    assert {e["robot"] for e in fleet["episodes"]} == {"robot-0", "robot-1"}
    assert {e["task"] for e in fleet["episodes"]} == {PAIR} and {e["group"] for e in fleet["episodes"]} == {""}
    assert fleet["final"]["retrievals"] > 0 and fleet["capacity"] == 8
    # seeded from training demos only: every seeded entry is the demos' and none of a held-out pair
    assert s["fleet"]["entries_by_origin"].get("demos", 0) > 0 and s["fleet"]["seeded_episodes"] > 0

    # resumed: nothing is rerun, only the summary rewritten
    stamps = {p: p.stat().st_mtime_ns for p in (out / "arms").glob("*.json")}
    fleet_stamp = (out / "fleet" / "fleet.json").stat().st_mtime_ns
    capsys.readouterr()
    assert fs.main(args) == 0  # (no time bound: the unchanged files below show nothing was rerun)
    assert stamps == {p: p.stat().st_mtime_ns for p in (out / "arms").glob("*.json")}
    assert (out / "fleet" / "fleet.json").stat().st_mtime_ns == fleet_stamp
    assert len(json.loads((out / "timing.json").read_text())["invocations"]) == 3

    # another scale on the same --out is refused, naming the file, instead of mixing results
    assert fs.main([*args, "--episodes", "2"]) == 2
    assert "holds 1 episodes" in capsys.readouterr().err
    assert fs.main([*args, "--finetune-steps", "4"]) == 2  # fine-tuned arms of another budget
    assert "finetune-k1.json was fine-tuned 3 steps, this run asks for finetune_steps=4" in capsys.readouterr().err
    assert stamps == {p: p.stat().st_mtime_ns for p in (out / "arms").glob("*.json")}


def test_mix_copies_balances_windows_and_refuses_no_demos():
    import numpy as np

    from skillmemo.protocol.episodes import Episode

    def ep(T):
        return Episode(obs=np.zeros((T, 3), np.float32), action=np.zeros((T, 2), np.float32), task="t",  # (T, D)
                       task_tokens=np.zeros(2, np.int64), success=True, timestamps=np.arange(T) / 10.0)

    assert fs.mix_copies([ep(10)], [ep(50), ep(50)]) == 10  # 10 copies x 10 steps against 100 training steps
    assert fs.mix_copies([ep(10), ep(30)], [ep(100)]) == 2  # round(100 / 40)
    assert fs.mix_copies([ep(100)], [ep(10)]) == 1  # never fewer than the demos themselves
    with pytest.raises(ValueError, match="k = 0 has nothing to fine-tune on"):
        fs.mix_copies([], [ep(10)])


@pytest.mark.parametrize("flag, value, words", [
    ("--pairs", "corn->bowl", "FewShotStudyConfig.pairs=('corn->bowl',) names 'corn->bowl', not a held-out pair"),
    ("--ks", "0,11", "FewShotStudyConfig.ks=(0, 11) asks for more demos than the memory pool holds"),
    ("--methods", "none,replay", "FewShotStudyConfig.methods=('none', 'replay') names 'replay'"),
    ("--episodes", "0", "FewShotStudyConfig.episodes=0 must be >= 1"),
])
def test_bad_config_is_refused_before_any_work(tmp_path, capsys, flag, value, words):
    assert fs.main(["--work", str(tmp_path / "w"), "--out", str(tmp_path / "o"), flag, value]) == 2
    assert words in capsys.readouterr().err
    assert not (tmp_path / "w").exists() and not (tmp_path / "o").exists()


def test_robot_tasks_flag():
    ap = build_parser()
    base = ["--ckpt", "x.pt", "--log", "l.jsonl", "--bank", "b", "--robot-id", "r"]
    tasks, split = tasks_from_args(ap.parse_args(base))
    assert split.name == "comp1" and tasks == list(split.eval_tasks)
    tasks, split = tasks_from_args(ap.parse_args([*base, "--tasks", "strawberry->plate, lemon->bowl"]))
    assert [t.short for t in tasks] == ["strawberry->plate", "lemon->bowl"] and split is None
    tasks, split = tasks_from_args(ap.parse_args([*base, "--tasks", "strawberry->plate", "--split", "comp1"]))
    assert split.name == "comp1" and not split.is_seen(tasks[0])  # comp1's unseen pair, so its group is "unseen"
    with pytest.raises(ValueError, match="Task.obj='nope'"):
        tasks_from_args(ap.parse_args([*base, "--tasks", "nope->plate"]))
    with pytest.raises(ValueError, match="repeats a task"):
        tasks_from_args(ap.parse_args([*base, "--tasks", "lemon->bowl,lemon->bowl"]))
    with pytest.raises(ValueError, match="names no task"):
        tasks_from_args(ap.parse_args([*base, "--tasks", " , "]))


def test_bench_fewshot_reply_sizes_and_chunk_timing(tmp_path):
    import sys
    from pathlib import Path

    import numpy as np

    sys.path.insert(0, str(Path(__file__).parents[3] / "bench"))
    import bench_fewshot as bf

    from skillmemo.protocol import wire

    r = bf.reply_bytes(top_n=2, L=16, A=7, N=5)
    assert r["action_raw_bytes"] == 2 * 16 * 7 * 4
    assert r["no_values"] < r["gate_reply"] < r["action_reply"] < r["gate_and_action_reply"]
    # the framing of one values array: gates + actions cost the raw action bytes and at most a few header bytes more
    assert r["action_raw_bytes"] <= r["added_by_actions"] <= r["action_raw_bytes"] + 4
    # what was measured is a reply memd's client decodes back
    res = bf.RetrievalResult(np.arange(2), np.full(2, 0.9, np.float32), 0.9, True, 0.5, np.ones((2, 16, 7), np.float32))
    back = wire.result(wire.decode_reply(wire.RetrieveReply, wire.encode(wire.RetrieveReply(results=[wire.result_wire(res)])))
                       .results[0])
    assert back.values.shape == (2, 16, 7)
    # no study data under tmp_path: untrained models of the study's sizes and a random bank
    t = bf.bench_chunks(tmp_path, reps=3, entries=300)
    assert not t["real_models_and_bank"] and t["bank_entries"] == 300 and t["reps"] == 3
    assert set(t["arms"]) == {"base-m off", "base-m gate", "regent-goal-m off", "regent-goal-m + memory", "retrieval alone"}
    assert all(v["p50_ms"] > 0 for v in t["arms"].values()) and t["ratio_mechanism_vs_own_off"] > 0
