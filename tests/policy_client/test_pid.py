"""The synergy estimator ranks toy distributions correctly and is differentiable."""

import pytest

torch = pytest.importorskip("torch")

from skillmemo.policy_client.pid import pair_information, pid_synergy_loss  # noqa: E402

torch.set_num_threads(1)


def _bits(m=20000, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 2, (m,), generator=g), torch.randint(0, 2, (m,), generator=g)


def _gates(a, b):
    # (M, 2) deterministic activations of experts A and B
    return torch.stack([a, b], dim=1).float()


def test_xor_pair_is_one_bit_synergy():
    a, b = _bits()
    info = pair_information(_gates(a, b), a ^ b, n_tasks=2)
    assert info["synergy"].item() == pytest.approx(1.0, abs=0.01)
    assert info["a"].item() == pytest.approx(0.0, abs=0.01)
    assert pid_synergy_loss(_gates(a, b), a ^ b, 2).item() == pytest.approx(-1.0, abs=0.01)


def test_redundant_pair_is_minus_one_bit():
    a, _ = _bits()
    info = pair_information(_gates(a, a), a, n_tasks=2)
    assert info["joint"].item() == pytest.approx(1.0, abs=0.01)
    assert info["synergy"].item() == pytest.approx(-1.0, abs=0.01)
    assert pid_synergy_loss(_gates(a, a), a, 2).item() == pytest.approx(1.0, abs=0.01)


def test_independent_noise_is_zero():
    a, b = _bits()
    gt, _ = _bits(seed=1)
    info = pair_information(_gates(a, b), gt, n_tasks=2)
    assert abs(info["synergy"].item()) < 0.01
    # soft, random gates over 5 experts and 4 tasks: also ~0
    g = torch.Generator().manual_seed(3)
    soft = torch.rand(20000, 5, generator=g).softmax(-1)
    tasks = torch.randint(0, 4, (20000,), generator=g)
    assert abs(pid_synergy_loss(soft, tasks, 4).item()) < 0.01


def test_ranking_and_gradient_increase_synergy():
    a, b = _bits(4000)
    xor = pair_information(_gates(a, b), a ^ b, 2)["synergy"]
    red = pair_information(_gates(a, a), a, 2)["synergy"]
    gt, _ = _bits(4000, seed=2)
    ind = pair_information(_gates(a, b), gt, 2)["synergy"]
    assert xor.item() > ind.item() > red.item()

    # gradient descent on L_PID moves free gate logits towards a synergistic code
    torch.manual_seed(0)
    tasks = torch.randint(0, 2, (512,))
    logits = torch.zeros(512, 2, requires_grad=True)
    noise = torch.randn(512, 2) * 0.1
    opt = torch.optim.Adam([logits], lr=0.1)
    start = pid_synergy_loss(torch.sigmoid(logits + noise), tasks, 2).item()
    for _ in range(200):
        loss = pid_synergy_loss(torch.sigmoid(logits + noise), tasks, 2)
        opt.zero_grad()
        loss.backward()
        assert torch.isfinite(logits.grad).all()
        opt.step()
    assert loss.item() < start - 0.3


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="task_ids"):
        pair_information(torch.rand(10, 3), torch.zeros(9, dtype=torch.long), 2)


def _fit_heads(feats, y, steps=300):
    from skillmemo.policy_client.pid import SynergyHeads

    torch.manual_seed(0)
    heads = SynergyHeads(2, feats.shape[-1], int(y.max()) + 1)
    opt = torch.optim.Adam(heads.parameters(), lr=0.05)
    for _ in range(steps):
        out = heads(feats, y)
        opt.zero_grad()
        out["heads"].backward()
        opt.step()
    return heads, heads(feats, y)


def test_heads_estimator_signs_xor_and_redundant():
    g = torch.Generator().manual_seed(0)
    a = torch.randint(0, 2, (2000,), generator=g)
    b = torch.randint(0, 2, (2000,), generator=g)
    sym = lambda v: (2.0 * v - 1.0)[:, None]  # noqa: E731
    # features (B, N=2, C=2): expert A shows a, expert B shows b; the pair head is linear on [f_A, f_B]
    feats = torch.stack([torch.cat([sym(a), sym(a) * 0], -1), torch.cat([sym(b), sym(b) * 0], -1)], 1)
    # G = (a, b) jointly (4 classes): each expert alone 1 bit, together 2 bits, synergy 0
    _, joint = _fit_heads(feats, 2 * a + b)
    assert joint["synergy"][0] == pytest.approx(0.0, abs=0.1)
    # redundant: both experts show the same bit, G = a: I(A)=I(B)=I(AB)=1 -> -1 bit
    red = torch.stack([torch.cat([sym(a), sym(a) * 0], -1)] * 2, 1)
    _, r = _fit_heads(red, a)
    assert r["synergy"][0] == pytest.approx(-1.0, abs=0.1)
    # uninformative experts: 0, and the policy's loss still has a gradient in the features
    noise = torch.randn(2000, 2, 2, generator=g).requires_grad_()
    heads, u = _fit_heads(noise.detach(), a, steps=50)
    assert u["synergy"][0] == pytest.approx(0.0, abs=0.05)
    heads(noise, a)["loss"].backward()
    assert noise.grad.abs().max() > 0
    # the heads' CE never reaches the features (the policy): only the L_PID term does
    noise.grad = None
    heads(noise, a)["heads"].backward()
    assert noise.grad is None


def test_trainer_with_heads_estimator_runs_and_records_parts():
    from policy_synth import TINY_MODEL, make_episodes

    from skillmemo.policy_client.config import TrainConfig
    from skillmemo.policy_client.trainer import train_policy

    eps = make_episodes(2, pairs=((0, 0), (0, 1), (1, 0), (1, 1)))
    res, _ = train_policy(eps, {**TINY_MODEL, "horizon": 8, "action_steps": 4},
                          TrainConfig(steps=30, batch_size=16, progress=False, pid_estimator="heads", pid_weight=0.1, log_every=10))
    assert all(abs(h["pid"]) < 10 for h in res.history) and any(h["pid"] != 0 for h in res.history)
    assert res.raw.moe.experts.record_parts is False and res.raw.moe.experts.parts is None  # cleared after training
