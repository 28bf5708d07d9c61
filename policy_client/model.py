"""State-based Diffusion Policy with the EGTS MoE inside the denoiser.

Data flow of one chunk (B batch, To obs steps, H horizon, N experts, d latent)::

    obs (B, To, D_obs) --normalise--> MLP([obs_flat, E_1[tok_1], ..., E_K[tok_K]]) --> h (B, d)
                                                                   memory key space ^
    h --Router(h, position j)--> gate g (B, H, N)       once per chunk, no noise, no timestep
    g (--fusion with memory, fusion.py--> g') --top-k renorm--> weights w (B, H, N)

    DDIM loop over k:  x_k (B, H, D_act)
        cond = [h, (task emb if not in encoder), temb(k)]
        x -> Linear -> FiLM conv blocks ... -> [+ MoE(x, w)] -> ... -> Linear -> x0_hat (or eps_hat)
        x_{k-1} = DDIM(x_k, x0_hat)

``ModelConfig.task_path="router"`` (the gate as the lever) splits the two roles of h::

    h = encoder(obs, tokens)     (B, d)   router input and memory key (the task is in it)
    z = cond_encoder(obs)        (B, d)   task-free encoding of the same observation window
    cond = [z, temb(k)]                   FiLM condition of every block: no task
    weights w = top-k(router(h))          the ONLY way the task tokens reach the action

so with the combine weights held fixed, changing the task tokens changes no action, and the
policy can only tell tasks apart by routing them to different experts.

Task conditioning uses one embedding table per task-token slot (object, receptacle, ...), so an
unseen combination of known slots has a well-defined embedding.  Observations and actions are
min-max normalised to [-1, 1]; the observation normaliser lives inside the encoder, so it is part
of the encoder fingerprint (feature-space id) together with the encoder weights.

``n_experts == 1`` gives the plain Diffusion Policy baseline: the MoE collapses to one dense
FFN at the same place, everything else identical.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import ModelConfig
from .diffusion import NoiseSchedule
from .moe import EGTSMoE, GateOutput


class Normalizer(nn.Module):
    """Per-dimension min-max map to [-1, 1]; constant dimensions are only centred."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("offset", torch.zeros(dim))

    @torch.no_grad()
    def fit(self, data: np.ndarray | torch.Tensor) -> "Normalizer":
        x = torch.as_tensor(np.asarray(data, dtype=np.float32)).reshape(-1, self.scale.numel())  # (M, D)
        lo, hi = x.min(0).values, x.max(0).values
        rng = hi - lo
        const = rng < 1e-6
        scale = torch.where(const, torch.ones_like(rng), 2.0 / rng.clamp_min(1e-6))
        offset = torch.where(const, -lo, -1.0 - lo * scale)
        self.scale.copy_(scale)
        self.offset.copy_(offset)
        return self

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.offset

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.offset) / self.scale

    def stats(self) -> dict[str, list[float]]:
        return {"scale": self.scale.tolist(), "offset": self.offset.tolist()}


class TaskEmbedding(nn.Module):
    """One embedding table per token slot; the slot embeddings are concatenated, (B, K*E)."""

    def __init__(self, vocab: tuple[int, ...], dim: int):
        super().__init__()
        self.vocab = tuple(vocab)
        self.tables = nn.ModuleList(nn.Embedding(v, dim) for v in vocab)
        self.out_dim = dim * len(vocab)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        # tokens (B, K) int64
        if tokens.ndim != 2 or tokens.shape[1] != len(self.tables):
            raise ValueError(f"task tokens must be (B, {len(self.tables)}), got {tuple(tokens.shape)}")
        for s, v in enumerate(self.vocab):
            col = tokens[:, s]
            if (col < 0).any() or (col >= v).any():
                raise ValueError(f"task token slot {s} out of range [0, {v}): {col.tolist()}")
        return torch.cat([t(tokens[:, s]) for s, t in enumerate(self.tables)], dim=-1)  # (B, K*E)


class ObsEncoder(nn.Module):
    """(obs window, task tokens) -> h (B, d), layer-normalised (cosine-friendly memory keys).

    ``with_task=False`` builds the task-free encoder of ``task_path="router"`` whatever
    ``cfg.task_in_encoder`` says (its ``forward`` then ignores the tokens).
    """

    def __init__(self, cfg: ModelConfig, with_task: bool | None = None):
        super().__init__()
        with_task = cfg.task_in_encoder if with_task is None else with_task
        self.obs_norm = Normalizer(cfg.obs_dim)
        self.task = TaskEmbedding(cfg.task_vocab, cfg.task_embed_dim) if with_task else None
        # fine-resolution copy of some raw dimensions (ModelConfig.fine_dims), none by default
        self.register_buffer("fine_idx", torch.tensor(cfg.fine_dims, dtype=torch.long), persistent=False)
        self.fine_scale = float(cfg.fine_scale)
        d_fine = cfg.obs_steps * len(cfg.fine_dims)
        d_in = cfg.obs_steps * cfg.obs_dim + d_fine + (self.task.out_dim if self.task is not None else 0)
        layers: list[nn.Module] = []
        for i in range(cfg.encoder_layers):
            layers += [nn.Linear(d_in if i == 0 else cfg.encoder_hidden, cfg.encoder_hidden), nn.Mish()]
        layers.append(nn.Linear(cfg.encoder_hidden, cfg.latent_dim))
        self.mlp = nn.Sequential(*layers)
        self.ln = nn.LayerNorm(cfg.latent_dim, elementwise_affine=False)

    def forward(self, obs: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        x = self.obs_norm.normalize(obs).flatten(1)  # (B, To*D_obs)
        if self.fine_idx.numel():
            fine = torch.tanh(obs.index_select(-1, self.fine_idx) / self.fine_scale).flatten(1)  # (B, To*F)
            x = torch.cat([x, fine], dim=-1)  # (B, To*(D_obs+F))
        if self.task is not None:
            x = torch.cat([x, self.task(tokens)], dim=-1)  # (B, To*D_obs + K*E)
        return self.ln(self.mlp(x))  # (B, d)


def fingerprint(module: nn.Module, n_hex: int = 16) -> str:
    """sha256 over the module's state_dict (names, dtypes, shapes, bytes), first ``n_hex`` hex chars."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        a = t.detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(tuple(a.shape)).encode())
        h.update(a.numpy().tobytes())
    return h.hexdigest()[:n_hex]


def _groups(c: int) -> int:
    return math.gcd(8, c)


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=k.device) / max(half - 1, 1))
        a = k.float()[:, None] * freqs[None]  # (B, half)
        return torch.cat([a.sin(), a.cos()], dim=-1)  # (B, dim)


class FiLMBlock(nn.Module):
    """Two temporal convs with GroupNorm/Mish; the condition scales and shifts the first."""

    def __init__(self, c: int, cond_dim: int, kernel: int):
        super().__init__()
        self.conv1 = nn.Conv1d(c, c, kernel, padding=kernel // 2)
        self.norm1 = nn.GroupNorm(_groups(c), c)
        self.conv2 = nn.Conv1d(c, c, kernel, padding=kernel // 2)
        self.norm2 = nn.GroupNorm(_groups(c), c)
        self.film = nn.Linear(cond_dim, 2 * c)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        # x (B, C, H), cond (B, cond_dim)
        scale, shift = self.film(cond)[:, :, None].chunk(2, dim=1)  # (B, C, 1) each
        y = F.mish(self.norm1(self.conv1(x)))
        y = y * (1 + scale) + shift
        y = F.mish(self.norm2(self.conv2(y)))
        return x + y  # (B, C, H)


class ConditionalDenoiser(nn.Module):
    """x0_theta or eps_theta(x_k, k | cond, MoE weights) over the action chunk (``cfg.prediction``)."""

    def __init__(self, cfg: ModelConfig, cond_dim: int):
        super().__init__()
        c = cfg.channels
        self.temb = nn.Sequential(SinusoidalEmbedding(64), nn.Linear(64, 128), nn.Mish(), nn.Linear(128, 128))
        full_cond = cond_dim + 128
        # retrieval_cond = R > 0: each step also sees R retrieved chunks and their similarities (action_memory.py)
        self.n_retrieved = cfg.retrieval_cond
        self.inp = nn.Linear(cfg.action_dim + self.n_retrieved * (cfg.action_dim + 1), c)
        self.blocks = nn.ModuleList(FiLMBlock(c, full_cond, cfg.kernel_size) for _ in range(cfg.n_blocks))
        self.moe_after = cfg.moe_after_block
        self.moe_norm = nn.LayerNorm(c)
        self.moe = EGTSMoE(c, cfg.expert_hidden, cfg.n_experts, cfg.top_k, cfg.latent_dim, cfg.horizon, cfg.router_hidden)
        self.out = nn.Linear(c, cfg.action_dim)

    def forward(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor, weights: torch.Tensor,
                retrieved: torch.Tensor | None = None) -> torch.Tensor:
        # x (B, H, D_act), k (B,), cond (B, cond_dim), weights (B, H, N), retrieved (B, R, H, D_act + 1) or None
        c = torch.cat([cond, self.temb(k)], dim=-1)  # (B, cond_dim + 128)
        if self.n_retrieved:
            b, h, a = x.shape
            if retrieved is None:  # an empty memory
                retrieved = x.new_zeros((b, self.n_retrieved, h, a + 1))
            if retrieved.shape != (b, self.n_retrieved, h, a + 1):
                raise ValueError(f"retrieved must be (B, R, H, D_act + 1) = {(b, self.n_retrieved, h, a + 1)}, "
                                 f"got {tuple(retrieved.shape)}")
            x = torch.cat([x, retrieved.permute(0, 2, 1, 3).reshape(b, h, -1)], dim=-1)  # (B, H, D_act + R*(D_act+1))
        elif retrieved is not None:
            raise ValueError("retrieved given to a denoiser with ModelConfig.retrieval_cond=0")
        y = self.inp(x).transpose(1, 2)  # (B, C, H)
        for i, blk in enumerate(self.blocks):
            y = blk(y, c)
            if i == self.moe_after:
                t = y.transpose(1, 2)  # (B, H, C)
                t = t + self.moe(self.moe_norm(t), weights)  # (B, H, C)
                y = t.transpose(1, 2)
        return self.out(y.transpose(1, 2))  # (B, H, D_act)


@dataclass
class ChunkPlan:
    """Everything computed once at the start of a chunk (no diffusion involved)."""

    h: torch.Tensor  # (B, d) observation latent = memory query
    cond: torch.Tensor  # (B, cond_dim)
    gate: GateOutput  # probs/logits (B, H, N), pre-fusion


class EGTSPolicy(nn.Module):
    """The whole policy: encoder, router, MoE denoiser, normalisers and the noise schedule."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = ObsEncoder(cfg)
        # task_path="router": the FiLM condition comes from a second, task-free encoder (module docstring)
        self.cond_encoder = ObsEncoder(cfg, with_task=False) if cfg.task_path == "router" else None
        self.task = None if cfg.task_in_encoder else TaskEmbedding(cfg.task_vocab, cfg.task_embed_dim)
        cond_dim = cfg.latent_dim + (self.task.out_dim if self.task is not None else 0)
        self.denoiser = ConditionalDenoiser(cfg, cond_dim)
        self.action_norm = Normalizer(cfg.action_dim)
        self.schedule = NoiseSchedule(cfg.diffusion_steps, cfg.beta_schedule, cfg.clip_sample, cfg.prediction)
        # task name -> tokens this model was trained with (set by the trainer, saved in the
        # checkpoint); None for a model of unknown provenance
        self.trained_tasks: dict[str, tuple[int, ...]] | None = None

    def check_task(self, task: str, task_tokens) -> np.ndarray:
        """The (K,) int64 tokens of ``task`` if this model can be conditioned on them, else a
        ValueError that names the task: wrong slot count, a token outside the vocabulary, or a
        task the model was trained on under other tokens (an env that numbers its tasks in
        another order than the demos did would otherwise condition on another task's token)."""
        tok = np.asarray(task_tokens, dtype=np.int64).reshape(-1)
        vocab = tuple(int(v) for v in self.cfg.task_vocab)
        known = sorted(self.trained_tasks or ())
        names = f"the checkpoint's tasks: {known}" if known else "the checkpoint records no task names"
        if tok.shape[0] != len(vocab):
            raise ValueError(f"task {task!r}: task_tokens {tok.tolist()} must have {len(vocab)} slots ({names})")
        bad = [(i, int(v)) for i, v in enumerate(tok) if not 0 <= v < vocab[i]]
        if bad:
            i, v = bad[0]
            raise ValueError(f"task {task!r}: token {v} in slot {i} is outside the checkpoint's vocabulary {list(vocab)} ({names})")
        want = (self.trained_tasks or {}).get(task)
        if want is not None and tuple(tok.tolist()) != tuple(want):
            raise ValueError(f"task {task!r}: the environment gives tokens {tok.tolist()}, but the checkpoint was trained "
                             f"with {list(want)} for it, so the env numbers its tasks differently from the demos ({names}); "
                             "evaluate with the env the demos were recorded with, or retrain on demos of this env")
        return tok

    # ----------------------------------------------------------------- once per chunk
    @property
    def moe(self) -> EGTSMoE:
        return self.denoiser.moe

    def feature_space(self) -> str:
        """Fingerprint of the encoder (weights + observation normaliser + task tables in it)."""
        return fingerprint(self.encoder)

    def encode(self, obs: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """obs (B, To, D_obs) raw, tokens (B, K) -> h (B, d)."""
        return self.encoder(obs, tokens)

    def condition(self, obs: torch.Tensor, tokens: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """The denoiser's condition (B, cond_dim) for obs (B, To, D_obs), tokens (B, K) and their h (B, d):
        h (and the task embedding when it is not in the encoder), or the task-free encoding for task_path="router"."""
        if self.cond_encoder is not None:
            return self.cond_encoder(obs, tokens)  # (B, d), the tokens are ignored
        return h if self.task is None else torch.cat([h, self.task(tokens)], dim=-1)

    def plan(self, obs: torch.Tensor, tokens: torch.Tensor) -> ChunkPlan:
        h = self.encode(obs, tokens)  # (B, d)
        return ChunkPlan(h=h, cond=self.condition(obs, tokens, h), gate=self.moe.gate(h))

    # ----------------------------------------------------------------- training
    def draw_noise(self, batch: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The diffusion noise (B, H, D_act) and timesteps (B,) of a training batch, drawn on the
        generator's device (CPU by default: the same draws whatever device the model is on)."""
        noise = torch.randn((batch, self.cfg.horizon, self.cfg.action_dim), generator=generator)
        k = torch.randint(0, self.schedule.n_steps, (batch,), generator=generator)
        return noise, k

    def loss(
        self, obs: torch.Tensor, action: torch.Tensor, tokens: torch.Tensor, generator: torch.Generator | None = None,
        retrieved: torch.Tensor | None = None, noise: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, ChunkPlan]:
        """Denoising MSE (on eps or x0, per ``cfg.prediction``): obs (B, To, D_obs), action (B, H, D_act) raw;
        ``retrieved`` (B, R, H, D_act + 1) only with ``cfg.retrieval_cond`` = R > 0.  ``noise`` is
        ``(eps (B, H, D_act), k (B,))`` from :meth:`draw_noise`; without it they are drawn here from
        ``generator``.  Either way they are moved to the model's device."""
        p = self.plan(obs, tokens)
        w = self.moe.weights_for(p.gate)  # (B, H, N)
        x0 = self.action_norm.normalize(action)  # (B, H, D_act)
        eps, k = noise if noise is not None else self.draw_noise(x0.shape[0], generator)
        eps, k = eps.to(x0.device), k.to(x0.device)  # (B, H, D_act), (B,)
        out = self.denoiser(self.schedule.add_noise(x0, eps, k), k, p.cond, w, retrieved)  # (B, H, D_act)
        return F.mse_loss(out, self.schedule.target(x0, eps)), p

    # ----------------------------------------------------------------- sampling
    @torch.no_grad()
    def sample(
        self,
        plan: ChunkPlan,
        weights: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        ddim_steps: int | None = None,
        retrieved: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """DDIM sampling of an action chunk, raw units (B, H, D_act).

        ``weights`` (B, H, N) are the combine weights (top-k of the possibly fused gate); default
        is the policy's own top-k gate.  The same weights serve every denoising step.
        ``retrieved`` (B, R, H, D_act + 1): what memory returned, for ``cfg.retrieval_cond`` = R > 0
        (None = an empty memory).
        """
        w = self.moe.weights_for(plan.gate) if weights is None else weights
        b = plan.h.shape[0]
        dev = plan.h.device
        x = torch.randn((b, self.cfg.horizon, self.cfg.action_dim), generator=generator).to(dev)  # (B, H, D_act)
        ks = self.schedule.ddim_timesteps(ddim_steps or self.cfg.ddim_steps)
        for i, k in enumerate(ks):
            k_prev = ks[i + 1] if i + 1 < len(ks) else -1
            out = self.denoiser(x, torch.full((b,), k, dtype=torch.long, device=dev), plan.cond, w, retrieved)
            x = self.schedule.ddim_step(x, out, k, k_prev)  # (B, H, D_act)
        return self.action_norm.unnormalize(x)
