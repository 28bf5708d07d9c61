"""Run one episode of a :class:`Policy` in an env and record it as an :class:`Episode`.

Recorded timeline (T = number of control steps taken)::

    obs[t]      observation the policy saw before its t-th action (obs[0] = reset observation)
    action[t]   the (5,) action it returned, as sent to env.step
    t_k         k / control_hz seconds since the episode started
    meta["telemetry"][t]  policy.telemetry() right after act(obs[t])  (only if the policy has any;
                          strict JSON: arrays as lists, NaN as null)
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from skillmemo.protocol.episodes import Episode

from .env import ACTION_NAMES, OBS_NAMES
from .policy_api import Policy, policy_telemetry


@dataclass
class RolloutResult:
    episode: Episode
    success: bool
    steps: int
    wall_time: float  # s
    telemetry: list[dict] = field(default_factory=list)
    end: Any = None  # what policy.end_episode(success) returned, if the policy has it


def _tel_jsonable(v):
    """Telemetry as strict JSON: arrays to lists, numpy scalars to Python, NaN/Inf to None."""
    if isinstance(v, dict):
        return {str(k): _tel_jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_tel_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _tel_jsonable(v.tolist())
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        v = v.item()
    if isinstance(v, float) and not np.isfinite(v):
        return None
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return str(v)


def run_episode(env, policy: Policy, seed: int, *, policy_name: str = "", on_step: Callable[..., Any] | None = None,
                episode_id: str | None = None, end_episode: bool = True) -> RolloutResult:
    """Reset ``env`` with ``seed``, run ``policy`` until done; ``on_step(k, obs, action, telemetry, step_result)``.

    When the policy has ``end_episode(success)`` (lifelong memory insert and outcome feedback on
    the policy side) it is called after the last step, unless ``end_episode=False``.
    """
    t0 = time.perf_counter()
    obs = env.reset(seed)
    policy.reset(env.task, env.task_tokens)
    obs_l, act_l, tel_l = [], [], []
    success = False
    k = 0
    while True:
        a = np.asarray(policy.act(obs), dtype=np.float32).reshape(-1)
        tel = policy_telemetry(policy)
        res = env.step(a)
        obs_l.append(obs)
        act_l.append(a)
        if tel:
            tel_l.append(_tel_jsonable(tel))
        if on_step is not None:
            on_step(k, obs, a, tel, res)
        obs = res.obs
        success = res.success
        k += 1
        if res.done:
            break
    end = policy.end_episode(bool(success)) if end_episode and hasattr(policy, "end_episode") else None
    wall = time.perf_counter() - t0
    task = getattr(env, "task_spec", None)
    meta: dict[str, Any] = {
        "seed": int(seed),
        "env": type(env).__name__,
        "env_config": env.config.to_dict() if hasattr(env, "config") else {},
        "control_hz": float(env.control_hz),
        "obs_names": list(OBS_NAMES),
        "action_names": list(ACTION_NAMES),
        "policy": policy_name,
        "task_short": task.short if task is not None else env.task,
        "wall_time": wall,
    }
    if tel_l:
        meta["telemetry"] = tel_l
    eid = episode_id or f"{meta['task_short']}/seed{seed}"
    ep = Episode(
        obs=np.stack(obs_l), action=np.stack(act_l), task=env.task, task_tokens=env.task_tokens, success=bool(success),
        timestamps=np.arange(k, dtype=np.float64) / float(env.control_hz), episode_id=eid, meta=meta,
    )
    if end is not None:
        meta["end_episode"] = _tel_jsonable(end)
    return RolloutResult(ep, bool(success), k, wall, tel_l, end)
