"""The study's result records: what is written reads back as the same type, strictly."""

import json

import pytest

from skillmemo.sim_bridge.evaluate import EvalReport, TaskResult
from skillmemo.study.layout import ChunkLatency, FleetEpisode, FleetRun, FusionChoice, ResultLayout, RunRecord, write_json

EPISODE = dict(robot="robot-0", episode=0, task="a->b", group="seen", seed=2_000_000, success=True, steps=40, t_end=1.5e9,
               inserted=2, feedback=3, status={"ok": 5}, latency_ms_p50=3.0, latency_ms_p99=6.0)


def _report():
    t = TaskResult("a->b", "put a in b", "unseen", 3, 2, 2 / 3, 0.2, 0.9, 40.0, 1.0, [1, 2, 3], [2], {"chunks": 4, "status": {"ok": 4}})
    return EvalReport("skillmemo", "comp1", "test", 0, [t], 3.0, {"max_steps": 100})


@pytest.mark.parametrize("record", [
    FusionChoice(lam=0.5, delta=0.8, split="comp1", seed=0, grid=[{"lam": 0.5, "delta": 0.8, "rate": 0.5}]),
    ChunkLatency(ckpt="x.pt", n_experts=5, chunk_p50_ms=9.5, chunk_p90_ms=11.0, ddim_steps=8),
    FleetRun(bank="fleet", capacity=10, robots=2, final={"entries": 3}, t0=1.0, samples=[{"t": 1.0}],
             episodes=[FleetEpisode(**EPISODE)], lam=0.5, delta=0.5),
    RunRecord(config={"preset": "smoke"}, stage_seconds={"train": 1.0}, invocations=[], wall_seconds=2.0),
])
def test_records_round_trip_through_json(tmp_path, record):
    p = tmp_path / "r.json"
    write_json(p, record.to_json())
    assert type(record).from_json(json.loads(p.read_text())) == record


def test_eval_report_round_trips_and_keeps_its_summary_derived():
    rep = _report()
    d = json.loads(json.dumps(rep.to_json()))
    assert "reused_from" not in d and d["summary"]["unseen"]["successes"] == 2
    back = EvalReport.from_json(d)
    assert back == rep and back.to_json() == rep.to_json()
    assert back.tasks[0].outcomes() == {1: True, 2: False, 3: True}


@pytest.mark.parametrize("bad", [[], {"tasks": "x"}, {"tasks": [{"task": "a"}]}, {**_report().to_json(), "surprise": 1}])
def test_eval_report_refuses_what_it_did_not_write(bad):
    with pytest.raises(ValueError):
        EvalReport.from_json(bad)


@pytest.mark.parametrize("bad", [{**EPISODE, "extra": 1}, {k: v for k, v in EPISODE.items() if k != "t_end"}, [1]])
def test_records_name_unknown_and_missing_fields(bad):
    with pytest.raises(ValueError, match="FleetEpisode"):
        FleetEpisode.from_json(bad)


def test_result_layout_reads_none_until_written(tmp_path):
    lay = ResultLayout(tmp_path)
    assert lay.load_eval("comp1", "dp", 0) is None and lay.load_fusion_choice() is None and lay.load_fleet() is None
    write_json(lay.eval("comp1", "dp", 0), _report().to_json())
    assert lay.load_eval("comp1", "dp", 0) == _report()
    assert lay.eval("comp1", "dp", 0).relative_to(tmp_path).as_posix() == "eval/comp1/dp-s0.json"
