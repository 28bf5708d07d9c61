"""Evaluation harness: Wilson intervals, per-task tables, held-out seeds, MCAP and Rerun output."""

import json

import numpy as np
import pytest

from skillmemo.sim_bridge.evaluate import wilson_interval


@pytest.mark.parametrize(
    "k, n, lo, hi",
    [(0, 10, 0.0, 0.2775), (10, 10, 0.7225, 1.0), (5, 10, 0.2366, 0.7634), (38, 40, 0.8349, 0.9862), (1, 1, 0.2065, 1.0)],
)
def test_wilson_interval_reference_values(k, n, lo, hi):
    a, b = wilson_interval(k, n)
    assert abs(a - lo) < 1e-3 and abs(b - hi) < 1e-3


def test_wilson_interval_contains_estimate_and_narrows():
    for n in (5, 20, 100):
        for k in range(n + 1):
            a, b = wilson_interval(k, n)
            assert 0 <= a <= k / n <= b <= 1
    assert np.diff(wilson_interval(50, 100)) < np.diff(wilson_interval(5, 10))
    with pytest.raises(ValueError):
        wilson_interval(11, 10)


pb = pytest.importorskip("pybullet")

from skillmemo.protocol.episodes import read_episodes  # noqa: E402
from skillmemo.sim_bridge.evaluate import evaluate  # noqa: E402
from skillmemo.sim_bridge.expert import ScriptedExpert  # noqa: E402


class GatedExpert(ScriptedExpert):
    """The expert with made-up MoE telemetry, to exercise the recording of gates and memory."""

    def telemetry(self):
        g = np.full(5, 0.05)
        g[min(self.phase, 4)] = 0.8
        return {**super().telemetry(), "gates": g, "similarity": 0.9 - 0.01 * self.phase, "reliable": self.phase < 4}


class Idle:
    def reset(self, task, task_tokens):
        self.task = task

    def act(self, obs):
        return np.zeros(5, dtype=np.float32)


def test_expert_report_with_recordings(tmp_path):
    rep = evaluate(GatedExpert(), split="comp1", episodes=2, policy_name="expert", progress=False,
                   mcap_path=tmp_path / "ep.mcap", rrd_path=tmp_path / "ep.rrd")
    assert [t.task for t in rep.tasks] == ["strawberry->bowl", "lemon->plate", "strawberry->plate", "lemon->bowl"]
    assert [t.group for t in rep.tasks] == ["seen", "seen", "unseen", "unseen"]
    assert all(t.successes == 2 and t.rate == 1.0 for t in rep.tasks)
    assert all(t.seeds == [2_000_000, 2_000_001] for t in rep.tasks)  # the same held-out layouts per task
    summ = rep.group_summary()
    assert summ["unseen"]["episodes"] == 4 and summ["all"]["successes"] == 8
    md = rep.to_markdown()
    assert "| strawberry->plate | unseen | 2 | 2 | 100.0% |" in md and "**all**" in md
    jp, mp = rep.save(tmp_path)
    data = json.loads(jp.read_text())
    assert data["summary"]["all"]["rate"] == 1.0 and len(data["tasks"]) == 4
    eps = read_episodes(tmp_path / "ep.mcap")
    assert len(eps) == 8 and all(e.success for e in eps)
    tel = eps[0].meta["telemetry"]
    assert len(tel) == len(eps[0]) and len(tel[0]["gates"]) == 5 and tel[0]["reliable"] is True
    rrd = (tmp_path / "ep.rrd").read_bytes()
    assert rrd[:4] == b"RRF2" and len(rrd) > 10_000


def test_idle_policy_scores_zero_with_interval():
    rep = evaluate(Idle(), tasks=["butter->pot"], episodes=2, seeds="val", progress=False, env_overrides={"max_steps": 10})
    (t,) = rep.tasks
    assert t.successes == 0 and t.failed_seeds == [1_000_000, 1_000_001]
    assert t.ci_low == 0.0 and 0.6 < t.ci_high < 0.7


def test_training_seeds_refused():
    with pytest.raises(ValueError, match="training seeds"):
        evaluate(Idle(), tasks=["butter->pot"], episodes=1, seeds="train", progress=False)
    with pytest.raises(ValueError, match="no tasks"):
        evaluate(Idle(), episodes=1, progress=False)


class LifelongExpert(ScriptedExpert):
    """Telemetry before any chunk is planned is NaN; end_episode gets the outcome."""

    def __init__(self):
        super().__init__()
        self.outcomes = []

    def telemetry(self):
        return {"gates": np.full(3, np.nan, np.float32), "memory_status": "timeout", "chunk": np.int64(0)}

    def end_episode(self, success):
        self.outcomes.append(success)
        return {"inserted": [1, 2], "feedback": None}


def test_end_episode_called_and_telemetry_strict_json(tmp_path):
    pol = LifelongExpert()
    evaluate(pol, tasks=["corn->table"], episodes=2, seeds="val", progress=False, mcap_path=tmp_path / "e.mcap",
             rrd_path=tmp_path / "e.rrd")
    assert pol.outcomes == [True, True]
    (e, _) = read_episodes(tmp_path / "e.mcap")
    assert e.meta["telemetry"][0] == {"gates": [None, None, None], "memory_status": "timeout", "chunk": 0}
    assert e.meta["end_episode"] == {"inserted": [1, 2], "feedback": None}


def test_parallel_workers_match_serial(tmp_path):
    from skillmemo.sim_bridge.evaluate import PolicySpec

    kw = dict(tasks=["lemon->pot", "corn->bowl"], episodes=2, seeds="val", seed_offset=10, progress=False)
    serial = evaluate(PolicySpec("expert"), mcap_path=tmp_path / "s.mcap", **kw)
    par = evaluate(PolicySpec("expert"), workers=2, mcap_path=tmp_path / "p.mcap", rrd_path=tmp_path / "p.rrd", **kw)
    assert [(t.task, t.successes, t.seeds, t.mean_steps) for t in serial.tasks] == [
        (t.task, t.successes, t.seeds, t.mean_steps) for t in par.tasks
    ]
    for a, b in zip(read_episodes(tmp_path / "s.mcap"), read_episodes(tmp_path / "p.mcap")):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.action, b.action)
    assert (tmp_path / "p.rrd").read_bytes()[:4] == b"RRF2"
    with pytest.raises(ValueError, match="PolicySpec"):
        evaluate(ScriptedExpert(), workers=2, **kw)


class ClosingIdle(Idle):
    closed = 0

    def close(self):
        ClosingIdle.closed += 1


def make_closing_idle():
    return ClosingIdle()


def test_policy_built_from_spec_is_closed():
    import sys

    from skillmemo.sim_bridge.evaluate import PolicySpec

    ClosingIdle.closed = 0
    evaluate(PolicySpec(f"{sys.modules[__name__].__name__}:make_closing_idle"), tasks=["lemon->bowl"], episodes=1,
             seeds="val", progress=False, env_overrides={"max_steps": 3})
    assert ClosingIdle.closed == 1
    pol = ClosingIdle()
    evaluate(pol, tasks=["lemon->bowl"], episodes=1, seeds="val", progress=False, env_overrides={"max_steps": 3})
    assert ClosingIdle.closed == 1  # a policy passed in stays the caller's to close


def test_eval_markdown_shows_the_fused_share_and_flags_a_low_one():
    from skillmemo.sim_bridge.evaluate import EvalReport, TaskResult

    def rep(used):
        mem = {"chunks": 20, "status": {"ok": int(20 * used), "late": 20 - int(20 * used)}, "used_fraction": used}
        return EvalReport("skillmemo", "comp1", "test", 0, [TaskResult("lemon->bowl", "lemon->bowl", "unseen", 2, 1, 0.5,
                                                                        0.1, 0.9, 100.0, 1.0, [1, 2], [2], mem)], 1.0)

    low = rep(0.4).to_markdown()
    assert "| lemon->bowl | unseen | 2 | 1 | 50.0% | [10.0, 90.0] | **40% of 20: not a measurement of memory** (late 60%) |" in low
    assert "Memory was fused in only 40% of the 20 chunks" in low
    high = rep(0.9).to_markdown()
    assert "| 90% of 20 |" in high and "not a measurement" not in high
    off = EvalReport("egts", "comp1", "test", 0, [TaskResult("lemon->bowl", "lemon->bowl", "unseen", 2, 1, 0.5, 0.1, 0.9,
                                                             100.0, 1.0, [1, 2], [2], {"chunks": 20, "status": {"off": 20},
                                                                                      "used_fraction": 0.0})], 1.0)
    assert "| 50.0% | [10.0, 90.0] | - |" in off.to_markdown()


def test_kept_workers_match_serial_across_calls(tmp_path):
    """EvalWorkers: the same processes serve several evaluate calls (start-up paid once), each
    call with a policy of its own, and every episode is the serial run's."""
    from skillmemo.sim_bridge.evaluate import EvalWorkers, PolicySpec

    kw = dict(episodes=1, seeds="val", progress=False)
    with EvalWorkers(2) as w:
        runs = [(tasks, off, evaluate(PolicySpec("expert"), tasks=tasks, seed_offset=off, workers=w,
                                      mcap_path=tmp_path / f"k{off}.mcap", **kw))
                for tasks, off in ((["lemon->pot", "corn->bowl"], 10), (["corn->bowl", "lemon->plate"], 11))]
        assert w.calls == 2
    with pytest.raises(ValueError, match="closed"):
        evaluate(PolicySpec("expert"), tasks=["corn->bowl"], workers=w, **kw)
    for tasks, off, par in runs:
        serial = evaluate(PolicySpec("expert"), tasks=tasks, seed_offset=off, mcap_path=tmp_path / f"s{off}.mcap", **kw)
        assert [(t.task, t.successes, t.seeds) for t in serial.tasks] == [(t.task, t.successes, t.seeds) for t in par.tasks]
        for a, b in zip(read_episodes(tmp_path / f"s{off}.mcap"), read_episodes(tmp_path / f"k{off}.mcap")):
            np.testing.assert_array_equal(a.action, b.action)  # same machine, same code, same seed: bit for bit
