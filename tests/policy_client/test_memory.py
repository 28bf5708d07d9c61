"""Memory building round trip against the in-process LocalMemory."""

import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")
local = pytest.importorskip("skillmemo.memory_server.local")

from policy_synth import TINY_MODEL, make_episodes  # noqa: E402

from skillmemo.policy_client.config import MemoryBuildConfig, ModelConfig  # noqa: E402
from skillmemo.policy_client.memory import (  # noqa: E402
    build_memory,
    episode_tag,
    existing_segments,
    segment,
    trajectory_features,
)
from skillmemo.policy_client.model import EGTSPolicy  # noqa: E402
from skillmemo.protocol.errors import ErrorCode, MemoryRejected  # noqa: E402

torch.set_num_threads(1)

CFG = {**TINY_MODEL, "horizon": 8}


def _policy(seed=0):
    torch.manual_seed(seed)
    return EGTSPolicy(ModelConfig(**CFG)).eval()


def test_segment_means_and_gates():
    h = np.arange(10 * 2, dtype=np.float32).reshape(10, 2)
    g = np.arange(10 * 3, dtype=np.float32).reshape(10, 3)
    k, v, s = segment(h, g, 4)
    assert s.tolist() == [0, 4]  # the tail of 2 steps is dropped
    np.testing.assert_allclose(k[1], h[4:8].mean(0))
    np.testing.assert_array_equal(v[1], g[4:8])
    k, v, s = segment(h, g, 4, stride=3)
    assert s.tolist() == [0, 3, 6]


def test_build_memory_round_trip():
    pol = _policy()
    eps = make_episodes(2)  # 4 episodes of 40 steps
    mem = local.LocalMemory()
    rep = build_memory(pol, eps, mem, MemoryBuildConfig(bank="demo", segment_len=8, robot_id="r1"))
    assert rep.n_segments == 4 * 5 and len(rep.ids) == 20
    assert rep.bank.feature_space == pol.feature_space()
    assert (rep.bank.key_dim, rep.bank.n_experts, rep.bank.segment_len) == (24, 5, 8)

    # recompute by hand for episode 1, segment 2: h_t from explicit windows, g_t at chunk step 0
    e = eps[1]
    with torch.no_grad():
        ts = range(16, 24)
        win = np.stack([e.obs[[max(t - 1, 0), t]] for t in ts])  # (8, To=2, D)
        tok = torch.from_numpy(np.repeat(e.task_tokens[None], 8, 0))
        h = pol.encode(torch.from_numpy(win), tok)
        g = pol.moe.gate(h).probs[:, 0]
    entry = mem.entry("demo", rep.ids[5 + 2])
    np.testing.assert_allclose(entry.key, h.mean(0).numpy(), atol=1e-5)
    np.testing.assert_allclose(entry.value, g.numpy(), atol=1e-6)
    assert entry.provenance.robot_id == "r1" and entry.provenance.task == e.task
    assert entry.provenance.episode == f"{e.episode_id}@16"

    # a query with a segment's own key retrieves it first, reliably, with its gates
    [res] = mem.retrieve("demo", entry.key, top_n=1, feature_space=pol.feature_space())
    assert res.ids.tolist() == [rep.ids[7]] and res.reliable
    np.testing.assert_allclose(res.values[0], entry.value, atol=1e-6)

    # per-step features agree with the explicit computation as well
    hh, gg = trajectory_features(pol, e.obs, e.task_tokens, batch_size=7)
    np.testing.assert_allclose(hh[16:24], h.numpy(), atol=1e-5)


def test_other_checkpoint_is_refused():
    mem = local.LocalMemory()
    pol_a, pol_b = _policy(0), _policy(1)
    assert pol_a.feature_space() != pol_b.feature_space()
    assert len(pol_a.feature_space()) == 16
    build_memory(pol_a, make_episodes(1), mem, MemoryBuildConfig(bank="demo", segment_len=8))
    with pytest.raises(MemoryRejected) as ei:
        build_memory(pol_b, make_episodes(1), mem, MemoryBuildConfig(bank="demo", segment_len=8))
    assert ei.value.code == ErrorCode.BANK_EXISTS
    with pytest.raises(MemoryRejected) as ei:
        mem.retrieve("demo", np.ones(24, np.float32), 2, pol_b.feature_space())
    assert ei.value.code == ErrorCode.FEATURE_SPACE_MISMATCH
    # changing only the observation normaliser changes the feature space too
    pol_c = _policy(0)
    pol_c.encoder.obs_norm.scale.mul_(2)
    assert pol_c.feature_space() != pol_a.feature_space()


def test_building_twice_adds_nothing():
    pol = _policy()
    eps = make_episodes(2)  # 4 episodes of 40 steps
    mem = local.LocalMemory()
    cfg = MemoryBuildConfig(bank="demo", segment_len=8, robot_id="r1")
    first = build_memory(pol, eps[:3], mem, cfg)
    assert len(first.ids) == 15 and first.skipped == 0
    again = build_memory(pol, eps, mem, cfg)  # the same 3 episodes plus a new one
    assert again.ids == list(range(16, 21)) and again.skipped == 15 and again.n_segments == 20
    assert mem.stats("demo")["entries"] == 20
    tags = [e.provenance.episode for e in mem.entries("demo", limit=100)]
    assert len(tags) == len(set(tags)) == 20
    # a segment's own key retrieves one copy of it, not two
    key = mem.entry("demo", first.ids[0]).key
    [res] = mem.retrieve("demo", key, top_n=2, feature_space=pol.feature_space())
    assert res.ids.tolist()[0] == first.ids[0] and res.similarities[1] < 0.9999
    # another robot id is another provenance: its segments are its own
    other = build_memory(pol, eps[:1], mem, MemoryBuildConfig(bank="demo", segment_len=8, robot_id="r2"))
    assert len(other.ids) == 5 and other.skipped == 0
    # episodes without an id get a content hash, so they are recognised as well
    anon = [dataclasses.replace(e, episode_id="") for e in eps[:1]]
    assert episode_tag(anon[0]) == episode_tag(dataclasses.replace(anon[0]))
    assert len(build_memory(pol, anon, mem, cfg).ids) == 5
    assert build_memory(pol, anon, mem, cfg).ids == []
    # paging: with pages of 3 entries every tag is still found
    assert len(existing_segments(mem, "demo", "r1", page=3)) == 25


def test_aligned_layout_start_keys_chunk_values_overlapping():
    pol = _policy()
    e = make_episodes(1)[0]  # 40 steps
    h, g = trajectory_features(pol, e.obs, e.task_tokens, positions=True)  # (T, d), (T, H, N)
    assert g.shape == (40, 8, 5)
    _, g0 = trajectory_features(pol, e.obs, e.task_tokens)
    np.testing.assert_array_equal(g[:, 0], g0)  # position 0 is the paper's per-step gate
    k, v, s = segment(h, g, 6, stride=2, key="start")
    assert s.tolist() == list(range(0, 35, 2))  # overlapping: a start every 2 steps
    np.testing.assert_array_equal(k, h[s])  # the key is the latent of the step about to execute
    np.testing.assert_array_equal(v, g[s, :6])  # row i = the router's gate for chunk step i, planned at s
    with pytest.raises(ValueError, match="segment_len=9 <= horizon=8"):
        segment(h, g, 9)
    with pytest.raises(ValueError, match="key="):
        segment(h, g, 4, key="middle")
    # through build_memory into a real bank: the (L, N) schema validates the new layout alike
    mem = local.LocalMemory()
    rep = build_memory(pol, [e], mem, MemoryBuildConfig(bank="al", segment_len=8, stride=4, key="start", value="chunk"))
    assert rep.n_segments == len(range(0, 33, 4))
    got = mem.retrieve("al", h[[12]], 1, pol.feature_space(), -1.0)[0]
    assert got.mean_similarity == pytest.approx(1.0, abs=1e-5)  # the query at step 12 finds the entry starting there
    np.testing.assert_allclose(got.values[0], g[12], atol=1e-6)
    with pytest.raises(ValueError, match="value='chunk' needs segment_len=16"):
        build_memory(pol, [e], mem, MemoryBuildConfig(bank="al2", segment_len=16, value="chunk"))
    with pytest.raises(ValueError, match="MemoryBuildConfig.key="):
        MemoryBuildConfig(key="centre")
