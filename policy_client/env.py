"""The environment interface a SkillMemo policy runs against (numpy only).

sim_bridge's pybullet tasks implement it; so can a user's own simulator or a real robot driver.

Timeline of one control step at ``control_hz``::

    obs = env.reset(seed)            -> (obs_dim,) float32
    loop:
        action = policy(obs, tokens) -> (action_dim,) float32
        step = env.step(action)      -> StepResult(obs', done, success, info)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


@dataclass
class StepResult:
    obs: np.ndarray  # (obs_dim,) float32, observation after the action was applied
    done: bool  # episode over (success, failure or time limit)
    success: bool  # the task's success predicate holds
    info: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class ManipulationEnv(Protocol):
    obs_dim: int
    action_dim: int
    control_hz: float
    max_steps: int

    @property
    def task(self) -> str:
        """The current instruction, e.g. "put strawberry in bowl"."""

    @property
    def task_tokens(self) -> np.ndarray:
        """(K,) int64 tokens of the current instruction (see protocol/episodes.py)."""

    def reset(self, seed: int | None = None) -> np.ndarray: ...

    def step(self, action: np.ndarray) -> StepResult: ...

    def close(self) -> None: ...
