"""Demonstration dataset: windows of To observations and H actions over :class:`Episode` s.

Window of sample (episode e, step t)::

    obs    o_{t-To+1} ... o_t          (To, D_obs)   indices before 0 repeat o_0
    action a_t ... a_{t+H-1}           (H, D_act)    indices past T-1 repeat a_{T-1}
    tokens the episode's task tokens   (K,)
    task   index of the episode's task string in ``task_names``   (for the PID loss)

The policy predicts the chunk starting at the current step and executes its first Ta actions.
Every step t in [0, T) of every episode is a sample.  Windows are gathered with precomputed
index arrays, so a batch is one numpy fancy-index (no per-sample Python).
"""

from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from skillmemo.protocol.episodes import Episode


def load_episodes(source: str | os.PathLike | Sequence[Episode]) -> list[Episode]:
    """A list of episodes, or a path (file or directory) read with ``protocol.episodes.read_episodes``."""
    if isinstance(source, (str, os.PathLike)):
        from skillmemo.protocol import episodes as ep_mod

        reader = getattr(ep_mod, "read_episodes", None)
        if reader is None:
            raise RuntimeError("skillmemo.protocol.episodes.read_episodes is not available in this install")
        return list(reader(source))
    eps = list(source)
    for e in eps:
        if not isinstance(e, Episode):
            raise TypeError(f"expected Episode, got {type(e).__name__}")
    return eps


def window_indices(T: int, t: np.ndarray, obs_steps: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-episode index arrays: obs (n, To) and action (n, H), clamped to [0, T-1]."""
    o = np.clip(t[:, None] + np.arange(-obs_steps + 1, 1)[None], 0, T - 1)  # (n, To)
    a = np.clip(t[:, None] + np.arange(horizon)[None], 0, T - 1)  # (n, H)
    return o, a


def trainable_starts(episode: Episode, horizon: int) -> np.ndarray:
    """Window start steps of ``episode`` to train on: every step, except those whose ``horizon``
    actions overlap a recovery detour (``meta["detour"] = [start, end)``, recorded by
    ``sim_bridge.collect``): the policy learns the recovery from the states a detour leaves, never
    the detour nor a chunk that foresees it."""
    T = len(episode)
    t = np.arange(T)
    span = episode.meta.get("detour")
    if span:
        d0, d1 = int(span[0]), int(span[1])
        t = t[(t + horizon - 1 < d0) | (t >= d1)]
    return t


class EpisodeDataset:
    """Windows over a list of episodes (also usable as a torch ``Dataset``: len and getitem)."""

    def __init__(
        self,
        episodes: str | os.PathLike | Sequence[Episode],
        obs_steps: int = 2,
        horizon: int = 16,
        only_successful: bool = False,
        task_names: Sequence[str] | None = None,
    ):
        eps = load_episodes(episodes)
        if only_successful:
            eps = [e for e in eps if e.success]
        if not eps:
            raise ValueError("EpisodeDataset needs at least one episode")
        self.episodes = eps
        self.obs_steps, self.horizon = obs_steps, horizon
        d_obs, d_act, k = eps[0].obs.shape[1], eps[0].action.shape[1], eps[0].task_tokens.shape[0]
        for e in eps:
            if e.obs.shape[1] != d_obs or e.action.shape[1] != d_act or e.task_tokens.shape[0] != k:
                raise ValueError(
                    f"episode {e.episode_id!r}: obs {e.obs.shape[1]}, action {e.action.shape[1]}, tokens "
                    f"{e.task_tokens.shape[0]} differ from the first episode's ({d_obs}, {d_act}, {k})"
                )
        self.obs_dim, self.action_dim, self.n_slots = d_obs, d_act, k
        self.task_names = list(task_names) if task_names is not None else sorted({e.task for e in eps})
        task_index = {n: i for i, n in enumerate(self.task_names)}
        missing = {e.task for e in eps} - set(task_index)
        if missing:
            raise ValueError(f"tasks {sorted(missing)} not in task_names")

        self.obs = np.concatenate([e.obs for e in eps])  # (sum T, D_obs)
        self.action = np.concatenate([e.action for e in eps])  # (sum T, D_act)
        obs_idx, act_idx, ep_idx = [], [], []
        start = 0
        for i, e in enumerate(eps):
            T = len(e)
            t = trainable_starts(e, horizon)  # (n_i,)
            o, a = window_indices(T, t, obs_steps, horizon)
            obs_idx.append(o + start)
            act_idx.append(a + start)
            ep_idx.append(np.full(len(t), i))
            start += T
        self.obs_idx = np.concatenate(obs_idx)  # (n, To)
        self.act_idx = np.concatenate(act_idx)  # (n, H)
        self.ep_idx = np.concatenate(ep_idx)  # (n,)
        self.tokens = np.stack([e.task_tokens for e in eps])  # (E, K)
        self.task_tokens = task_token_map(eps)  # task name -> its tokens, as the demos numbered them
        self.task_ids = np.array([task_index[e.task] for e in eps], dtype=np.int64)  # (E,)

    def __len__(self) -> int:
        return int(self.obs_idx.shape[0])

    @property
    def n_tasks(self) -> int:
        return len(self.task_names)

    def task_vocab(self) -> tuple[int, ...]:
        """Smallest per-slot vocabulary sizes that hold every token seen (max + 1)."""
        return tuple(int(v) + 1 for v in self.tokens.max(0))

    def batch(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        idx = np.asarray(idx)
        e = self.ep_idx[idx]
        return {
            "obs": self.obs[self.obs_idx[idx]],  # (B, To, D_obs)
            "action": self.action[self.act_idx[idx]],  # (B, H, D_act)
            "tokens": self.tokens[e],  # (B, K)
            "task": self.task_ids[e],  # (B,)
        }

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        b = self.batch(np.array([i]))
        return {k: v[0] for k, v in b.items()}


def task_token_map(episodes: Sequence[Episode]) -> dict[str, tuple[int, ...]]:
    """``{task name: its (K,) tokens}`` over ``episodes``; a task recorded with two different
    token vectors is refused by name (its demos came from envs that number tasks differently)."""
    out: dict[str, tuple[int, ...]] = {}
    for e in episodes:
        tok = tuple(int(v) for v in np.asarray(e.task_tokens).reshape(-1))
        seen = out.setdefault(e.task, tok)
        if seen != tok:
            raise ValueError(f"task {e.task!r} has tokens {list(seen)} in one demo and {list(tok)} in episode "
                             f"{e.episode_id!r}: the demos were recorded by environments that number their tasks differently")
    return out
