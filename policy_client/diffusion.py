"""DDPM noise schedule for training and DDIM (eta = 0) sampling; epsilon or sample prediction.

Self-contained (no diffusers).  ``alphas_cumprod[k]`` is ``abar_k`` for k in [0, K).  Training::

    x_k = sqrt(abar_k) * x_0 + sqrt(1 - abar_k) * eps,   loss = |eps - eps_theta(x_k, k)|^2
                                                         (or |x_0 - x0_theta(x_k, k)|^2, "sample")

DDIM with S steps walks the timesteps ``K-1 = k_0 > k_1 > ... > k_{S-1} >= 0`` evenly spaced::

    x0_hat  = (x_k - sqrt(1 - abar_k) * eps_hat) / sqrt(abar_k)       (clipped to [-1, 1])
    x_prev  = sqrt(abar_prev) * x0_hat + sqrt(1 - abar_prev) * eps_hat
"""

from __future__ import annotations

import math

import torch


def make_betas(n_steps: int, schedule: str = "squaredcos_cap_v2") -> torch.Tensor:
    if schedule == "linear":
        return torch.linspace(1e-4, 0.02, n_steps, dtype=torch.float64)
    if schedule == "squaredcos_cap_v2":

        def abar(t: float) -> float:
            return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = [min(1 - abar((i + 1) / n_steps) / abar(i / n_steps), 0.999) for i in range(n_steps)]
        return torch.tensor(betas, dtype=torch.float64)
    raise ValueError(f"unknown beta schedule {schedule!r}")


class NoiseSchedule(torch.nn.Module):
    """Holds abar_k (float32) and implements ``add_noise`` and the DDIM step.

    ``alphas_cumprod`` is a registered, non-persistent buffer: it follows the policy to its
    device (``policy.to("cuda")``) and stays out of the state dict (it is derived from the config).
    """

    alphas_cumprod: torch.Tensor  # (K,)

    def __init__(self, n_steps: int, schedule: str = "squaredcos_cap_v2", clip_sample: bool = True, prediction: str = "epsilon"):
        super().__init__()
        if prediction not in ("epsilon", "sample"):
            raise ValueError(f"prediction={prediction!r} must be 'epsilon' or 'sample'")
        self.n_steps = n_steps
        self.prediction = prediction
        betas = make_betas(n_steps, schedule)
        self.register_buffer("alphas_cumprod", torch.cumprod(1.0 - betas, 0).float(), persistent=False)  # (K,)
        self.clip_sample = clip_sample

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        ab = self.alphas_cumprod[k].view(-1, *([1] * (x0.ndim - 1)))  # (B, 1, 1)
        return ab.sqrt() * x0 + (1 - ab).sqrt() * noise

    def ddim_timesteps(self, n_sample_steps: int) -> list[int]:
        s = max(1, min(n_sample_steps, self.n_steps))
        ks = torch.linspace(self.n_steps - 1, 0, s).round().long().tolist()
        out: list[int] = []
        for k in ks:  # strictly decreasing, unique
            if not out or k < out[-1]:
                out.append(int(k))
        return out

    def target(self, x0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """What the denoiser is trained to output."""
        return noise if self.prediction == "epsilon" else x0

    def ddim_step(self, x: torch.Tensor, out: torch.Tensor, k: int, k_prev: int) -> torch.Tensor:
        """One DDIM step from x_k given the denoiser output (eps_hat or x0_hat)."""
        ab = self.alphas_cumprod[k]
        ab_prev = self.alphas_cumprod[k_prev] if k_prev >= 0 else ab.new_tensor(1.0)
        if self.prediction == "epsilon":
            eps = out
            x0 = (x - (1 - ab).sqrt() * eps) / ab.sqrt()
            if self.clip_sample:
                x0 = x0.clamp(-1.0, 1.0)
                eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt()
        else:
            x0 = out.clamp(-1.0, 1.0) if self.clip_sample else out
            eps = (x - ab.sqrt() * x0) / (1 - ab).sqrt()
        return ab_prev.sqrt() * x0 + (1 - ab_prev).sqrt() * eps
