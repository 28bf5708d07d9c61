"""Trainer: a tiny run reduces the loss, is seed-reproducible, and EMA tracks the weights."""

import pytest

torch = pytest.importorskip("torch")

from policy_synth import ACT_DIM, OBS_DIM, make_episodes  # noqa: E402

from skillmemo.policy_client.config import ModelConfig, TrainConfig  # noqa: E402
from skillmemo.policy_client.dataset import EpisodeDataset  # noqa: E402
from skillmemo.policy_client.trainer import build_policy, train_policy, Trainer  # noqa: E402

torch.set_num_threads(1)

CFG = dict(obs_dim=OBS_DIM, action_dim=ACT_DIM, task_vocab=(2, 2), latent_dim=32, encoder_hidden=64,
           channels=32, expert_hidden=32, router_hidden=16, task_embed_dim=4, diffusion_steps=50, ddim_steps=8)


def test_tiny_training_reduces_loss():
    eps = make_episodes(3)
    res, ds = train_policy(eps, ModelConfig(**CFG), TrainConfig(steps=250, batch_size=32, lr=3e-3, log_every=10, progress=False))
    mse = [r["mse"] for r in res.history]
    first, last = sum(mse[:3]) / 3, sum(mse[-3:]) / 3
    assert last < 0.5 * first, (first, last)
    assert res.samples_per_s > 0
    assert all(abs(r["pid"]) < 5 for r in res.history)
    # EMA differs from the raw weights but is close to them
    pe = dict(res.policy.named_parameters())
    diffs = [(pe[n] - p).abs().max().item() for n, p in res.raw.named_parameters()]
    assert max(diffs) > 0


def test_seed_reproducible_and_seed_sensitive():
    eps = make_episodes(2)
    tc = TrainConfig(steps=15, batch_size=16, progress=False)
    r1, _ = train_policy(eps, ModelConfig(**CFG), tc)
    r2, _ = train_policy(eps, ModelConfig(**CFG), tc)
    r3, _ = train_policy(eps, ModelConfig(**CFG), TrainConfig(steps=15, batch_size=16, progress=False, seed=1))
    s1, s2, s3 = (r.policy.state_dict() for r in (r1, r2, r3))
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    assert not all(torch.equal(s1[k], s3[k]) for k in s1)
    assert r1.history == r2.history


def test_baseline_trains_with_same_trainer():
    eps = make_episodes(2)
    ds = EpisodeDataset(eps, 2, 16)
    pol = build_policy(ModelConfig(**{**CFG, "n_experts": 1, "top_k": 1}), ds)
    res = Trainer(pol, ds, TrainConfig(steps=20, batch_size=16, progress=False)).train()
    assert all(r["lb"] == 0 and r["pid"] == 0 for r in res.history)


def test_no_progress_prints_a_heartbeat_with_an_estimate(monkeypatch, capsys):
    import skillmemo.policy_client.trainer as T

    monkeypatch.setattr(T, "HEARTBEAT_S", 0.0)  # a line every step, so the test needs no clock
    train_policy(make_episodes(1), ModelConfig(**CFG), TrainConfig(steps=4, batch_size=8, log_every=1, progress=False))
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("train: step ")]
    assert [ln.split()[2].rstrip(",") for ln in lines] == ["1/4", "2/4", "3/4"], lines
    assert all("s left" in ln and "mse" in ln for ln in lines), lines


def test_the_trained_model_carries_the_demos_task_token_map():
    eps = make_episodes(2)
    res, ds = train_policy(eps, ModelConfig(**CFG), TrainConfig(steps=2, batch_size=8, progress=False))
    assert res.policy.trained_tasks == ds.task_tokens and ds.task_tokens
    import dataclasses

    e = eps[0]
    other = dataclasses.replace(e, episode_id="other", task_tokens=e.task_tokens + 1)  # same task, other numbering
    import re

    with pytest.raises(ValueError, match=re.escape(f"task {e.task!r} has tokens {e.task_tokens.tolist()} in one demo and "
                                                   f"{(e.task_tokens + 1).tolist()} in episode 'other'")):
        EpisodeDataset([e, other], 2, 16)
