"""In-process memories that carry *behaviour* (action chunks), for few-shot composition (numpy + torch).

This is a research harness, not the service: the values are the next H normalised actions of a
demo step, which the wire format of ``protocol`` does not carry yet.  Three mechanisms use it
(``study/research/fewshot.py`` compares them on unseen pairs)::

    entry m = (key k_m (d,), value a_m (H, D_act) normalised actions a_t .. a_{t+H-1},
               tokens (K,) of its demo's task, episode index)

    key "latent": k = h_t, the policy's observation latent (the SkillMemo key space)
    key "obs":    k = the policy's normalised current observation o_t (fixed, model-independent)
    key "goal":   k = the normalised o_t restricted to ``dims`` (e.g. the task-relative goal features
                  and the gripper state: keys that separate the task's progress from the scene);
                  similarity exp(-||q - k||) instead of cosine

1. SDEdit action prior (training-free): the top-n values are averaged into a prior chunk,
   noised to an intermediate DDIM step and denoised by the policy (:func:`sample_with_prior`).
   ``strength`` s in [0, 1]: 0 is the policy alone; s starts the DDIM walk at step round(s*S) of S
   from the noised prior (so larger s keeps more of the prior).
2. Task-aware retrieval: :meth:`ActionMemory.retrieve` with ``tokens`` keeps only the entries
   whose task tokens equal the query's (provenance), so a demo of the right pair is retrieved
   even when the scene dominates the key.
3. Retrieval-conditioned denoising (REGENT-style, ``ModelConfig.retrieval_cond`` = R > 0): the
   denoiser sees the R retrieved value chunks and their similarities as extra input channels
   (:func:`retrieved_tensor`), trained on neighbours from OTHER episodes of the same task
   (:class:`RetrievalSampler`, used by the trainer).  Optionally the sampled chunk is then
   interpolated toward the nearest neighbour's chunk by ``w = exp(-sharpness * (1 - sim))``
   (:func:`interpolate_nearest`; ``sharpness`` is not the fusion's lambda).

Example::

    mem = ActionMemory.from_episodes(policy, demos, key="obs")          # k demos of the pair
    q = mem.query_keys(policy, obs_window)                               # (B, d)
    idx, sim = mem.retrieve(q, top_n=2, tokens=tok)                      # (B, 2), (B, 2)
    chunk = sample_with_prior(policy, plan, mem.values[idx].mean(1), strength=0.6)
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from skillmemo.protocol.episodes import Episode

from .dataset import load_episodes, window_indices
from .model import ChunkPlan, EGTSPolicy

__all__ = ["ActionMemory", "RetrievalSampler", "retrieved_tensor", "sample_with_prior", "interpolate_nearest"]

KEYS = ("latent", "obs", "goal")


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-8)


@torch.no_grad()
def obs_keys(policy: EGTSPolicy, obs_window: np.ndarray, dims: Sequence[int] | None = None) -> np.ndarray:
    """The fixed key of an observation window (B, To, D_obs): its last step, normalised by the
    policy's observation normaliser: a unit vector (B, D_obs) ("obs"), or, with ``dims``, the raw
    normalised values of those dims (B, len(dims)) ("goal")."""
    o = torch.from_numpy(np.asarray(obs_window, np.float32)[:, -1])  # (B, D_obs)
    x = policy.encoder.obs_norm.normalize(o).numpy()
    return _unit(x) if dims is None else np.ascontiguousarray(x[:, list(dims)])


def similarity(q: np.ndarray, keys: np.ndarray, metric: str) -> np.ndarray:
    """(B, M) similarities: cosine of unit vectors, or exp(-L2 distance) ("l2")."""
    if metric == "cosine":
        return q @ keys.T
    d2 = (q * q).sum(1)[:, None] - 2 * q @ keys.T + (keys * keys).sum(1)[None]  # (B, M)
    return np.exp(-np.sqrt(np.maximum(d2, 0.0))).astype(np.float32)


@dataclass
class ActionMemory:
    """A bank of (key, normalised action chunk) entries with task provenance; exact cosine search."""

    key: str
    keys: np.ndarray  # (M, d) unit vectors
    values: np.ndarray  # (M, H, D_act) normalised actions
    tokens: np.ndarray  # (M, K) task tokens of each entry's demo
    episode: np.ndarray  # (M,) index of the entry's demo in the episodes it was built from
    dims: tuple | None = None  # observation dims of a "goal" key

    def __post_init__(self):
        if self.key not in KEYS:
            raise ValueError(f"ActionMemory.key={self.key!r} must be one of {KEYS}")
        if (self.key == "goal") != (self.dims is not None and len(self.dims) > 0):
            raise ValueError(f"ActionMemory.dims={self.dims!r}: a 'goal' key needs dims, the others take none")
        m = len(self.keys)
        if not (len(self.values) == len(self.tokens) == len(self.episode) == m):
            raise ValueError(f"ActionMemory arrays disagree in length: keys {m}, values {len(self.values)}, "
                             f"tokens {len(self.tokens)}, episode {len(self.episode)}")

    def __len__(self) -> int:
        return int(len(self.keys))

    @classmethod
    @torch.no_grad()
    def from_episodes(cls, policy: EGTSPolicy, episodes: "str | Sequence[Episode]", key: str = "latent",
                      stride: int = 1, batch: int = 1024, dims: Sequence[int] | None = None) -> "ActionMemory":
        """One entry per demo step t (every ``stride``-th): key of the window ending at t, value
        a_t .. a_{t+H-1} normalised (indices past the end repeat the last action)."""
        if key not in KEYS:
            raise ValueError(f"key={key!r} must be one of {KEYS}")
        if stride < 1:
            raise ValueError(f"stride={stride} must be >= 1")
        eps = load_episodes(episodes)
        cfg = policy.cfg
        if key == "goal" and (not dims or min(dims) < 0 or max(dims) >= cfg.obs_dim):
            raise ValueError(f"dims={dims!r}: a 'goal' key needs observation dims in [0, {cfg.obs_dim})")
        dims = tuple(int(i) for i in dims) if key == "goal" else None
        d = {"latent": cfg.latent_dim, "obs": cfg.obs_dim}.get(key, len(dims or ()))
        keys, vals, toks, epi = [np.zeros((0, d), np.float32)], [np.zeros((0, cfg.horizon, cfg.action_dim), np.float32)], \
            [np.zeros((0, len(cfg.task_vocab)), np.int64)], [np.zeros(0, np.int64)]
        for i, e in enumerate(eps):
            T = len(e)
            t = np.arange(0, T, stride)
            o_idx, a_idx = window_indices(T, t, cfg.obs_steps, cfg.horizon)  # (n, To), (n, H)
            obs = np.asarray(e.obs, np.float32)[o_idx]  # (n, To, D_obs)
            tok = np.repeat(np.asarray(e.task_tokens, np.int64)[None], len(t), 0)  # (n, K)
            keys.append(cls._keys(policy, key, obs, tok, batch, dims))
            act = torch.from_numpy(np.asarray(e.action, np.float32)[a_idx])  # (n, H, D_act)
            vals.append(policy.action_norm.normalize(act).numpy())
            toks.append(tok)
            epi.append(np.full(len(t), i))
        return cls(key, np.concatenate(keys), np.concatenate(vals), np.concatenate(toks), np.concatenate(epi), dims)

    @staticmethod
    @torch.no_grad()
    def _keys(policy: EGTSPolicy, key: str, obs: np.ndarray, tok: np.ndarray, batch: int = 1024,
              dims: Sequence[int] | None = None) -> np.ndarray:
        if key in ("obs", "goal"):
            return obs_keys(policy, obs, dims if key == "goal" else None)
        out = [policy.encode(torch.from_numpy(obs[s: s + batch]), torch.from_numpy(tok[s: s + batch])).numpy()
               for s in range(0, len(obs), batch)]  # (b, d) each
        return _unit(np.concatenate(out)) if out else np.zeros((0, policy.cfg.latent_dim), np.float32)

    def extend(self, other: "ActionMemory") -> "ActionMemory":
        """This memory with ``other``'s entries appended (same key space); ``other``'s episode indices
        are shifted past this memory's, so an entry still names the episode it came from.

        Example (a lifelong memory that grows by the robot's own successful episodes)::

            mem = mem.extend(ActionMemory.from_episodes(policy, [episode], key=mem.key, dims=mem.dims))
        """
        if other.key != self.key or other.dims != self.dims or other.keys.shape[1:] != self.keys.shape[1:] \
                or other.values.shape[1:] != self.values.shape[1:]:
            raise ValueError(f"ActionMemory.extend: key space {other.key!r} dims {other.dims} keys {other.keys.shape[1:]} "
                             f"values {other.values.shape[1:]} does not match {self.key!r} dims {self.dims} "
                             f"keys {self.keys.shape[1:]} values {self.values.shape[1:]}")
        shift = int(self.episode.max()) + 1 if len(self) else 0
        return ActionMemory(self.key, np.concatenate([self.keys, other.keys]), np.concatenate([self.values, other.values]),
                            np.concatenate([self.tokens, other.tokens]), np.concatenate([self.episode, other.episode + shift]),
                            self.dims)

    def query_keys(self, policy: EGTSPolicy, obs_window: np.ndarray, tokens: np.ndarray) -> np.ndarray:
        """Keys (B, d) of query windows (B, To, D_obs) with tokens (B, K), in this memory's key space."""
        return self._keys(policy, self.key, np.asarray(obs_window, np.float32), np.asarray(tokens, np.int64), dims=self.dims)

    def retrieve(self, q: np.ndarray, top_n: int, tokens: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Top-``top_n`` entries by similarity (cosine, or exp(-L2) for a "goal" key) for queries q (B, d):
        indices and similarities (B, n).

        ``tokens`` (B, K): only entries of the same task are candidates (task-aware retrieval).
        Rows with fewer candidates than ``top_n`` are padded with index -1 and similarity -inf.
        """
        q = np.asarray(q, np.float32)
        if q.ndim != 2 or q.shape[1] != self.keys.shape[1]:
            raise ValueError(f"query shape {q.shape} does not match the memory's keys (M, {self.keys.shape[1]})")
        if top_n < 1:
            raise ValueError(f"top_n={top_n} must be >= 1")
        sim = similarity(q, self.keys, "l2" if self.key == "goal" else "cosine")  # (B, M)
        if tokens is not None:
            tokens = np.asarray(tokens, np.int64)
            same = (tokens[:, None, :] == self.tokens[None]).all(-1)  # (B, M)
            sim = np.where(same, sim, -np.inf)
        n = min(top_n, sim.shape[1])
        idx = np.full((len(q), top_n), -1, np.int64)
        out = np.full((len(q), top_n), -np.inf, np.float32)
        if n:
            part = np.argpartition(-sim, n - 1, axis=1)[:, :n]  # (B, n) unordered
            ps = np.take_along_axis(sim, part, 1)
            order = np.argsort(-ps, axis=1)
            idx[:, :n] = np.take_along_axis(part, order, 1)
            out[:, :n] = np.take_along_axis(ps, order, 1)
        idx[~np.isfinite(out)] = -1
        return idx, out


def retrieved_tensor(values: np.ndarray, idx: np.ndarray, sim: np.ndarray) -> torch.Tensor:
    """The denoiser's retrieval input (B, R, H, D_act + 1): each neighbour's normalised chunk and its
    similarity broadcast over the chunk; a missing neighbour (index -1) is all zeros."""
    b, r = idx.shape
    h, a = values.shape[1], values.shape[2]
    out = np.zeros((b, r, h, a + 1), np.float32)
    ok = idx >= 0  # (B, R)
    out[..., :a][ok] = values[idx[ok]]
    out[..., a][ok] = sim[ok][:, None]
    return torch.from_numpy(out)


@torch.no_grad()
def sample_with_prior(policy: EGTSPolicy, plan: ChunkPlan, prior: torch.Tensor | None, strength: float,
                      generator: torch.Generator | None = None, retrieved: torch.Tensor | None = None,
                      has_prior: torch.Tensor | None = None) -> torch.Tensor:
    """DDIM sampling that starts from a noised prior chunk (SDEdit); returns normalised actions (B, H, D_act).

    ``prior`` (B, H, D_act) normalised; ``has_prior`` (B,) bool marks the rows that have one (the
    others start from pure noise, as the policy alone).  ``strength`` 0 (or ``prior`` None) is
    exactly the policy's own sampling with the same initial noise.  The noise draw is the same
    whatever the prior, so two calls with one generator seed differ only through the prior.
    """
    if not 0.0 <= strength <= 1.0:
        raise ValueError(f"strength={strength} must be in [0, 1]")
    cfg = policy.cfg
    b = plan.h.shape[0]
    w = policy.moe.weights_for(plan.gate)  # (B, H, N)
    noise = torch.randn((b, cfg.horizon, cfg.action_dim), generator=generator)  # (B, H, D_act)
    ks = policy.schedule.ddim_timesteps(cfg.ddim_steps)
    i0 = 0 if (prior is None or strength == 0.0) else min(len(ks) - 1, int(round(strength * len(ks))))
    x = noise
    if i0 > 0:
        start = policy.schedule.add_noise(prior, noise, torch.full((b,), ks[i0], dtype=torch.long))  # (B, H, D_act)
        keep = torch.ones(b, dtype=torch.bool) if has_prior is None else has_prior
        x = torch.where(keep[:, None, None], start, noise)
        # rows without a prior must walk the full schedule: run them apart
        if not bool(keep.all()):
            own = _ddim(policy, noise[~keep], plan, w, ks, 0, retrieved, ~keep)
            out = torch.empty_like(noise)
            out[~keep] = own
            out[keep] = _ddim(policy, x[keep], plan, w, ks, i0, retrieved, keep)
            return out
    return _ddim(policy, x, plan, w, ks, i0, retrieved, None)


def _ddim(policy: EGTSPolicy, x: torch.Tensor, plan: ChunkPlan, w: torch.Tensor, ks: list[int], i0: int,
          retrieved: torch.Tensor | None, rows: torch.Tensor | None) -> torch.Tensor:
    cond, ww = (plan.cond, w) if rows is None else (plan.cond[rows], w[rows])
    ret = retrieved if (retrieved is None or rows is None) else retrieved[rows]
    b = x.shape[0]
    for i in range(i0, len(ks)):
        k = ks[i]
        k_prev = ks[i + 1] if i + 1 < len(ks) else -1
        out = policy.denoiser(x, torch.full((b,), k, dtype=torch.long), cond, ww, ret)  # (b, H, D_act)
        x = policy.schedule.ddim_step(x, out, k, k_prev)
    return x  # (b, H, D_act) normalised


def interpolate_nearest(chunk: torch.Tensor, nearest: torch.Tensor, sim: torch.Tensor, sharpness: float) -> torch.Tensor:
    """REGENT's interpolation: ``w * nearest + (1 - w) * chunk`` with ``w = exp(-sharpness * (1 - sim))``
    per row (0 where there is no neighbour, sim = -inf): sharpness 0 replays the neighbour, a large
    one keeps the chunk unless the neighbour is a near match.  chunk, nearest (B, H, D_act); sim (B,)."""
    if sharpness < 0:
        raise ValueError(f"interpolate_nearest sharpness={sharpness} must be >= 0")
    w = torch.where(torch.isfinite(sim), torch.exp(-sharpness * (1.0 - sim.clamp(max=1.0))), torch.zeros_like(sim))  # (B,)
    return w[:, None, None] * nearest + (1.0 - w[:, None, None]) * chunk


class RetrievalSampler:
    """Training-time retrieval for ``ModelConfig.retrieval_cond`` = R (REGENT-style).

    For every training sample (episode e, step t) and every OTHER episode e' of the same task
    tokens, the nearest step of e' by the fixed "obs" key (cosine), or the "goal" key of ``dims``
    (exp(-L2)), is precomputed.  A batch then
    draws, per sample, a pool of kk other episodes (kk uniform from ``pool_sizes``, as a memory
    holding kk demos of the task would) and conditions on the R nearest of their steps; with
    probability ``drop`` a sample gets no retrieval (all zeros), so the policy also acts with an
    empty memory.  ``neighbours="random"`` is the control that says whether retrieval matters: each
    pool episode gives a uniformly random step of its own instead of its nearest (with that step's
    true similarity), so the denoiser sees chunks of the same task that match nothing.
    """

    def __init__(self, policy: EGTSPolicy, dataset, r: int, pool_sizes: Sequence[int] = (1, 3, 10), drop: float = 0.2,
                 dims: Sequence[int] | None = None, neighbours: str = "nearest"):
        if r < 1:
            raise ValueError(f"RetrievalSampler r={r} must be >= 1")
        if not 0.0 <= drop <= 1.0:
            raise ValueError(f"RetrievalSampler drop={drop} must be in [0, 1]")
        if not pool_sizes or min(pool_sizes) < 1:
            raise ValueError(f"RetrievalSampler pool_sizes={tuple(pool_sizes)} must be non-empty and >= 1")
        if neighbours not in ("nearest", "random"):
            raise ValueError(f"RetrievalSampler neighbours={neighbours!r} must be 'nearest' or 'random'")
        self.r, self.pool_sizes, self.drop, self.neighbours = r, tuple(int(p) for p in pool_sizes), drop, neighbours
        ds = dataset
        last = ds.obs[ds.obs_idx[:, -1]]  # (n, D_obs) the current observation of each sample
        with torch.no_grad():
            keys = obs_keys(policy, last[:, None], dims or None)  # (n, d)
            self.values = policy.action_norm.normalize(torch.from_numpy(ds.action[ds.act_idx])).numpy()  # (n, H, D_act)
        metric = "l2" if dims else "cosine"
        self.keys, self.metric = keys, metric
        ep_tok = ds.tokens  # (E, K)
        groups: dict[tuple, list[int]] = {}
        for e, t in enumerate(map(tuple, ep_tok.tolist())):
            groups.setdefault(t, []).append(e)
        e_max = max(len(g) for g in groups.values())
        n = len(ds)
        self.nn_idx = np.full((n, e_max), -1, np.int64)  # nearest sample in the j-th episode of the group
        self.nn_sim = np.full((n, e_max), -np.inf, np.float32)
        self.group_rows: list[list[np.ndarray]] = []
        self.group_of = np.zeros(n, np.int64)
        for g in groups.values():
            rows = [np.flatnonzero(ds.ep_idx == e) for e in g]
            self.group_of[np.concatenate(rows)] = len(self.group_rows)
            self.group_rows.append(rows)
            for j, (e, r_j) in enumerate(zip(g, rows)):
                s = similarity(keys[np.concatenate(rows)], keys[r_j], metric)  # (n_g, T_j)
                best = s.argmax(1)
                all_rows = np.concatenate(rows)
                own = ds.ep_idx[all_rows] == e
                self.nn_idx[all_rows[~own], j] = r_j[best[~own]]
                self.nn_sim[all_rows[~own], j] = s[np.arange(len(all_rows)), best][~own]

    def batch(self, idx: np.ndarray, rng: np.random.Generator) -> torch.Tensor:
        """(B, R, H, D_act + 1) retrieval inputs for samples ``idx`` (B,)."""
        b = len(idx)
        out_idx = np.full((b, self.r), -1, np.int64)
        out_sim = np.full((b, self.r), -np.inf, np.float32)
        for i, s in enumerate(idx):
            if rng.random() < self.drop:
                continue
            cand = np.flatnonzero(self.nn_idx[s] >= 0)
            if not len(cand):
                continue
            kk = min(int(rng.choice(self.pool_sizes)), len(cand))
            pool = rng.choice(cand, size=kk, replace=False)
            if self.neighbours == "random":  # one random step of each pool episode, ranked by its true similarity
                rows = self.group_rows[self.group_of[s]]
                picks = np.array([rng.choice(rows[j]) for j in pool])  # (kk,)
                sims = similarity(self.keys[s: s + 1], self.keys[picks], self.metric)[0]  # (kk,)
                o = np.argsort(-sims)[: self.r]
                out_idx[i, : len(o)], out_sim[i, : len(o)] = picks[o], sims[o]
                continue
            order = pool[np.argsort(-self.nn_sim[s, pool])][: self.r]
            out_idx[i, : len(order)] = self.nn_idx[s, order]
            out_sim[i, : len(order)] = self.nn_sim[s, order]
        return retrieved_tensor(self.values, out_idx, out_sim)


@dataclass
class Mechanism:
    """How a policy uses an :class:`ActionMemory` for one chunk (``study/research/fewshot.py`` names them).

    ``prior_strength`` > 0: SDEdit from the mean of the top ``top_n`` values; ``task_filter``:
    retrieve only entries of the query's task; ``conditioned``: feed the top ``policy.cfg.retrieval_cond``
    neighbours to a retrieval-conditioned denoiser; ``interp_sharpness`` >= 0: interpolate the chunk
    toward the nearest neighbour's by ``exp(-interp_sharpness * (1 - sim))`` (None = off).
    """

    prior_strength: float = 0.0
    top_n: int = 4
    task_filter: bool = False
    conditioned: bool = False
    interp_sharpness: float | None = None

    @torch.no_grad()
    def chunk(self, policy: EGTSPolicy, memory: ActionMemory | None, obs: np.ndarray, tokens: np.ndarray,
              generator: torch.Generator | None = None, stats: dict | None = None) -> torch.Tensor:
        """Normalised action chunks (B, H, D_act) for observation windows (B, To, D_obs), tokens (B, K).
        ``stats``, if given, receives ``"similarity"`` (B,): the top-1 similarity (NaN without memory),
        and ``"index"`` (B,): the top-1 entry (-1 for none; absent without memory)."""
        plan = policy.plan(torch.from_numpy(np.asarray(obs, np.float32)), torch.from_numpy(np.asarray(tokens, np.int64)))
        prior = retrieved = has = None
        idx = sim = None
        if memory is not None and len(memory):
            n = max(self.top_n, policy.cfg.retrieval_cond if self.conditioned else 1)
            idx, sim = memory.retrieve(memory.query_keys(policy, obs, tokens), n, tokens if self.task_filter else None)
            if stats is not None:
                stats["similarity"] = np.where(np.isfinite(sim[:, 0]), sim[:, 0], np.nan)
                stats["index"] = idx[:, 0].copy()
            if self.prior_strength > 0:
                ok = idx[:, : self.top_n] >= 0  # (B, n)
                vals = memory.values[np.maximum(idx[:, : self.top_n], 0)] * ok[..., None, None]  # (B, n, H, D_act)
                cnt = np.maximum(ok.sum(1), 1)[:, None, None]
                prior = torch.from_numpy((vals.sum(1) / cnt).astype(np.float32))  # (B, H, D_act)
                has = torch.from_numpy(ok.any(1))
            if self.conditioned:
                r = policy.cfg.retrieval_cond
                retrieved = retrieved_tensor(memory.values, idx[:, :r], sim[:, :r])  # (B, R, H, D_act + 1)
        if self.conditioned and policy.cfg.retrieval_cond == 0:
            raise ValueError("Mechanism.conditioned needs a policy with ModelConfig.retrieval_cond > 0")
        x = sample_with_prior(policy, plan, prior, self.prior_strength, generator, retrieved, has)  # (B, H, D_act)
        if self.interp_sharpness is not None and idx is not None:
            ok = idx[:, 0] >= 0
            nearest = torch.from_numpy(memory.values[np.maximum(idx[:, 0], 0)])  # (B, H, D_act)
            s = torch.from_numpy(np.where(ok, sim[:, 0], -np.inf).astype(np.float32))
            x = interpolate_nearest(x, nearest, s, self.interp_sharpness)
        return x


class FewShotPolicy:
    """A closed-loop policy (``reset(task, task_tokens)`` / ``act(obs)``) using an in-process action
    memory through a :class:`Mechanism`; replans every Ta steps.  The sampling noise of an episode
    is seeded from ``seed``, the task tokens and its first observation, so two mechanisms meet the
    same noise on the same layout."""

    def __init__(self, policy: EGTSPolicy, memory: ActionMemory | None, mechanism: Mechanism, seed: int = 0,
                 action_steps: int = 0):
        self.policy, self.memory, self.mech, self.seed = policy.eval(), memory, mechanism, seed
        self.ta = action_steps or policy.cfg.action_steps
        self.similarities = []
        self.top1 = []  # the top-1 entry of every chunk planned since construction (-1: none or no memory)
        self.reset("", np.zeros(len(policy.cfg.task_vocab), np.int64))

    def reset(self, task: str, task_tokens: np.ndarray) -> None:
        self.task, self.tokens = task, self.policy.check_task(task, task_tokens).reshape(1, -1)  # (1, K)
        self._hist: list[np.ndarray] = []
        self._queue: list[np.ndarray] = []
        self._gen: torch.Generator | None = None
        self._chunk, self._last_sim, self._chunk_ms = -1, float("nan"), float("nan")

    def telemetry(self) -> dict:
        """Per-step telemetry in the runtime policy's vocabulary (``sim_bridge.evaluate`` counts a
        chunk once): chunk index, memory status ("ok" when a memory was consulted, else "off"), the
        top-1 similarity and the chunk's planning time in ms."""
        on = self.memory is not None and len(self.memory) > 0
        return {"chunk": self._chunk, "memory_status": "ok" if on else "off", "memory_used": on,
                "similarity": self._last_sim, "chunk_ms": self._chunk_ms}

    similarities: list  # top-1 similarity of every chunk planned since construction (NaN without memory)

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, np.float32).reshape(-1)
        if self._gen is None:
            mix = int(np.frombuffer(obs.tobytes(), np.uint32).astype(np.uint64).sum() % (2**31))
            self._gen = torch.Generator().manual_seed(int(self.seed * 1_000_003 + self.tokens.sum() * 7919 + mix) % (2**62))
        self._hist.append(obs)
        if not self._queue:
            to = self.policy.cfg.obs_steps
            win = [self._hist[max(0, len(self._hist) - to + i)] for i in range(to)]
            st: dict = {}
            t0 = time.perf_counter()
            x = self.mech.chunk(self.policy, self.memory, np.stack(win)[None], self.tokens, self._gen, st)  # (1, H, D_act)
            self._chunk_ms = (time.perf_counter() - t0) * 1e3
            self._chunk += 1
            self._last_sim = float(st.get("similarity", [np.nan])[0])
            self.similarities.append(self._last_sim)
            self.top1.append(int(st.get("index", [-1])[0]))
            a = self.policy.action_norm.unnormalize(x)[0, : self.ta].numpy()  # (Ta, D_act)
            self._queue = list(a)
        return self._queue.pop(0)
