"""Action-carrying in-process memory: retrieval with task provenance, SDEdit prior, retrieval-conditioned
denoising (REGENT-style, ModelConfig.retrieval_cond), interpolation, and the closed-loop wrapper."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from policy_synth import TINY_MODEL, make_episodes  # noqa: E402

from skillmemo.policy_client.action_memory import (  # noqa: E402
    ActionMemory,
    FewShotPolicy,
    Mechanism,
    RetrievalSampler,
    interpolate_nearest,
    retrieved_tensor,
    sample_with_prior,
)
from skillmemo.policy_client.config import ModelConfig, TrainConfig  # noqa: E402
from skillmemo.policy_client.dataset import EpisodeDataset  # noqa: E402
from skillmemo.policy_client.trainer import Trainer, build_policy, train_policy  # noqa: E402

torch.set_num_threads(1)
PAIRS = ((0, 0), (1, 1), (0, 1))


def _policy(retrieval_cond=0, eps=None):
    eps = eps or make_episodes(3, PAIRS)
    ds = EpisodeDataset(eps, 2, 16)
    return build_policy(ModelConfig(**TINY_MODEL, retrieval_cond=retrieval_cond), ds, seed=0).eval(), ds, eps


def test_default_model_is_unchanged_by_the_option():
    pol, _, _ = _policy(0)
    assert ModelConfig().retrieval_cond == 0
    assert pol.denoiser.inp.in_features == TINY_MODEL["action_dim"]  # same parameters as before: old checkpoints load
    with pytest.raises(ValueError, match="retrieval_cond=0"):
        pol.denoiser(torch.zeros(1, 16, 4), torch.zeros(1, dtype=torch.long), torch.zeros(1, 24), torch.ones(1, 16, 5) / 5,
                     torch.zeros(1, 1, 16, 5))
    with pytest.raises(ValueError, match="retrieval_cond"):
        ModelConfig(retrieval_cond=-1)


def test_task_filter_retrieves_only_the_querys_task_and_pads():
    pol, _, eps = _policy()
    mem = ActionMemory.from_episodes(pol, eps, key="obs")
    assert len(mem) == sum(len(e) for e in eps) and mem.values.shape[1:] == (16, 4)
    e = eps[2]  # task (0, 1)
    obs = np.asarray(e.obs, np.float32)[[5, 6]][:, None].repeat(2, 1)  # (2, To, D_obs)
    tok = np.repeat(e.task_tokens[None], 2, 0)
    idx, sim = mem.retrieve(mem.query_keys(pol, obs, tok), 3, tokens=tok)
    assert (mem.tokens[idx] == e.task_tokens).all()
    assert np.all(np.diff(sim, axis=1) <= 1e-6)  # best first
    unfiltered, _ = mem.retrieve(mem.query_keys(pol, obs, tok), 50)
    assert (mem.tokens[unfiltered] != e.task_tokens).any(axis=-1).any()  # without the filter other tasks come back
    small = ActionMemory(mem.key, mem.keys[:2], mem.values[:2], mem.tokens[:2], mem.episode[:2])
    idx, sim = small.retrieve(mem.query_keys(pol, obs, tok), 4)
    assert (idx[:, 2:] == -1).all() and np.isneginf(sim[:, 2:]).all()
    with pytest.raises(ValueError, match="query shape"):
        mem.retrieve(np.zeros((1, 3), np.float32), 1)
    with pytest.raises(ValueError, match="key='gates'"):
        ActionMemory.from_episodes(pol, eps, key="gates")


def test_sdedit_strength_zero_is_the_policy_and_the_prior_pulls_the_chunk():
    pol, ds, eps = _policy()
    b = ds.batch(np.arange(0, 40, 5))
    plan = pol.plan(torch.from_numpy(b["obs"]), torch.from_numpy(b["tokens"]))
    own = pol.action_norm.normalize(pol.sample(plan, generator=torch.Generator().manual_seed(3)))
    prior = torch.full_like(own, 0.7)  # (B, H, D_act)
    zero = sample_with_prior(pol, plan, prior, 0.0, torch.Generator().manual_seed(3))
    assert torch.allclose(zero, own, atol=1e-5)
    strong = sample_with_prior(pol, plan, prior, 0.9, torch.Generator().manual_seed(3))
    assert (strong - prior).abs().mean() < (own - prior).abs().mean()
    some = sample_with_prior(pol, plan, prior, 0.9, torch.Generator().manual_seed(3), has_prior=torch.arange(8) < 4)
    assert torch.allclose(some[4:], own[4:], atol=1e-5) and torch.allclose(some[:4], strong[:4], atol=1e-5)
    with pytest.raises(ValueError, match="strength=1.5"):
        sample_with_prior(pol, plan, prior, 1.5)


def test_retrieval_sampler_uses_other_episodes_of_the_same_task_only():
    pol, ds, _ = _policy(2)
    rs = RetrievalSampler(pol, ds, 2, pool_sizes=(1, 2), drop=0.0)
    ok = rs.nn_idx >= 0
    src = np.repeat(np.arange(len(ds))[:, None], rs.nn_idx.shape[1], 1)[ok]
    dst = rs.nn_idx[ok]
    assert (ds.ep_idx[src] != ds.ep_idx[dst]).all()  # never its own episode
    assert (ds.tokens[ds.ep_idx[src]] == ds.tokens[ds.ep_idx[dst]]).all()  # always the same task
    ret = rs.batch(np.arange(10), np.random.default_rng(0))
    assert ret.shape == (10, 2, 16, 5) and (ret[..., 4] != 0).any()
    assert (RetrievalSampler(pol, ds, 2, drop=1.0).batch(np.arange(10), np.random.default_rng(0)) == 0).all()
    with pytest.raises(ValueError, match="drop=2"):
        RetrievalSampler(pol, ds, 2, drop=2)


def test_retrieval_sampler_random_neighbours_control():
    """neighbours="random": a random step of another episode of the same task, with its true similarity."""
    from skillmemo.policy_client.action_memory import similarity

    pol, ds, _ = _policy(2)
    near = RetrievalSampler(pol, ds, 1, pool_sizes=(2,), drop=0.0)
    rnd = RetrievalSampler(pol, ds, 1, pool_sizes=(2,), drop=0.0, neighbours="random")
    idx = np.arange(len(ds))
    a, b = near.batch(idx, np.random.default_rng(0)), rnd.batch(idx, np.random.default_rng(0))  # (n, 1, H, D_act + 1)
    got = b[:, 0, 0, 4].numpy()  # (n,) the similarity channel
    for s in range(0, len(ds), 3):  # each pick is a step of another episode of the same task, with its true similarity
        cand = np.flatnonzero((ds.ep_idx != ds.ep_idx[s]) & (ds.tokens[ds.ep_idx] == ds.tokens[ds.ep_idx[s]]).all(1))
        sims = similarity(rnd.keys[s: s + 1], rnd.keys[cand], rnd.metric)[0]  # (c,)
        hit = cand[np.abs(sims - got[s]) < 1e-5]
        assert len(hit) and any(np.array_equal(rnd.values[h], b[s, 0, :, :4].numpy()) for h in hit)
    # the nearest of the pool beats a random step of it on average
    assert a[:, 0, 0, 4].mean() > b[:, 0, 0, 4].mean()
    with pytest.raises(ValueError, match="neighbours='far'"):
        RetrievalSampler(pol, ds, 1, neighbours="far")
    assert TrainConfig(retrieval_neighbours="random").retrieval_neighbours == "random"
    with pytest.raises(ValueError, match="TrainConfig.retrieval_neighbours='far'"):
        TrainConfig(retrieval_neighbours="far")


def test_retrieval_conditioned_training_learns_to_use_what_memory_returns():
    """A REGENT-style model trained with neighbours from other episodes: at test time, the chunk
    follows what the memory returns (no gradient step), and an empty memory still gives a chunk."""
    eps = make_episodes(4, PAIRS)
    # 120 steps: the chunk moves by 0.19 under mirrored memory (at 180: 0.18, at 300: 0.15), against the bound 0.05
    res, ds = train_policy(eps, {**TINY_MODEL, "retrieval_cond": 1},
                           TrainConfig(steps=120, batch_size=32, lr=3e-3, progress=False, retrieval_drop=0.1,
                                       retrieval_pools=(1, 2)))
    pol = res.policy
    assert pol.cfg.retrieval_cond == 1 and pol.denoiser.inp.in_features == 4 + 5
    mem = ActionMemory.from_episodes(pol, eps, key="obs")
    b = ds.batch(np.arange(0, len(ds), 7))
    plan = pol.plan(torch.from_numpy(b["obs"]), torch.from_numpy(b["tokens"]))
    idx, sim = mem.retrieve(mem.query_keys(pol, b["obs"], b["tokens"]), 1, b["tokens"])
    right = retrieved_tensor(mem.values, idx, sim)
    wrong = right.clone()
    wrong[..., :4] = -right[..., :4]  # the same similarities, mirrored actions
    x_r = pol.action_norm.normalize(pol.sample(plan, generator=torch.Generator().manual_seed(0), retrieved=right))
    x_w = pol.action_norm.normalize(pol.sample(plan, generator=torch.Generator().manual_seed(0), retrieved=wrong))
    assert (x_r - x_w).abs().mean() > 0.05  # behaviour changes with memory, no retraining
    with pytest.raises(ValueError, match="retrieved must be"):
        pol.sample(plan, retrieved=right[:, :, :3])


def test_interpolation_and_mechanism_and_closed_loop_wrapper():
    chunk, nearest = torch.zeros(2, 16, 4), torch.ones(2, 16, 4)
    out = interpolate_nearest(chunk, nearest, torch.tensor([1.0, -float("inf")]), sharpness=5.0)
    assert torch.allclose(out[0], nearest[0]) and torch.allclose(out[1], chunk[1])
    assert torch.allclose(interpolate_nearest(chunk, nearest, torch.tensor([0.2, 0.9]), 0.0), nearest)
    with pytest.raises(ValueError, match="sharpness=-1"):
        interpolate_nearest(chunk, nearest, torch.tensor([1.0, 1.0]), -1)
    pol, ds, eps = _policy()
    mem = ActionMemory.from_episodes(pol, eps, key="obs")
    b = ds.batch(np.arange(5))
    replay = Mechanism(task_filter=True, interp_sharpness=0.0, top_n=1).chunk(pol, mem, b["obs"], b["tokens"])
    idx, _ = mem.retrieve(mem.query_keys(pol, b["obs"], b["tokens"]), 1, b["tokens"])
    assert torch.allclose(replay, torch.from_numpy(mem.values[idx[:, 0]]))
    with pytest.raises(ValueError, match="retrieval_cond > 0"):
        Mechanism(conditioned=True).chunk(pol, mem, b["obs"], b["tokens"])
    fp = FewShotPolicy(pol, mem, Mechanism(prior_strength=0.5, task_filter=True), action_steps=4)
    fp.reset("t", eps[0].task_tokens)
    acts = [fp.act(o) for o in eps[0].obs[:9]]
    assert len(acts) == 9 and all(a.shape == (4,) and np.isfinite(a).all() for a in acts)
    fp.reset("t", eps[0].task_tokens)
    again = [fp.act(o) for o in eps[0].obs[:9]]
    assert all(np.allclose(a, c) for a, c in zip(acts, again))  # seeded per episode: same layout, same noise


def test_goal_key_uses_the_given_dims_and_l2_similarity():
    pol, ds, eps = _policy(2)
    dims = (0, 1, 2, 4)  # gripper xyz and "held" of the synthetic observation
    mem = ActionMemory.from_episodes(pol, eps, key="goal", dims=dims)
    assert mem.keys.shape == (len(mem), 4) and mem.dims == dims
    q = mem.keys[[3, 40]]
    idx, sim = mem.retrieve(q, 1)
    assert np.allclose(sim[:, 0], 1.0, atol=1e-5) and np.allclose(mem.keys[idx[:, 0]], q)  # itself, at distance 0
    with pytest.raises(ValueError, match="dims"):
        ActionMemory.from_episodes(pol, eps, key="goal")
    with pytest.raises(ValueError, match="dims"):
        ActionMemory.from_episodes(pol, eps, key="goal", dims=(0, 99))
    rs = RetrievalSampler(pol, ds, 2, drop=0.0, dims=dims)
    ok = rs.nn_idx >= 0
    assert ((rs.nn_sim[ok] > 0) & (rs.nn_sim[ok] <= 1)).all()
    res = Trainer(pol.train(), ds, TrainConfig(steps=3, batch_size=8, progress=False, retrieval_dims=dims)).train()
    assert res.policy.cfg.retrieval_cond == 2


def test_extend_appends_entries_and_keeps_their_episodes_apart():
    pol, _, eps = _policy()
    a = ActionMemory.from_episodes(pol, eps[:2], key="obs")
    b = ActionMemory.from_episodes(pol, eps[2:], key="obs")
    ab = a.extend(b)
    whole = ActionMemory.from_episodes(pol, eps, key="obs")
    assert len(ab) == len(a) + len(b) == len(whole)
    for f in ("keys", "values", "tokens", "episode"):
        assert np.array_equal(getattr(ab, f), getattr(whole, f)), f  # the same as building from all episodes at once
    q = ab.query_keys(pol, np.asarray(eps[2].obs, np.float32)[[3]][:, None].repeat(2, 1), eps[2].task_tokens[None])
    idx, _ = ab.retrieve(q, 1)
    assert idx[0, 0] >= len(a)  # a state of the appended episode finds the appended entries
    with pytest.raises(ValueError, match="does not match"):
        a.extend(ActionMemory.from_episodes(pol, eps, key="latent"))
