"""Skill-memory building: run the policy over trajectories, cut segments, insert key/value entries.

For a trajectory of T steps with task tokens ``tok``::

    h_t  = encoder(o_{t-To+1..t}, tok)                 (T, d)   start padded with o_0
    g_t  = gate(h_t)[chunk position 0]                 (T, N)   the gate that governs action a_t
                                                                when the chunk is planned at t
    segment m = steps [s_m, s_m + L),  s_m = m * stride        (tails shorter than L are dropped)
    key   k_m = (1/L) * sum_{t in segment} h_t         (d,)
    value v_m = [g_t for t in segment]                 (L, N)

so the value is the expert activation over time along the trajectory, as in the paper, and at
inference chunk step j is fused with v[t'(j)] (see fusion.py for the alignment).

Options (:class:`MemoryBuildConfig`; the defaults are the paper's layout above)::

    key="start"     k_m = h_{s_m}                         the step a chunk planned at s_m executes first
    value="chunk"   v_m[i] = gate(h_{s_m})[chunk position i]      i < L <= H
                    the per-position gate the router gives chunk step i when planning at s_m, which
                    is what runtime fusion mixes into chunk step i (value="step0" instead mixes the
                    position-0 gate of a LATER step s_m + i into position i)
    stride < L      overlapping segments: a segment starts every ``stride`` steps, so some entry
                    starts within stride/2 of any step the query comes from

Every layout is (L, N) per entry, the bank schema's dims, so memd validates them alike.

Each entry's provenance episode is ``"<episode id>@<segment start>"`` (an episode without an id
gets a hash of its content as id), so building is idempotent: :func:`build_memory` skips the
segments whose tag the bank already holds for the same robot id, and a second build of the same
demonstrations inserts nothing instead of a second copy that would fill the top-N.

The bank's ``feature_space`` is :meth:`EGTSPolicy.feature_space`, a fingerprint of the encoder's
weights and observation normaliser: a bank built by another checkpoint has another id, so the
memory refuses its inserts and queries (``feature_space_mismatch``) instead of mixing spaces.
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from skillmemo.protocol import limits
from skillmemo.protocol.episodes import Episode
from skillmemo.protocol.interface import Memory
from skillmemo.protocol.schema import BankSchema, Provenance

from .config import MemoryBuildConfig
from .dataset import load_episodes, window_indices
from .model import EGTSPolicy

log = logging.getLogger(__name__)


@torch.no_grad()
def trajectory_features(
    policy: EGTSPolicy, obs: np.ndarray, tokens: np.ndarray, batch_size: int = 1024, positions: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Per-step latents and gates of one trajectory: obs (T, D_obs) -> h (T, d), g (T, N)
    (chunk position 0), or with ``positions`` every chunk position's gate, g (T, H, N)."""
    obs = np.asarray(obs, dtype=np.float32)
    T = obs.shape[0]
    o_idx, _ = window_indices(T, np.arange(T), policy.cfg.obs_steps, 1)  # (T, To)
    tok = torch.as_tensor(np.asarray(tokens, dtype=np.int64).reshape(1, -1))
    hs, gs = [], []
    for s in range(0, T, batch_size):
        o = torch.from_numpy(obs[o_idx[s : s + batch_size]])  # (b, To, D_obs)
        h = policy.encode(o, tok.expand(o.shape[0], -1))  # (b, d)
        g = policy.moe.gate(h).probs  # (b, H, N)
        g = g if positions else g[:, 0, :]  # (b, H, N) or (b, N)
        hs.append(h.numpy())
        gs.append(g.numpy())
    return np.concatenate(hs).astype(np.float32), np.concatenate(gs).astype(np.float32)


def segment(h: np.ndarray, g: np.ndarray, segment_len: int, stride: int | None = None, key: str = "mean",
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cut (T, d) latents and gates into segments (module docstring).

    ``g`` (T, N), one gate per step (value "step0"), or (T, H, N), every chunk position's gate
    (value "chunk": row i of a value is position i of the segment start's gate, L <= H).
    Returns keys (S, d) (segment means of h, or h at the start for ``key="start"``), values
    (S, L, N), starts (S,).
    """
    stride = stride or segment_len
    if key not in ("mean", "start"):
        raise ValueError(f"key={key!r} must be 'mean' or 'start'")
    if g.ndim == 3 and g.shape[1] < segment_len:
        raise ValueError(f"value='chunk' needs segment_len={segment_len} <= horizon={g.shape[1]}")
    T = h.shape[0]
    starts = np.arange(0, T - segment_len + 1, stride, dtype=np.int64)  # (S,)
    if starts.size == 0:
        return np.zeros((0, h.shape[1]), np.float32), np.zeros((0, segment_len, g.shape[-1]), np.float32), starts
    idx = starts[:, None] + np.arange(segment_len)[None]  # (S, L)
    keys = h[idx].mean(axis=1) if key == "mean" else h[starts]  # (S, d)
    values = g[idx] if g.ndim == 2 else g[starts, :segment_len]  # (S, L, N)
    return keys.astype(np.float32), values.astype(np.float32), starts


@dataclass
class SegmentBatch:
    keys: np.ndarray  # (S, d)
    values: np.ndarray  # (S, L, N)
    provenance: list[Provenance] = field(default_factory=list)
    starts: np.ndarray | None = None  # (S,) segment start step within its episode


def episode_tag(episode: Episode) -> str:
    """The episode id entries carry in their provenance: the episode's own id, or (without one)
    a hash of its task, task tokens and observations, so the same demonstration always gets the
    same tag."""
    if episode.episode_id:
        return episode.episode_id
    h = hashlib.sha256()
    h.update(episode.task.encode())
    h.update(np.ascontiguousarray(episode.task_tokens, dtype=np.int64).tobytes())
    h.update(np.ascontiguousarray(episode.obs, dtype=np.float32).tobytes())  # (T, D_obs)
    return "sha-" + h.hexdigest()[:16]


def episode_segments(
    policy: EGTSPolicy, episode: Episode, segment_len: int, stride: int, robot_id: str, batch_size: int = 1024,
    key: str = "mean", value: str = "step0",
) -> SegmentBatch:
    if value not in ("step0", "chunk"):
        raise ValueError(f"value={value!r} must be 'step0' or 'chunk'")
    h, g = trajectory_features(policy, episode.obs, episode.task_tokens, batch_size, positions=value == "chunk")
    keys, values, starts = segment(h, g, segment_len, stride, key)
    ep = episode_tag(episode)
    now = time.time()
    prov = [Provenance(robot_id=robot_id, task=episode.task[:256], episode=f"{ep}@{int(s)}"[:256], created=now) for s in starts]
    return SegmentBatch(keys, values, prov, starts)


def bank_schema(policy: EGTSPolicy, cfg: MemoryBuildConfig) -> BankSchema:
    return BankSchema(
        name=cfg.bank,
        key_dim=policy.cfg.latent_dim,
        n_experts=policy.cfg.n_experts,
        segment_len=cfg.segment_len,
        feature_space=policy.feature_space(),
        capacity=cfg.capacity,
        delta=cfg.delta,
    )


@dataclass
class BuildReport:
    bank: BankSchema
    ids: list[int]
    n_episodes: int
    n_segments: int
    seconds: float
    skipped: int = 0  # segments already in the bank (same robot id and "<episode>@<start>" tag)


def insert_segments(memory: Memory, bank: str, feature_space: str, seg: SegmentBatch, insert_batch: int = 512) -> list[int]:
    ids: list[int] = []
    for s in range(0, seg.keys.shape[0], insert_batch):
        ids += memory.insert(bank, seg.keys[s : s + insert_batch], seg.values[s : s + insert_batch], seg.provenance[s : s + insert_batch], feature_space)
    return ids


def existing_segments(memory: Memory, bank: str, robot_id: str, page: int = limits.MAX_LIST_LIMIT) -> set[str]:
    """Provenance episode tags (``"<episode>@<start>"``) of the entries of ``robot_id`` in ``bank``,
    read a page of ``entries()`` at a time."""
    tags: set[str] = set()
    offset = 0
    while True:
        got = memory.entries(bank, offset=offset, limit=page)
        tags.update(e.provenance.episode for e in got if e.provenance.robot_id == robot_id)
        if len(got) < page:
            return tags
        offset += len(got)


def build_memory(policy: EGTSPolicy, episodes, memory: Memory, cfg: MemoryBuildConfig | None = None) -> BuildReport:
    """Create (or reuse, same schema) the bank and insert the segments of every demonstration.

    ``episodes``: a list of :class:`Episode` or a recording path.  The bank must have this
    policy's feature-space id; an existing bank with another id is refused by the memory
    (``bank_exists``), as is an insert into it (``feature_space_mismatch``).

    Idempotent: segments the bank already holds for ``cfg.robot_id`` (same episode tag and start)
    are skipped and counted in :attr:`BuildReport.skipped`, so building twice adds nothing.
    """
    cfg = cfg or MemoryBuildConfig()
    if cfg.value == "chunk" and cfg.segment_len > policy.cfg.horizon:
        raise ValueError(f"MemoryBuildConfig.value='chunk' needs segment_len={cfg.segment_len} <= the model's horizon "
                         f"{policy.cfg.horizon}")
    t0 = time.perf_counter()
    was_training = policy.training
    policy.eval()
    schema = memory.create_bank(bank_schema(policy, cfg), exist_ok=True)
    eps: Sequence[Episode] = load_episodes(episodes)
    if cfg.only_successful:
        eps = [e for e in eps if e.success]
    ids: list[int] = []
    n_seg = skipped = 0
    fs = policy.feature_space()
    seen = existing_segments(memory, schema.name, cfg.robot_id)
    for e in eps:
        seg = episode_segments(policy, e, schema.segment_len, cfg.stride or schema.segment_len, cfg.robot_id, cfg.batch_size,
                               cfg.key, cfg.value)
        n_seg += seg.keys.shape[0]
        new = np.array([p.episode not in seen for p in seg.provenance], dtype=bool)  # (S,)
        skipped += int((~new).sum())
        if not new.all():
            seg = SegmentBatch(seg.keys[new], seg.values[new], [p for p, k in zip(seg.provenance, new) if k],
                               None if seg.starts is None else seg.starts[new])
        seen.update(p.episode for p in seg.provenance)
        if seg.keys.shape[0]:
            ids += insert_segments(memory, schema.name, fs, seg, cfg.insert_batch)
    policy.train(was_training)
    rep = BuildReport(schema, ids, len(eps), n_seg, time.perf_counter() - t0, skipped)
    log.info("built bank %r: %d segments from %d episodes in %.2fs (%d already there; feature space %s)",
             schema.name, n_seg, len(eps), rep.seconds, skipped, fs)
    return rep
