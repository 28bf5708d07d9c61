"""What a user with their own environment hit: model dims from the data, N=1 without top_k, thread count restored."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from policy_synth import ACT_DIM, OBS_DIM, TINY_MODEL, make_episodes  # noqa: E402

from skillmemo.policy_client.config import ModelConfig, TrainConfig  # noqa: E402
from skillmemo.policy_client.dataset import EpisodeDataset  # noqa: E402
from skillmemo.policy_client.model import EGTSPolicy  # noqa: E402
from skillmemo.policy_client.trainer import Trainer, model_config_for, train_policy  # noqa: E402
from skillmemo.protocol.episodes import Episode  # noqa: E402

torch.set_num_threads(1)

SMALL = {k: v for k, v in TINY_MODEL.items() if k not in ("obs_dim", "action_dim", "task_vocab")}
QUICK = TrainConfig(steps=3, batch_size=8, progress=False)


def test_unset_dims_and_vocab_come_from_the_data():
    eps = make_episodes(1)
    res, ds = train_policy(eps, SMALL, QUICK)  # a mapping: the fields the user set
    cfg = res.policy.cfg
    assert (cfg.obs_dim, cfg.action_dim, cfg.task_vocab) == (OBS_DIM, ACT_DIM, (2, 2))
    assert cfg.latent_dim == SMALL["latent_dim"]
    # a ModelConfig still at the tabletop defaults (70, 5, (5, 4)) that the data does not fit: from the data
    cfg = model_config_for(ds, ModelConfig(**SMALL))
    assert (cfg.obs_dim, cfg.action_dim, cfg.task_vocab) == (OBS_DIM, ACT_DIM, (5, 4))  # (2, 2) tokens fit (5, 4): kept
    # a larger vocabulary than the data needs is kept (room for unseen combinations)
    assert model_config_for(ds, {**SMALL, "task_vocab": (3, 6)}).task_vocab == (3, 6)


def test_set_values_the_data_contradicts_are_clear_errors():
    ds = EpisodeDataset(make_episodes(1), 2, 16)
    with pytest.raises(ValueError, match=r"ModelConfig.obs_dim=9 contradicts the demonstrations \(obs_dim 17\)"):
        model_config_for(ds, {"obs_dim": 9})
    with pytest.raises(ValueError, match=r"ModelConfig.action_dim=3 contradicts"):
        model_config_for(ds, ModelConfig(**{**TINY_MODEL, "action_dim": 3}))
    with pytest.raises(ValueError, match=r"ModelConfig.task_vocab=\(1, 2\) contradicts the demonstrations \(task_vocab \(2, 2\)\)"):
        model_config_for(ds, {"task_vocab": (1, 2)})
    with pytest.raises(ValueError, match=r"ModelConfig.task_vocab=\(4,\) contradicts"):
        model_config_for(ds, {"task_vocab": [4]})  # one slot, the data has two
    with pytest.raises(ValueError, match=r"ModelConfig.latent_dim=0"):
        model_config_for(ds, {"latent_dim": 0})
    with pytest.raises(TypeError, match="model_cfg must be"):
        model_config_for(ds, 3)


def test_other_shapes_train_without_naming_them():
    rng = np.random.default_rng(0)
    eps = [Episode(obs=rng.normal(size=(12, 6)), action=rng.normal(size=(12, 2)).clip(-1, 1), task=f"t{k}",
                   task_tokens=[k], success=True, timestamps=np.arange(12) * 0.1) for k in (0, 2)]
    res, _ = train_policy(eps, {**SMALL, "horizon": 8, "action_steps": 4}, QUICK)
    assert (res.policy.cfg.obs_dim, res.policy.cfg.action_dim, res.policy.cfg.task_vocab) == (6, 2, (3,))
    res, _ = train_policy(eps, ModelConfig(**SMALL, horizon=8, action_steps=4), QUICK)  # defaults 70/5/(5,4) do not fit
    assert (res.policy.cfg.obs_dim, res.policy.cfg.action_dim, res.policy.cfg.task_vocab) == (6, 2, (3,))


def test_one_expert_implies_top_1_and_the_default_is_top_2():
    assert ModelConfig(n_experts=1).top_k == 1
    assert ModelConfig().top_k == 2 and ModelConfig(n_experts=3, top_k=3).top_k == 3
    assert ModelConfig.from_dict(ModelConfig(n_experts=1).to_dict()).top_k == 1  # stored resolved
    with pytest.raises(ValueError, match=r"ModelConfig.top_k=2 must be <= n_experts=1"):
        ModelConfig(n_experts=1, top_k=2)
    with pytest.raises(ValueError, match=r"ModelConfig.top_k=-1"):
        ModelConfig(top_k=-1)
    res, _ = train_policy(make_episodes(1), {**SMALL, "n_experts": 1}, QUICK)  # the plain DP baseline
    assert res.policy.cfg.top_k == 1 and res.policy.cfg.n_experts == 1


def test_num_threads_is_restored_after_training():
    before = torch.get_num_threads()
    target = 2 if before != 2 else 1
    train_policy(make_episodes(1), SMALL, TrainConfig(steps=2, batch_size=4, progress=False, num_threads=target))
    assert torch.get_num_threads() == before
    # restored when training fails too: a policy whose inputs do not match the data fails in its first step
    wrong = EGTSPolicy(ModelConfig(**{**TINY_MODEL, "obs_dim": 5}))
    with pytest.raises(RuntimeError):
        Trainer(wrong, EpisodeDataset(make_episodes(1), 2, 16), TrainConfig(steps=2, progress=False, num_threads=target)).train()
    assert torch.get_num_threads() == before


def test_cli_train_uses_the_same_inference(tmp_path, capsys):
    from skillmemo.policy_client.cli import main
    from skillmemo.protocol.episodes import write_episodes

    write_episodes(tmp_path / "d.mcap", make_episodes(1))
    args = ["train", "--demos", str(tmp_path / "d.mcap"), "--out", str(tmp_path / "p.pt"), "--steps", "2", "--batch-size", "4",
            "--no-progress", "--latent-dim", "8", "--channels", "8", "--expert-hidden", "8", "--router-hidden", "8",
            "--encoder-hidden", "8", "--diffusion-steps", "10", "--ddim-steps", "2"]
    assert main([*args, "--obs-dim", "9"]) == 2
    assert "ModelConfig.obs_dim=9 contradicts the demonstrations (obs_dim 17)" in capsys.readouterr().err
    assert main([*args, "--n-experts", "1", "--task-vocab", "4,4"]) == 0
    capsys.readouterr()
    assert main(["info", "--ckpt", str(tmp_path / "p.pt")]) == 0
    import json

    mc = json.loads(capsys.readouterr().out)["model_config"]
    assert (mc["obs_dim"], mc["task_vocab"], mc["n_experts"], mc["top_k"]) == (17, [4, 4], 1, 1)
