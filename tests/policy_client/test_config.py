"""Config dataclasses: validation errors name the field and the value (no torch needed)."""

import pytest

from skillmemo.policy_client.config import FusionConfig, MemoryBuildConfig, ModelConfig, TrainConfig, describe

TINY = dict(obs_dim=4, action_dim=2, task_vocab=(2, 2))


def tiny(**kw):
    return ModelConfig(**{**TINY, **kw})


def test_config_validation_names_field():
    with pytest.raises(ValueError, match=r"ModelConfig.top_k=9"):
        tiny(top_k=9)
    with pytest.raises(ValueError, match=r"ModelConfig.horizon=0"):
        tiny(horizon=0)
    with pytest.raises(ValueError, match=r"ModelConfig.beta_schedule='cosine'"):
        tiny(beta_schedule="cosine")


def test_fusion_config_validation():
    assert FusionConfig(delta=None).delta is None
    assert FusionConfig(delta=0.7, lam=1).lam == 1
    with pytest.raises(ValueError, match=r"FusionConfig.lam=1.5 must be <= 1"):
        FusionConfig(lam=1.5)
    with pytest.raises(ValueError, match=r"FusionConfig.delta='high' must be a finite number"):
        FusionConfig(delta="high")
    with pytest.raises(ValueError, match=r"FusionConfig.top_n=0 must be >= 1"):
        FusionConfig(top_n=0)
    with pytest.raises(ValueError, match=r"FusionConfig.align='nearest'"):
        FusionConfig(align="nearest")
    with pytest.raises(ValueError, match=r"MemoryBuildConfig.bank='bad name'"):
        MemoryBuildConfig(bank="bad name")
    with pytest.raises(ValueError, match=r"FusionConfig.use_memory=1 must be a bool"):
        FusionConfig(use_memory=1)
    assert "lam = 0.5" in describe(FusionConfig)


def test_round_trip_dicts():
    mc = tiny(n_experts=3)
    assert ModelConfig.from_dict(mc.to_dict()) == mc
    d = mc.to_dict()
    d["task_vocab"] = list(d["task_vocab"])  # as read back from JSON
    assert ModelConfig.from_dict(d) == mc
    with pytest.raises(ValueError, match="unknown fields"):
        TrainConfig.from_dict({"stepz": 3})
