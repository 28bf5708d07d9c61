"""EGTS MoE layer: shapes, routing after fusion, gradients, load balancing on a toy problem."""

import pytest

torch = pytest.importorskip("torch")

from skillmemo.policy_client.moe import (  # noqa: E402
    EGTSMoE,
    combine_weights,
    expert_load,
    load_balancing_loss,
    router_z_loss,
)

torch.set_num_threads(1)


def test_shapes_and_gradient_flow():
    torch.manual_seed(0)
    moe = EGTSMoE(dim=8, hidden=16, n_experts=5, top_k=2, router_in=12, horizon=6)
    h = torch.randn(3, 12)
    x = torch.randn(3, 6, 8, requires_grad=True)
    go = moe.gate(h)
    assert go.probs.shape == (3, 6, 5) and go.logits.shape == (3, 6, 5)
    assert torch.allclose(go.probs.sum(-1), torch.ones(3, 6))
    w = moe.weights_for(go)
    assert ((w > 0).sum(-1) == 2).all()
    assert torch.allclose(w.sum(-1), torch.ones(3, 6))
    y = moe(x, w)
    assert y.shape == (3, 6, 8)
    aux = moe.aux_losses(go)
    (y.pow(2).mean() + aux["lb"] + aux["z"]).backward()
    for name, p in moe.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name
    assert x.grad.abs().sum() > 0


def test_gate_does_not_depend_on_expert_input():
    torch.manual_seed(0)
    moe = EGTSMoE(dim=8, hidden=16, n_experts=4, top_k=2, router_in=12, horizon=6)
    h = torch.randn(2, 12)
    g1 = moe.gate(h).probs
    g2 = moe.gate(h).probs
    assert torch.equal(g1, g2)
    # position embedding makes steps differ
    assert not torch.allclose(g1[:, 0], g1[:, 5])


def test_topk_applied_after_fusion():
    probs = torch.tensor([[[0.5, 0.3, 0.1, 0.1]]])  # (1, 1, 4)
    fused = torch.tensor([[[0.1, 0.2, 0.3, 0.4]]])
    moe = EGTSMoE(dim=2, hidden=2, n_experts=4, top_k=2, router_in=2, horizon=1)
    from skillmemo.policy_client.moe import GateOutput

    go = GateOutput(logits=probs.log(), probs=probs)
    w = moe.weights_for(go, fused=fused)
    assert torch.allclose(w, torch.tensor([[[0.0, 0.0, 3 / 7, 4 / 7]]]))
    w0 = moe.weights_for(go)
    assert torch.allclose(w0, torch.tensor([[[0.625, 0.375, 0.0, 0.0]]]))
    with pytest.raises(ValueError, match="fused gate shape"):
        moe.weights_for(go, fused=torch.ones(1, 2, 4) / 4)


def test_single_expert_is_dense_ffn():
    moe = EGTSMoE(dim=4, hidden=8, n_experts=1, top_k=1, router_in=3, horizon=5)
    go = moe.gate(torch.randn(2, 3))
    assert torch.equal(go.probs, torch.ones(2, 5, 1))
    assert moe.aux_losses(go)["lb"].item() == 0.0
    assert sum(p.numel() for p in moe.parameters()) == 4 * 8 + 8 + 8 * 4 + 4


def test_loss_values():
    uniform = torch.full((10, 4), 0.25)
    # uniform probabilities: N * sum f_i * 1/N = 1 whatever f is
    # float32 means over 10 rows and 4 experts and a product: a few dozen roundings of eps / 2 at
    # most, in whatever order the kernel sums, so rel = 64 eps = 7.6e-06 (pytest's default, 1e-06,
    # is only ~8 eps)
    rel = 64 * torch.finfo(torch.float32).eps
    assert load_balancing_loss(uniform, 1).item() == pytest.approx(1.0, rel=rel)
    collapsed = torch.tensor([[0.97, 0.01, 0.01, 0.01]]).repeat(10, 1)
    assert load_balancing_loss(collapsed, 1).item() == pytest.approx(4 * 0.97, rel=rel)
    logits = torch.zeros(3, 4)
    assert router_z_loss(logits).item() == pytest.approx(torch.log(torch.tensor(4.0)).item() ** 2, rel=rel)
    assert torch.allclose(combine_weights(uniform, 4), uniform)


def _train_router(lb_weight, steps=150, seed=0):
    torch.manual_seed(seed)
    moe = EGTSMoE(dim=4, hidden=8, n_experts=4, top_k=1, router_in=6, horizon=4)
    with torch.no_grad():
        moe.router.out.bias.copy_(torch.tensor([2.0, 0.0, 0.0, 0.0]))  # start collapsed on expert 0
    opt = torch.optim.Adam(moe.parameters(), lr=0.02)
    g = torch.Generator().manual_seed(seed)
    h = torch.randn(256, 6, generator=g)
    x = torch.randn(256, 4, 4, generator=g)
    target = x.flip(-1)  # any expert can learn this
    load0 = expert_load(moe.weights_for(moe.gate(h))).max().item()
    for _ in range(steps):
        go = moe.gate(h)
        y = moe(x, moe.weights_for(go))
        loss = (y - target).pow(2).mean() + lb_weight * moe.aux_losses(go)["lb"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return load0, expert_load(moe.weights_for(moe.gate(h))).max().item()


def test_load_balancing_reduces_imbalance():
    start, without = _train_router(0.0)
    _, with_lb = _train_router(0.5)
    assert start > 0.9  # collapsed at the start
    assert with_lb < 0.5  # spread out with the loss
    assert with_lb < without - 0.2


def test_recorded_parts_sum_to_the_output():
    from skillmemo.policy_client.moe import Experts, combine_weights

    torch.manual_seed(0)
    ex = Experts(6, 5, 4)
    x = torch.randn(2, 3, 6)
    w = combine_weights(torch.rand(2, 3, 4).softmax(-1), 2)  # (B, L, N)
    ex.record_parts = True
    y = ex(x, w)
    assert ex.parts.shape == (2, 3, 4, 6)
    torch.testing.assert_close(ex.parts.sum(2), y, atol=1e-5, rtol=1e-5)
    assert (ex.parts[w == 0] == 0).all()  # an unselected expert contributes nothing
