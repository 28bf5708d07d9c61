"""Validated configuration dataclasses of the policy side, one per process (numpy-free, torch-free).

* :class:`ModelConfig` — the architecture; stored inside every checkpoint.
* :class:`TrainConfig` — one training run (optimiser, loss weights, seed, EMA).
* :class:`MemoryBuildConfig` — building a skill bank from demonstrations.
* :class:`FusionConfig` — the runtime policy: memory fusion, deadline, lifelong use.

Every field has a default, a help text and its bounds (``opt(default, help, min=, max=, choices=)``,
from :mod:`skillmemo.protocol.config`, the one config style of the project); they are checked in
``__post_init__`` by :func:`validate`, whose errors name the class, the field and the offending
value.  :func:`describe` prints the help of a config class (for CLIs and notebooks).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from skillmemo.protocol import defaults, limits
from skillmemo.protocol.config import Config, config_error, describe, opt, validate

__all__ = ["ModelConfig", "TrainConfig", "MemoryBuildConfig", "FusionConfig", "describe", "validate"]


@dataclass
class ModelConfig(Config):
    """Architecture of the EGTS diffusion policy (stored in checkpoints)."""

    obs_dim: int = opt(70, "observation vector size D_obs (70 is the sim_bridge tabletop state)", min=1)
    action_dim: int = opt(5, "action vector size D_act (5 is the sim_bridge dx, dy, dz, dyaw, grip)", min=1)
    task_vocab: tuple = opt((5, 4), "vocabulary size of each task-token slot, e.g. (objects, receptacles)", min=1, min_len=1)
    obs_steps: int = opt(2, "To: observations the policy conditions on", min=1, max=64)
    horizon: int = opt(16, "H: actions predicted per chunk", min=1, max=256)
    action_steps: int = opt(4, "Ta: actions executed per chunk before replanning (4 beat 8 on every checkpoint of the comp1 "
                            "learning curve, +4 to +13 points paired; EXPERIMENTS.md)", min=1)
    latent_dim: int = opt(256, "d: size of the observation latent h_t, which is the memory key space", min=1, max=limits.MAX_KEY_DIM)
    encoder_hidden: int = opt(256, "hidden width of the observation encoder MLP", min=1)
    encoder_layers: int = opt(2, "hidden layers of the observation encoder MLP", min=1, max=16)
    task_embed_dim: int = opt(32, "embedding size per task-token slot", min=1)
    task_in_encoder: bool = opt(True, "embed task tokens inside the encoder, so h_t (and memory keys) carry the task")
    task_path: str = opt("all", "where the task tokens reach the action: 'all' (through h into the router and the FiLM condition "
                         "of every block) or 'router' (the gate as the lever: only the router and the memory keys see h; the "
                         "FiLM blocks and experts see a second, task-free encoding of the observation; needs task_in_encoder)",
                         choices=("all", "router"))
    fine_dims: tuple = opt((), "observation dimensions also fed to the encoder as tanh(x / fine_scale) of their raw value: a "
                           "fine-resolution copy near zero. The min-max normalisation maps a feature's whole range to [-1, 1], "
                           "so the last centimetres of a TCP-relative goal offset (the sim's 62-67) are about 1% of it; "
                           "empty = none (the default model; on comp1 the sim's 62-67 gave no gain, -1.9 [-9.6, +5.8] at dp 12k, EXPERIMENTS.md)", of="int", min=0)
    fine_scale: float = opt(0.02, "scale of the fine-resolution copy, in the raw units of those dimensions (m for offsets)", gt=0.0)
    channels: int = opt(128, "denoiser channel width C", min=1)
    n_blocks: int = opt(3, "residual FiLM conv blocks in the denoiser", min=1, max=32)
    kernel_size: int = opt(5, "temporal conv kernel size (odd)", min=1)
    moe_after_block: int = opt(1, "index of the denoiser block after which the MoE layer sits", min=0)
    n_experts: int = opt(5, "N experts; 1 = plain Diffusion Policy baseline (dense FFN, gate == 1)", min=1, max=limits.MAX_EXPERTS)
    top_k: int = opt(0, "experts mixed per step (top-k routing, renormalised after fusion); 0 = min(2, n_experts), so N=1 is top-1", min=0)
    expert_hidden: int = opt(256, "hidden width of each expert FFN", min=1)
    router_hidden: int = opt(128, "hidden width of the gating network", min=1)
    diffusion_steps: int = opt(100, "K: DDPM training timesteps", min=2, max=10000)
    ddim_steps: int = opt(8, "DDIM sampling steps at inference (8-16 is the useful range)", min=1)
    beta_schedule: str = opt("squaredcos_cap_v2", "DDPM noise schedule", choices=("squaredcos_cap_v2", "linear"))
    clip_sample: bool = opt(True, "clip the predicted clean action to [-1, 1] during sampling")
    retrieval_cond: int = opt(0, "R: retrieved demo action chunks the denoiser is conditioned on, as extra input channels "
                              "(REGENT-style retrieval-conditioned denoising, action_memory.py); 0 = off (the default model)",
                              min=0, max=16)
    prediction: str = opt("sample", "what the denoiser predicts: the clean chunk ('sample': fits ~3x faster on CPU budgets) or the noise ('epsilon', as the Diffusion Policy paper)", choices=("epsilon", "sample"))

    def __post_init__(self):
        validate(self)
        if self.action_steps > self.horizon:
            raise ValueError(f"ModelConfig.action_steps={self.action_steps} must be <= horizon={self.horizon}")
        if self.top_k == 0:
            self.top_k = min(2, self.n_experts)  # the default: top-2, or top-1 for the plain DP baseline (N=1)
        if self.top_k > self.n_experts:
            raise ValueError(f"ModelConfig.top_k={self.top_k} must be <= n_experts={self.n_experts}")
        if self.moe_after_block >= self.n_blocks:
            raise ValueError(f"ModelConfig.moe_after_block={self.moe_after_block} must be < n_blocks={self.n_blocks}")
        if self.kernel_size % 2 == 0:
            raise ValueError(f"ModelConfig.kernel_size={self.kernel_size} must be odd")
        if self.task_path == "router" and not self.task_in_encoder:
            raise ValueError("ModelConfig.task_path='router' needs task_in_encoder=True (the router sees the task through h)")
        bad = [d for d in self.fine_dims if d >= self.obs_dim]
        if bad or len(set(self.fine_dims)) != len(self.fine_dims):
            raise ValueError(f"ModelConfig.fine_dims={self.fine_dims} must be distinct dimensions below obs_dim={self.obs_dim}")
        if self.ddim_steps > self.diffusion_steps:
            raise ValueError(f"ModelConfig.ddim_steps={self.ddim_steps} must be <= diffusion_steps={self.diffusion_steps}")


@dataclass
class TrainConfig(Config):
    """One training run."""

    seed: int = opt(0, "seed of weights, batches and diffusion noise (CPU runs are bit-reproducible)", min=0)
    steps: int = opt(2000, "optimiser steps", min=1)
    batch_size: int = opt(64, "samples per step", min=1)
    lr: float = opt(1e-3, "peak AdamW learning rate", gt=0.0)
    weight_decay: float = opt(1e-6, "AdamW weight decay", min=0.0)
    warmup_steps: int = opt(50, "linear warm-up steps before the lr schedule", min=0)
    lr_schedule: str = opt("cosine", "after the warm-up: 'cosine' (to 0 at `steps`) or 'constant' (lr held: a run can be "
                           "extended to more steps and resumed, and its EMA snapshots form a learning curve)",
                           choices=("cosine", "constant"))
    grad_clip: float = opt(1.0, "gradient-norm clip (0 = off)", min=0.0)
    ema_decay: float = opt(0.995, "maximum EMA decay (0 = no EMA)", min=0.0, max=1.0)
    ema_power: float = opt(0.0, "EMA warm-up: 0 = min(ema_decay, (1+s)/(10+s)); > 0 = Diffusion Policy's "
                           "min(ema_decay, 1 - (1+s)^-ema_power) (0.75 there, with ema_decay 0.9999)", min=0.0, max=2.0)
    lb_weight: float = opt(0.01, "weight of the Switch/Mixtral load-balancing loss", min=0.0)
    z_weight: float = opt(1e-3, "weight of the router z-loss (0 = off)", min=0.0)
    pid_weight: float = opt(0.01, "weight of the PID synergy loss L_PID (0 = off)", min=0.0)
    pid_estimator: str = opt("plugin", "estimator of L_PID: 'plugin' (gates as Bernoulli activations, exact MI on the batch "
                             "table; no gradient at task-independent routing) or 'heads' (linear task classifiers on each "
                             "expert's gate-weighted output and on each pair's: CE_A + CE_B - CE_AB - H(G), bits; pid.py)",
                             choices=("plugin", "heads"))
    pid_max_pairs: int = opt(10, "expert pairs per step for L_PID (all pairs when fewer; a seeded random subset otherwise)", min=1)
    route_info: str = opt("off", "task-information routing term: 'off'; 'plugin' (-sum over token slots of the plug-in "
                          "I(gate; slot), bits, gates as soft assignments); 'variational' (a linear head per slot predicts "
                          "the slot from each chunk position's gate; minus the bound H(slot) - CE, bits)",
                          choices=("off", "plugin", "variational"))
    route_info_weight: float = opt(0.03, "weight of the route_info term (0.1 overshoots to a one-hot task lookup in the probe)", min=0.0)
    route_info_start: int = opt(0, "optimiser steps before the route_info term turns on", min=0)
    route_info_plateau: float = opt(0.0, "if > 0, the term also waits until the MSE has levelled off: its EMA fell by less than "
                                    "this fraction over the last route_info_window steps", min=0.0, max=1.0)
    route_info_window: int = opt(200, "steps over which route_info_plateau compares the MSE EMA", min=1)
    route_info_ramp: int = opt(100, "steps of linear ramp of the route_info weight once on", min=0)
    route_info_cap: float = opt(0.0, "bits per slot beyond which the term stops pushing (min(I, cap)); 0 = no cap", min=0.0)
    retrieval_drop: float = opt(0.2, "with ModelConfig.retrieval_cond > 0: probability that a training sample gets no "
                                "retrieval (so the policy also acts with an empty memory)", min=0.0, max=1.0)
    retrieval_pools: tuple = opt((1, 3, 10), "with ModelConfig.retrieval_cond > 0: demos of the same task a training sample "
                                 "retrieves from (one size drawn per sample; the neighbours come from OTHER episodes)",
                                 min=1, min_len=1)
    retrieval_dims: tuple = opt((), "with ModelConfig.retrieval_cond > 0: observation dims of the retrieval key (a 'goal' key, "
                                "similarity exp(-L2)); empty = the whole normalised observation, cosine", of="int", min=0)
    retrieval_neighbours: str = opt("nearest", "with ModelConfig.retrieval_cond > 0: 'nearest' (the retrieved chunks) or 'random' "
                                    "(a random step of each pool episode: the control that says whether retrieval matters)",
                                    choices=("nearest", "random"))
    log_every: int = opt(50, "steps between loss records in the history", min=1)
    progress: bool = opt(True, "show a tqdm progress bar")
    num_threads: int = opt(0, "torch intra-op threads during training (0 = leave torch's setting)", min=0)
    device: str = opt("auto", "where to train: 'auto' (the first GPU if there is one, else the CPU), 'cpu', 'cuda' or "
                      "'cuda:N'")
    precision: str = opt("fp32", "'fp32', or 'bf16' (autocast of the forward pass to bfloat16; CUDA only)",
                         choices=("fp32", "bf16"))
    compile: bool = opt(False, "torch.compile the encoder and denoiser (the first steps pay the compilation)")
    checkpoint_every: int = opt(0, "steps between resumable training-state files (0 = none; see train_state.py)", min=0)

    def without_gate_losses(self) -> "TrainConfig":
        """The same run for a model with no gate (the DP baseline, N = 1): no load-balancing, z or PID term."""
        return replace(self, lb_weight=0.0, z_weight=0.0, pid_weight=0.0)

    def __post_init__(self):
        validate(self)
        if not (self.device in ("auto", "cpu", "cuda") or (self.device.startswith("cuda:") and self.device[5:].isdigit())):
            raise config_error(self, "device", "must be 'auto', 'cpu', 'cuda' or 'cuda:N'")



@dataclass
class MemoryBuildConfig(Config):
    """Building a skill bank from demonstrations (or from executed episodes)."""

    bank: str = opt("skills", "bank name", kind="name")
    segment_len: int = opt(16, "L: steps per skill segment", min=1, max=limits.MAX_SEGMENT_LEN)
    stride: int = opt(0, "steps between segment starts (0 = L: non-overlapping segments)", min=0)
    capacity: int = opt(defaults.CAPACITY, "M_max when the bank is created here", min=1)
    delta: float = opt(defaults.DELTA, "bank's default reliability threshold when created here", kind="float", min=-1.0, max=1.0)
    robot_id: str = opt("demo", "provenance robot id")
    only_successful: bool = opt(True, "skip episodes whose success flag is false")
    insert_batch: int = opt(512, "entries per insert call", min=1, max=limits.MAX_INSERT_BATCH)
    batch_size: int = opt(1024, "steps per encoder forward pass", min=1)
    key: str = opt("mean", "segment key: 'mean' (centroid of h over the segment, the paper) or 'start' (h at the segment's first "
                   "step, the step a chunk planned there is about to execute)", choices=("mean", "start"))
    value: str = opt("step0", "segment value row i: 'step0' (gate at chunk position 0 planned at step s+i, the paper's "
                     "trajectory of gates) or 'chunk' (gate at chunk position i of the chunk planned at the segment start: "
                     "what the router would give chunk step i; needs segment_len <= horizon)", choices=("step0", "chunk"))



@dataclass
class FusionConfig(Config):
    """The runtime policy: memory-fused gating, its deadline, and lifelong use."""

    use_memory: bool = opt(True, "query the memory at each chunk start (False = policy-only gating)")
    bank: str = opt("skills", "bank to query and grow", kind="name")
    lam: float = opt(defaults.LAM, "lambda in g' = lambda*g + (1-lambda)*mean_n v_n[t'] (1 = ignore memory)", kind="float", min=0.0, max=1.0)
    delta: float = opt(None, "reliability threshold override (None = the bank's delta)", kind="float", min=-1.0, max=1.0)
    top_n: int = opt(defaults.TOP_N, "entries retrieved per query", min=1, max=limits.MAX_TOP_N)
    deadline_s: float = opt(defaults.DEADLINE_S, "hard deadline of a remote retrieval; later answers are dropped (0 = call inline, no deadline; an in-process memory is always called inline)", min=0.0)
    align: str = opt("resample", "chunk step j -> segment step t': 'resample' (stretch L to H) or 'index' (t'=min(j, L-1))", choices=("resample", "index"))
    align_offset: int = opt(0, "segment step fused with chunk step 0: t'(j) = offset + j*(L-1-offset)/(H-1) ('resample') "
                            "or min(offset + j, L-1) ('index'); e.g. L//2 for centroid keys, whose best match is mid-segment", min=0)
    prefetch: bool = opt(False, "a remote memory's answer is used one chunk later (sent with this chunk's latent, fused "
                         "into the next chunk, aligned Ta steps on), so no chunk waits on the network; the first chunk "
                         "of an episode waits as usual, and an answer not in by the next chunk is late")
    action_steps: int = opt(0, "Ta override: actions executed per chunk (0 = the model's)", min=0)
    ddim_steps: int = opt(0, "DDIM steps override (0 = the model's)", min=0)
    seed: int = opt(0, "seed of the sampling noise; each episode reseeds from it, the task tokens and its first observation", min=0)
    robot_id: str = opt("robot0", "provenance robot id for lifelong inserts")
    insert_on_success: bool = opt(False, "after a successful episode, insert its segments (lifelong memory)")
    report_feedback: bool = opt(True, "after an episode, report its outcome against the entries used")
    segment_len: int = opt(0, "L for lifelong inserts (0 = the bank's)", min=0)
    log_every_s: float = opt(5.0, "minimum seconds between repeated memory-fallback log lines", min=0.0)
