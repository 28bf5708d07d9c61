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
