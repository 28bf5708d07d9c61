"""The EGTS policy with a real memd, planned ahead by AsyncPlanner, driving the pybullet UR5e in
real time; memd killed mid-episode leaves the robot running without memory."""

from __future__ import annotations

import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from skillmemo.policy_client.config import FusionConfig, MemoryBuildConfig, ModelConfig  # noqa: E402
from skillmemo.policy_client.memory import build_memory  # noqa: E402
from skillmemo.policy_client.model import EGTSPolicy  # noqa: E402
from skillmemo.policy_client.runtime import SkillMemoPolicy  # noqa: E402
from skillmemo.protocol.episodes import Episode  # noqa: E402
from skillmemo.protocol.errors import MemoryUnavailable  # noqa: E402
from skillmemo.protocol.rollout import run_episode  # noqa: E402
from skillmemo.robot_bridge.planner import AsyncPlanner  # noqa: E402

torch.set_num_threads(1)
MODEL = dict(obs_dim=70, action_dim=5, task_vocab=(5, 4), latent_dim=24, encoder_hidden=32, channels=16, expert_hidden=16,
             router_hidden=16, task_embed_dim=4, diffusion_steps=20, ddim_steps=4, horizon=8, action_steps=4)


def _ready(client, wait=30.0):
    t_end = time.monotonic() + wait
    while True:
        try:
            return client.list_banks()
        except MemoryUnavailable:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.05)


def _episodes(n=2, T=24):
    rng = np.random.default_rng(0)
    return [Episode(obs=rng.normal(size=(T, 70)).astype(np.float32), action=rng.uniform(-1, 1, (T, 5)).astype(np.float32),
                    task="put strawberry in bowl", task_tokens=np.array([0, 0]), success=True,
                    timestamps=np.arange(T) / 10.0, episode_id=f"demo{i}") for i in range(n)]


@pytest.mark.timeout(600)
def test_memd_killed_mid_episode_robot_keeps_running(rig, memd):
    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig(**MODEL)).eval()
    client = memd.client(timeout=2.0)
    _ready(client)
    build_memory(pol, _episodes(), client, MemoryBuildConfig(bank="ur5e", segment_len=8, robot_id="demo"))
    fusion = FusionConfig(bank="ur5e", delta=-1.0, lam=0.5, top_n=2, deadline_s=1.0, log_every_s=0.0,
                          insert_on_success=False, report_feedback=False)
    planner = AsyncPlanner(SkillMemoPolicy(pol, client, fusion, owns_memory=True))
    env = rig.env(task="strawberry->bowl", max_steps=40)
    killed_at = []

    def kill(k, *a):
        if k == 16:
            memd.kill()
            killed_at.append(planner.counters["chunks"])

    try:
        r = run_episode(env, planner, 7, on_step=kill)
        rep = planner.report()
    finally:
        planner.close()
    info = env.last_info
    assert r.steps == 40 and info["safety"] is None and info["stale"] is None  # ran to its time limit
    assert info["servo"]["outside_limits"] == 0
    assert rep["memory_ok"] >= 1  # memory fused before the kill
    assert rep.get("memory_unavailable", 0) + rep.get("memory_late", 0) + rep.get("memory_busy", 0) >= 1  # and not after
    assert rep["chunks"] > killed_at[0]  # planning went on without memory
    assert rep["first_sync"] == 1


def test_planner_plans_ahead_and_counts_late_chunks():
    """A policy whose planning takes longer than the look-ahead: act() holds instead of waiting."""

    class Slow:
        def __init__(self):
            self.calls = 0

        def reset(self, task, tokens):
            pass

        def predict_action_chunk(self, obs):
            self.calls += 1
            if self.calls > 1:
                time.sleep(0.3)
            return np.tile(np.array([1, 0, 0, 0, 1], np.float32), (4, 1)) * self.calls

    p = AsyncPlanner(Slow(), lead=1)
    p.reset("t", np.zeros(2, np.int64))
    out = [p.act(np.zeros(3, np.float32)) for _ in range(4)]  # chunk 1 (sync), plans chunk 2 at its last step
    held = p.act(np.zeros(3, np.float32))  # chunk 2 not ready: hold (zero deltas, grip kept)
    assert [a[0] for a in out] == [1, 1, 1, 1] and held.tolist() == [0, 0, 0, 0, 1] and p.counters["late"] == 1
    assert p.wait_plan(30.0)
    nxt = p.act(np.zeros(3, np.float32))
    assert nxt[0] == 2 and p.counters["chunks"] == 2 and p.report()["chunk_age_ms_p50"] > 0
    p.close()


@pytest.mark.timeout(600)
def test_through_the_planner_every_step_is_observed_and_inserted(memd):
    """AsyncPlanner hands the policy every step's observation (SkillMemoPolicy.observe), not one
    per chunk: the observation history holds the last To steps and the episode record all T, so
    a successful episode inserts its T // L segments."""
    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig(**MODEL)).eval()
    client = memd.client(timeout=5.0)
    _ready(client)
    build_memory(pol, _episodes(), client, MemoryBuildConfig(bank="obs", segment_len=8, robot_id="demo"))
    before = client.stats("obs")["entries"]
    fusion = FusionConfig(bank="obs", delta=-1.0, top_n=2, deadline_s=5.0, log_every_s=0.0,
                          insert_on_success=True, report_feedback=True)
    robot = SkillMemoPolicy(pol, client, fusion, owns_memory=True)
    planner = AsyncPlanner(robot)
    T, To = 24, pol.cfg.obs_steps
    obs = [np.full(70, k, np.float32) for k in range(T)]  # (70,) each, distinct per step
    try:
        planner.reset("put strawberry in bowl", np.array([0, 0]))
        for o in obs:
            planner.act(o)
        assert planner.wait_plan(60.0)
        np.testing.assert_array_equal(robot.episode_observations, np.stack(obs))  # (T, 70): every step
        np.testing.assert_array_equal(robot.observation_history, np.stack(obs[-To:]))  # (To, 70): the last To
        end = planner.end_episode(True)
        after = client.stats("obs")["entries"]
    finally:
        planner.close()
    assert len(end["inserted"]) == T // 8 and after - before == T // 8
    assert end["feedback"] is not None  # the entries used were reported too
