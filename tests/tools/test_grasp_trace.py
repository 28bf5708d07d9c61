"""tools/grasp_trace.py: the closes it finds, and a real run of a checkpoint in pybullet."""

import importlib.util
from pathlib import Path

import pytest

spec = importlib.util.spec_from_file_location("grasp_trace", Path(__file__).resolve().parents[2] / "tools" / "grasp_trace.py")
G = importlib.util.module_from_spec(spec)
spec.loader.exec_module(G)


def test_a_close_is_a_closed_command_after_an_open_one():
    grips = [-1, -1, 1, 1, -1, 0.5, 1, -1]
    steps = [{"grip": g, "dxy": 0.01 * i, "dz": 0.0, "phase": 1} for i, g in enumerate(grips)]
    got = G.closes(steps)
    assert [c["step"] for c in got] == [2, 5]
    assert [c["dxy_cm"] for c in got] == [2.0, 5.0]
    assert G.closes([{"grip": 1, "dxy": 0, "dz": 0, "phase": 0}])[0]["step"] == 0  # closed from the start


def test_a_checkpoint_run_accounts_for_every_episode(tmp_path):
    pytest.importorskip("pybullet")
    pytest.importorskip("torch")
    from skillmemo.policy_client.checkpoint import save_checkpoint
    from skillmemo.policy_client.config import ModelConfig
    from skillmemo.policy_client.model import EGTSPolicy

    model = dict(obs_dim=70, action_dim=5, task_vocab=(5, 4), latent_dim=24, encoder_hidden=32, channels=16, expert_hidden=16,
                 router_hidden=16, task_embed_dim=4, diffusion_steps=20, ddim_steps=4, horizon=8, action_steps=4)
    ckpt = tmp_path / "untrained.pt"
    save_checkpoint(ckpt, EGTSPolicy(ModelConfig(**model)).eval())
    res = G.trace(str(ckpt), "strawberry->bowl", 2, "val", None)
    assert res["episodes"] == 2 and [r["seed"] for r in res["rows"]] == [1_000_000, 1_000_001]
    assert res["won_first_close"] + res["won_after_a_miss"] + res["lost"] == 2
    for r in res["rows"]:
        assert all(0 <= c["step"] < r["steps"] and c["dxy_cm"] >= 0 and 0 <= c["expert_phase"] < 8 for c in r["closes"])
