"""Backbone: shapes, gradient flow, gate independence from diffusion noise, baseline mode."""

import pytest

torch = pytest.importorskip("torch")

from policy_synth import ACT_DIM, OBS_DIM  # noqa: E402

from skillmemo.policy_client.config import ModelConfig  # noqa: E402
from skillmemo.policy_client.model import EGTSPolicy, Normalizer  # noqa: E402

torch.set_num_threads(1)


def tiny(**kw):
    base = dict(obs_dim=OBS_DIM, action_dim=ACT_DIM, task_vocab=(2, 2), latent_dim=32, encoder_hidden=32,
                channels=16, expert_hidden=16, router_hidden=16, task_embed_dim=4, diffusion_steps=20, ddim_steps=5)
    base.update(kw)
    return ModelConfig(**base)


def _inputs(b=3, cfg=None):
    cfg = cfg or tiny()
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(b, cfg.obs_steps, cfg.obs_dim, generator=g)
    act = torch.randn(b, cfg.horizon, cfg.action_dim, generator=g)
    tok = torch.randint(0, 2, (b, 2), generator=g)
    return obs, act, tok


def test_shapes_and_gradients():
    torch.manual_seed(0)
    cfg = tiny()
    pol = EGTSPolicy(cfg)
    obs, act, tok = _inputs(cfg=cfg)
    plan = pol.plan(obs, tok)
    assert plan.h.shape == (3, 32)
    assert plan.gate.probs.shape == (3, cfg.horizon, 5)
    loss, plan = pol.loss(obs, act, tok, generator=torch.Generator().manual_seed(1))
    aux = pol.moe.aux_losses(plan.gate)
    (loss + 0.01 * aux["lb"] + 0.001 * aux["z"]).backward()
    no_grad = [n for n, p in pol.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert no_grad == []
    pol.eval()
    out = pol.sample(pol.plan(obs, tok), generator=torch.Generator().manual_seed(2))
    assert out.shape == (3, cfg.horizon, cfg.action_dim)
    assert torch.isfinite(out).all()


def test_gate_is_independent_of_noise_and_computed_once():
    torch.manual_seed(0)
    pol = EGTSPolicy(tiny()).eval()
    obs, _, tok = _inputs()
    p1, p2 = pol.plan(obs, tok), pol.plan(obs, tok)
    assert torch.equal(p1.gate.probs, p2.gate.probs)
    # different sampling noise, same gate; fused weights change the actions
    a1 = pol.sample(p1, generator=torch.Generator().manual_seed(5))
    a2 = pol.sample(p1, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a1, a2)
    w = torch.zeros_like(p1.gate.probs)
    w[..., 4] = 1.0
    a3 = pol.sample(p1, weights=w, generator=torch.Generator().manual_seed(5))
    assert not torch.allclose(a1, a3)


def test_baseline_single_expert():
    torch.manual_seed(0)
    cfg = tiny(n_experts=1, top_k=1)
    pol = EGTSPolicy(cfg)
    obs, act, tok = _inputs(cfg=cfg)
    plan = pol.plan(obs, tok)
    assert torch.equal(plan.gate.probs, torch.ones(3, cfg.horizon, 1))
    assert pol.moe.router is None
    loss, _ = pol.loss(obs, act, tok)
    loss.backward()
    assert torch.isfinite(loss)


def test_unseen_token_combination_and_bad_tokens():
    pol = EGTSPolicy(tiny()).eval()
    obs, _, _ = _inputs(b=1)
    h = pol.encode(obs, torch.tensor([[0, 1]]))  # a combination never trained is still representable
    assert h.shape == (1, 32)
    with pytest.raises(ValueError, match="slot 1 out of range"):
        pol.encode(obs, torch.tensor([[0, 2]]))


def test_normalizer_round_trip_and_constant_dims():
    x = torch.tensor([[0.0, 5.0, 1.0], [2.0, 5.0, 3.0], [1.0, 5.0, 2.0]])
    n = Normalizer(3).fit(x.numpy())
    y = n.normalize(x)
    assert torch.allclose(y[:, 0], torch.tensor([-1.0, 1.0, 0.0]))
    assert torch.allclose(y[:, 1], torch.zeros(3))
    assert torch.allclose(n.unnormalize(y), x, atol=1e-6)


def test_task_path_router_makes_the_gate_the_only_lever():
    torch.manual_seed(0)
    cfg = tiny(task_path="router")
    pol = EGTSPolicy(cfg).eval()
    with torch.no_grad():  # a router that depends on the tokens visibly
        for p in pol.moe.router.parameters():
            p.mul_(8.0)
    obs, _, tok = _inputs(4, cfg)
    other = 1 - tok  # every slot changed
    pa, pb = pol.plan(obs, tok), pol.plan(obs, other)
    assert not torch.allclose(pa.h, pb.h)  # the key and the router input carry the task
    assert torch.equal(pa.cond, pb.cond)  # the FiLM condition does not
    w = pol.moe.weights_for(pa.gate)  # (B, H, N) held fixed
    a = pol.sample(pa, w, generator=torch.Generator().manual_seed(3))
    b = pol.sample(pb, w, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)  # with a fixed gate, the tokens change nothing
    assert not torch.allclose(pa.gate.probs, pb.gate.probs)
    c = pol.sample(pb, pol.moe.weights_for(pb.gate), generator=torch.Generator().manual_seed(3))
    assert not torch.allclose(a, c)  # through the gate they do
    # the default path: the tokens reach the action even with the gate held fixed
    torch.manual_seed(0)
    dflt = EGTSPolicy(tiny()).eval()
    qa, qb = dflt.plan(obs, tok), dflt.plan(obs, other)
    wd = dflt.moe.weights_for(qa.gate)
    assert not torch.allclose(dflt.sample(qa, wd, generator=torch.Generator().manual_seed(3)),
                              dflt.sample(qb, wd, generator=torch.Generator().manual_seed(3)))
    with pytest.raises(ValueError, match="task_path='router' needs task_in_encoder=True"):
        tiny(task_path="router", task_in_encoder=False)
    with pytest.raises(ValueError, match="task_path"):
        tiny(task_path="film")


def test_task_path_router_trains_saves_and_runs(tmp_path):
    from policy_synth import make_episodes

    from skillmemo.policy_client.checkpoint import load_checkpoint, save_checkpoint
    from skillmemo.policy_client.config import TrainConfig
    from skillmemo.policy_client.runtime import SkillMemoPolicy
    from skillmemo.policy_client.trainer import train_policy

    eps = make_episodes(2)
    res, ds = train_policy(eps, {**tiny(task_path="router").to_dict(), "horizon": 8, "action_steps": 4},
                           TrainConfig(steps=5, batch_size=8, progress=False))
    pol = res.policy
    # the task-free encoder got the data's normaliser too
    assert torch.equal(pol.cond_encoder.obs_norm.scale, pol.encoder.obs_norm.scale)
    save_checkpoint(tmp_path / "r.pt", pol, task_names=ds.task_names)
    back, meta = load_checkpoint(tmp_path / "r.pt")
    assert meta.model_config.task_path == "router" and back.cond_encoder is not None
    rt = SkillMemoPolicy(back)  # memory off: the runtime plans with the same condition
    rt.reset(eps[0].task, eps[0].task_tokens)
    assert rt.act(eps[0].obs[0]).shape == (ACT_DIM,)


def test_fine_dims_resolve_small_offsets_and_round_trip_through_a_checkpoint(tmp_path):
    from policy_synth import make_episodes

    from skillmemo.policy_client.checkpoint import load_checkpoint, save_checkpoint
    from skillmemo.policy_client.config import TrainConfig
    from skillmemo.policy_client.trainer import train_policy

    with pytest.raises(ValueError, match="fine_dims"):
        tiny(fine_dims=(0, OBS_DIM))
    with pytest.raises(ValueError, match="fine_dims"):
        tiny(fine_dims=(1, 1))
    cfg = tiny(fine_dims=(0, 1), fine_scale=0.01)
    pol = EGTSPolicy(cfg).eval()
    assert pol.encoder.mlp[0].in_features == cfg.obs_steps * (OBS_DIM + 2) + 2 * cfg.task_embed_dim
    # the copy is tanh(raw / scale): 5 mm on a fine dimension is tanh(0.5) = 0.46 of it, whatever
    # the min-max range of that dimension
    obs = torch.zeros(1, cfg.obs_steps, OBS_DIM)
    near = obs.clone()
    near[..., 0] = 0.005
    x0 = torch.tanh(obs.index_select(-1, pol.encoder.fine_idx) / 0.01)
    x1 = torch.tanh(near.index_select(-1, pol.encoder.fine_idx) / 0.01)
    assert (x1 - x0)[..., 0].flatten().tolist() == pytest.approx([0.4621] * cfg.obs_steps, abs=1e-4)
    tok = torch.zeros(1, 2, dtype=torch.long)
    assert not torch.allclose(pol.encode(obs, tok), pol.encode(near, tok))

    eps = make_episodes(2)
    res, ds = train_policy(eps, {**cfg.to_dict(), "horizon": 8, "action_steps": 4}, TrainConfig(steps=3, batch_size=8, progress=False))
    save_checkpoint(tmp_path / "f.pt", res.policy, task_names=ds.task_names)
    back, meta = load_checkpoint(tmp_path / "f.pt")
    assert meta.model_config.fine_dims == (0, 1) and meta.model_config.fine_scale == 0.01
    o = torch.as_tensor(eps[0].obs[:cfg.obs_steps])[None]  # (1, To, D)
    t = torch.as_tensor(eps[0].task_tokens)[None]
    assert torch.equal(back.encode(o, t), res.policy.encode(o, t))
