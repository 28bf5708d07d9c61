"""EpisodeDataset: windows, padding, vocabularies, loading MCAP recordings."""

import pytest

torch = pytest.importorskip("torch")

from policy_synth import ACT_DIM, OBS_DIM, make_episodes  # noqa: E402

from skillmemo.policy_client.config import ModelConfig, TrainConfig  # noqa: E402
from skillmemo.policy_client.dataset import EpisodeDataset  # noqa: E402
from skillmemo.policy_client.trainer import build_policy  # noqa: E402

CFG = dict(obs_dim=OBS_DIM, action_dim=ACT_DIM, task_vocab=(2, 2), latent_dim=32, encoder_hidden=64,
           channels=32, expert_hidden=32, router_hidden=16, task_embed_dim=4, diffusion_steps=50, ddim_steps=8)


def test_dataset_windows_and_vocab_checks(episodes):
    ds = EpisodeDataset(episodes, obs_steps=2, horizon=16)
    assert len(ds) == sum(len(e) for e in episodes)
    b = ds.batch([0, len(episodes[0]) - 1])
    e0 = episodes[0]
    assert b["obs"].shape == (2, 2, OBS_DIM) and b["action"].shape == (2, 16, ACT_DIM)
    assert (b["obs"][0, 0] == e0.obs[0]).all() and (b["obs"][0, 1] == e0.obs[0]).all()  # start padding
    assert (b["action"][1] == e0.action[-1]).all()  # end padding
    assert (b["action"][0] == e0.action[:16]).all()
    assert ds.task_vocab() == (2, 2) and ds.n_tasks == 2
    with pytest.raises(ValueError, match="task_vocab"):
        build_policy(ModelConfig(**{**CFG, "task_vocab": (1, 2)}), ds)
    with pytest.raises(ValueError, match="TrainConfig.lr=0"):
        TrainConfig(lr=0)


def test_dataset_loads_mcap_recordings(tmp_path):
    from skillmemo.protocol.episodes import write_episodes

    eps = make_episodes(2)
    write_episodes(tmp_path / "demos.mcap", eps)
    ds = EpisodeDataset(tmp_path / "demos.mcap", obs_steps=2, horizon=16)
    ref = EpisodeDataset(eps, obs_steps=2, horizon=16)
    assert len(ds) == len(ref) and ds.task_names == ref.task_names
    b1, b2 = ds.batch([0, 7, 100]), ref.batch([0, 7, 100])
    for k in b1:
        assert (b1[k] == b2[k]).all(), k
    ds_dir = EpisodeDataset(tmp_path, obs_steps=2, horizon=16)
    assert len(ds_dir) == len(ref)


def test_no_window_overlaps_a_recovery_detour(episodes):
    """An episode whose meta names a detour [start, end) contributes no window whose H actions touch
    it: only windows that end before it or start at or after its end; the others are unchanged."""
    import copy

    import numpy as np

    eps = copy.deepcopy(episodes)
    T = len(eps[0])
    eps[0].meta["detour"] = [20, 24]
    ds = EpisodeDataset(eps, obs_steps=2, horizon=16)
    ref = EpisodeDataset(episodes, obs_steps=2, horizon=16)
    assert len(ds) == len(ref) - (24 - (20 - 15))  # starts 5 .. 23 are gone
    first = ds.act_idx[ds.ep_idx == 0]  # (n, H) action rows of episode 0
    starts = first[:, 0]
    assert sorted(starts) == [t for t in range(T) if t + 15 < 20 or t >= 24]
    assert not np.isin(first, np.arange(20, 24)).any()
    np.testing.assert_array_equal(ds.act_idx[ds.ep_idx == 1], ref.act_idx[ref.ep_idx == 1])
