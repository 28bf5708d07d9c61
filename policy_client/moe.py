"""The EGTS Mixture-of-Experts layer: gating network, top-k routing, load balancing, z-loss.

Shapes (B batch, L chunk steps = the action horizon H, N experts, C channels)::

    router input   h      (B, d)       observation latent of the chunk (the memory key space)
    gate logits           (B, L, N)
    gate g = softmax      (B, L, N)    "probs": the full, pre-fusion gate, exposed for memory
    fused gate g'         (B, L, N)    optional: memory-fused probabilities (see fusion.py)
    combine weights w     (B, L, N)    top-k of (g' if given else g), renormalised to sum 1
    expert input x        (B, L, C)
    output y              (B, L, C)    y[b, j] = sum_i w[b, j, i] * E_i(x[b, j])

Router input choice
-------------------
The gate of chunk step j is ``g_j = softmax(W2 · SiLU(W1·h + P[j]))``: a function of the
observation latent ``h`` (the encoder output, the same vector used as the memory key) and a
learned embedding ``P[j]`` of the step's position in the chunk.  It does **not** see the noisy
action or the diffusion timestep.  Reasons:

* the memory stores one L x N gating sequence per skill segment and fuses it into "the gate of
  this chunk"; that is only well defined if the chunk has one gate, not one per denoising step
  that changes with the sampled noise;
* the gate is then computed once per chunk (one small MLP), reused by all DDIM steps, so
  fusion costs nothing per denoising step and sampling stays deterministic given the noise;
* gates of the demonstrations (memory values) are reproducible: the same observation always
  yields the same gate, independent of diffusion randomness;
* the experts still see the noisy action features ``x``: routing is state-conditioned, the
  computation inside an expert is not.

Top-k routing with renormalisation is applied AFTER fusion (``combine_weights``), so memory can
change which experts are selected, not only their mixture.  The load-balancing loss is computed
on the pre-fusion probabilities (training never fuses).  With ``n_experts == 1`` the layer is a
plain dense FFN (gate identically 1): the Diffusion Policy baseline with everything else equal.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class GateOutput:
    logits: torch.Tensor  # (B, L, N) router logits
    probs: torch.Tensor  # (B, L, N) softmax gate g, pre-fusion


def combine_weights(probs: torch.Tensor, top_k: int) -> torch.Tensor:
    """Top-k of the (possibly fused) gate, renormalised over the kept experts.

    probs (..., N) -> weights (..., N) with exactly ``top_k`` non-zeros summing to 1.  Ties are
    broken by the lower expert index (``torch.topk`` on CPU).  Gradients flow through the kept
    probabilities (Mixtral style).
    """
    n = probs.shape[-1]
    if top_k >= n:
        return probs / probs.sum(-1, keepdim=True).clamp_min(1e-12)
    top_val, top_idx = probs.topk(top_k, dim=-1)  # (..., k)
    w = torch.zeros_like(probs).scatter(-1, top_idx, top_val)  # (..., N)
    return w / w.sum(-1, keepdim=True).clamp_min(1e-12)


def load_balancing_loss(probs: torch.Tensor, top_k: int) -> torch.Tensor:
    """Switch/Mixtral load-balancing loss ``N * sum_i f_i * P_i`` on pre-fusion probabilities.

    probs (..., N).  ``f_i``: fraction of the top-k routing slots given to expert i (no
    gradient); ``P_i``: mean router probability of expert i.  Equals 1 for perfectly uniform
    routing and grows towards N as routing collapses onto one expert.
    """
    n = probs.shape[-1]
    p = probs.reshape(-1, n)  # (T, N)
    k = min(top_k, n)
    idx = p.topk(k, dim=-1).indices  # (T, k)
    counts = torch.zeros_like(p).scatter(-1, idx, 1.0).sum(0)  # (N,)
    f = (counts / (p.shape[0] * k)).detach()  # (N,)
    P = p.mean(0)  # (N,)
    return n * (f * P).sum()


def router_z_loss(logits: torch.Tensor) -> torch.Tensor:
    """ST-MoE router z-loss: mean of logsumexp(logits)^2; keeps logits small and routing stable."""
    return torch.logsumexp(logits, dim=-1).pow(2).mean()


def expert_load(weights: torch.Tensor) -> torch.Tensor:
    """Fraction of routing slots per expert, (N,), from combine weights (..., N) (for monitoring)."""
    n = weights.shape[-1]
    sel = (weights.reshape(-1, n) > 0).float()  # (T, N)
    return sel.sum(0) / sel.sum().clamp_min(1.0)


class Router(nn.Module):
    """Gating network: h (B, d) and the chunk position j -> gate logits (B, L, N)."""

    def __init__(self, in_dim: int, n_experts: int, horizon: int, hidden: int = 128):
        super().__init__()
        self.n_experts = n_experts
        self.horizon = horizon
        self.inp = nn.Linear(in_dim, hidden)
        self.pos = nn.Parameter(torch.randn(horizon, hidden) * 0.02)  # (L, hidden)
        self.out = nn.Linear(hidden, n_experts)
        nn.init.normal_(self.out.weight, std=0.01)  # near-uniform gate at init
        nn.init.zeros_(self.out.bias)

    def forward(self, h: torch.Tensor) -> GateOutput:
        z = self.inp(h)[:, None, :] + self.pos[None]  # (B, L, hidden)
        logits = self.out(F.silu(z))  # (B, L, N)
        return GateOutput(logits=logits, probs=logits.softmax(-1))


class Experts(nn.Module):
    """N two-layer FFN experts, evaluated densely as two wide matmuls (cheap at these sizes).

    Expert i owns the column block ``w1[:, i*F:(i+1)*F]`` and the row block
    ``w2[i*F:(i+1)*F, :]``.  Since the second layer is linear, weighting expert i's hidden
    activation by w_i before it equals weighting its output::

        y = sum_i w_i * (mish(x W1_i + b1_i) W2_i + b2_i)
          = [w_1 a_1, ..., w_N a_N] W2 + w b2,     a_i = mish(x W1_i + b1_i)

    so no per-expert gather or permute is needed; unselected experts get weight 0.

    With ``record_parts`` set (the trainer does for ``pid_estimator="heads"``), ``forward`` also
    keeps ``parts`` (B, L, N, C): each expert's gate-weighted output ``w_i * E_i(x)``, whose sum
    over N is the layer's output.
    """

    record_parts: bool = False

    def __init__(self, dim: int, hidden: int, n_experts: int):
        super().__init__()
        self.n_experts, self.hidden = n_experts, hidden
        self.w1 = nn.Parameter(torch.empty(dim, n_experts * hidden))  # (C, N*F)
        self.b1 = nn.Parameter(torch.zeros(n_experts * hidden))  # (N*F,)
        self.w2 = nn.Parameter(torch.empty(n_experts * hidden, dim))  # (N*F, C)
        self.b2 = nn.Parameter(torch.zeros(n_experts, dim))  # (N, C)
        b1, b2 = 1.0 / dim**0.5, 1.0 / hidden**0.5  # nn.Linear's default init range per expert
        nn.init.uniform_(self.w1, -b1, b1)
        nn.init.uniform_(self.w2, -b2, b2)

    def forward(self, x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        # x (B, L, C), weights (B, L, N)
        b, l, c = x.shape
        n, f = self.n_experts, self.hidden
        w = weights.reshape(b * l, n)  # (T, N)
        a = F.mish(torch.addmm(self.b1, x.reshape(b * l, c), self.w1))  # (T, N*F)
        a = (a.view(b * l, n, f) * w[:, :, None]).view(b * l, n * f)  # (T, N*F) gate-weighted
        y = torch.addmm(w @ self.b2, a, self.w2)  # (T, C)
        if self.record_parts:
            parts = torch.einsum("tnf,nfc->tnc", a.view(b * l, n, f), self.w2.view(n, f, c)) + w[:, :, None] * self.b2  # (T, N, C)
            self.parts = parts.view(b, l, n, c)  # (B, L, N, C)
        return y.view(b, l, c)  # (B, L, C)


class EGTSMoE(nn.Module):
    """MoE layer over the action-chunk steps with a state-conditioned router.

    ``gate(h)`` once per chunk -> :class:`GateOutput`; ``forward(x, weights)`` per denoising step.
    ``weights_for(gate_out, fused=None)`` applies fusion-then-top-k.
    """

    def __init__(self, dim: int, hidden: int, n_experts: int, top_k: int, router_in: int, horizon: int, router_hidden: int = 128):
        super().__init__()
        if not 1 <= top_k <= n_experts:
            raise ValueError(f"top_k={top_k} must be in [1, n_experts={n_experts}]")
        self.n_experts = n_experts
        self.top_k = top_k
        self.horizon = horizon
        self.router = Router(router_in, n_experts, horizon, router_hidden) if n_experts > 1 else None
        self.experts = Experts(dim, hidden, n_experts)

    def gate(self, h: torch.Tensor) -> GateOutput:
        """h (B, d) -> logits, probs (B, L, N). With one expert the gate is identically 1."""
        if self.router is None:
            ones = h.new_ones(h.shape[0], self.horizon, 1)  # (B, L, 1)
            return GateOutput(logits=torch.zeros_like(ones), probs=ones)
        return self.router(h)

    def weights_for(self, gate_out: GateOutput, fused: torch.Tensor | None = None) -> torch.Tensor:
        """Combine weights (B, L, N): top-k renormalised, taken from ``fused`` when given."""
        p = gate_out.probs if fused is None else fused  # (B, L, N)
        if p.shape != gate_out.probs.shape:
            raise ValueError(f"fused gate shape {tuple(p.shape)} != gate shape {tuple(gate_out.probs.shape)}")
        return combine_weights(p, self.top_k)

    def forward(self, x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        return self.experts(x, weights)  # (B, L, C)

    def aux_losses(self, gate_out: GateOutput) -> dict[str, torch.Tensor]:
        """Load-balancing and z-loss on the pre-fusion gate (zeros for a single expert)."""
        if self.router is None:
            z = gate_out.probs.new_zeros(())
            return {"lb": z, "z": z}
        return {"lb": load_balancing_loss(gate_out.probs, self.top_k), "z": router_z_loss(gate_out.logits)}
