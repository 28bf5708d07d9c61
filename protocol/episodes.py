"""Demonstration episodes and their recording format (MCAP), shared by sim_bridge and policy_client.

An episode is the time-aligned record a policy learns from::

    t:        0      1      2     ...   T-1
    obs[t]    o0     o1     o2          o_{T-1}      observed before acting at step t
    action[t] a0     a1     a2          a_{T-1}      commanded after obs[t]

Tasks are carried both as a string ("put strawberry in bowl") and as *task tokens*: a small
int vector, one token per slot of the instruction (for sim_bridge: [object, receptacle]).  A
policy that embeds each slot separately can represent an unseen combination of known slots,
which is what compositional generalisation needs; a single task id could not.

numpy only; no torch, no pybullet.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

RECORDING_FORMAT = "skillmemo.episode"
RECORDING_VERSION = 1


@dataclass
class Episode:
    obs: np.ndarray  # (T, D_obs) float32
    action: np.ndarray  # (T, D_act) float32
    task: str
    task_tokens: np.ndarray  # (K,) int64
    success: bool
    timestamps: np.ndarray  # (T,) float64, seconds since the episode started
    episode_id: str = ""
    meta: dict[str, Any] = field(default_factory=dict)  # JSON-serialisable: seed, env, obs/action names, control_hz

    def __post_init__(self):
        self.obs = np.asarray(self.obs, dtype=np.float32)
        self.action = np.asarray(self.action, dtype=np.float32)
        self.task_tokens = np.asarray(self.task_tokens, dtype=np.int64).reshape(-1)
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        if self.obs.ndim != 2 or self.action.ndim != 2:
            raise ValueError(f"episode obs {self.obs.shape} and action {self.action.shape} must be 2-D (T, D)")
        T = self.obs.shape[0]
        if self.action.shape[0] != T or self.timestamps.shape[0] != T:
            raise ValueError(
                f"episode length mismatch: obs {T}, action {self.action.shape[0]}, timestamps {self.timestamps.shape[0]}"
            )
        if not (np.isfinite(self.obs).all() and np.isfinite(self.action).all()):
            raise ValueError(f"episode {self.episode_id!r} has NaN or Inf in obs or action")

    def __len__(self) -> int:
        return int(self.obs.shape[0])
