"""A generic control loop: any :class:`~skillmemo.policy_client.env.ManipulationEnv` with any policy.

::

    obs = env.reset(seed); policy.reset(env.task, env.task_tokens)
    repeat until done or max_steps:
        action = policy.act(obs); tel = policy.telemetry() (if any)
        obs, done, success = env.step(action)
    policy.end_episode(success) (if the policy has it: lifelong insert + outcome feedback)

sim_bridge's evaluation harness runs its own loop of the same shape; this one is for users'
environments and for tests.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .env import ManipulationEnv


@dataclass
class RolloutResult:
    success: bool
    steps: int
    seconds: float
    obs: np.ndarray  # (T, D_obs) observations the policy acted on
    actions: np.ndarray  # (T, D_act)
    telemetry: list[dict] = field(default_factory=list)
    end: dict | None = None  # what policy.end_episode returned


def rollout(env: ManipulationEnv, policy, seed: int | None = None, max_steps: int | None = None, end_episode: bool = True) -> RolloutResult:
    t0 = time.perf_counter()
    obs = env.reset(seed)
    policy.reset(env.task, env.task_tokens)
    limit = max_steps if max_steps is not None else env.max_steps
    obs_log, act_log, tel_log = [], [], []
    success = False
    tel_fn = getattr(policy, "telemetry", None)
    for _ in range(limit):
        action = np.asarray(policy.act(obs), dtype=np.float32)
        obs_log.append(np.asarray(obs, dtype=np.float32))
        act_log.append(action)
        if tel_fn is not None:
            tel_log.append(tel_fn())
        res = env.step(action)
        obs, success = res.obs, bool(res.success)
        if res.done:
            break
    end = None
    if end_episode and hasattr(policy, "end_episode"):
        end = policy.end_episode(success)
    return RolloutResult(
        success=success,
        steps=len(act_log),
        seconds=time.perf_counter() - t0,
        obs=np.stack(obs_log) if obs_log else np.zeros((0, env.obs_dim), np.float32),
        actions=np.stack(act_log) if act_log else np.zeros((0, env.action_dim), np.float32),
        telemetry=tel_log,
        end=end,
    )
