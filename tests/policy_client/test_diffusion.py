"""DDPM schedule and DDIM sampling."""

import pytest

torch = pytest.importorskip("torch")

from skillmemo.policy_client.diffusion import NoiseSchedule, make_betas  # noqa: E402


def test_ddim_recovers_clean_sample_with_oracle():
    s = NoiseSchedule(50)
    x0 = torch.rand(2, 4, 3) * 2 - 1
    noise = torch.randn(2, 4, 3)
    ks = s.ddim_timesteps(8)
    assert ks[0] == 49 and ks[-1] == 0 and ks == sorted(ks, reverse=True)
    x = s.add_noise(x0, noise, torch.tensor([ks[0]] * 2))
    for i, k in enumerate(ks):  # the exact noise as "prediction" walks back to x0
        eps = (x - s.alphas_cumprod[k].sqrt() * x0) / (1 - s.alphas_cumprod[k]).sqrt()
        x = s.ddim_step(x, eps, k, ks[i + 1] if i + 1 < len(ks) else -1)
    assert torch.allclose(x, x0, atol=1e-4)


def test_schedules():
    b = make_betas(100)
    assert b.shape == (100,) and (b > 0).all() and (b <= 0.999).all()
    s = NoiseSchedule(100)
    ab = s.alphas_cumprod
    assert (ab[1:] < ab[:-1]).all() and ab[0] > 0.99 and ab[-1] < 1e-3
    assert NoiseSchedule(20, "linear").alphas_cumprod.shape == (20,)
    with pytest.raises(ValueError, match="unknown beta schedule"):
        make_betas(10, "cosine")


def test_sample_prediction_oracle_and_training():
    s = NoiseSchedule(50, prediction="sample")
    x0 = torch.rand(2, 4, 3) * 2 - 1
    ks = s.ddim_timesteps(6)
    x = torch.randn(2, 4, 3)
    for i, k in enumerate(ks):  # an oracle that outputs x0 lands exactly on it
        x = s.ddim_step(x, x0, k, ks[i + 1] if i + 1 < len(ks) else -1)
    assert torch.allclose(x, x0, atol=1e-5)
    assert torch.equal(s.target(x0, x), x0) and torch.equal(NoiseSchedule(5).target(x0, x), x)
    with pytest.raises(ValueError, match="prediction"):
        NoiseSchedule(5, prediction="v")
