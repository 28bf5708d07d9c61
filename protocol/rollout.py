"""The one rollout loop: a :class:`Policy` in a :class:`ManipulationEnv`, recorded as an :class:`Episode`.

numpy only.  Evaluation, collection, the study and users' own scripts all run episodes through
:func:`run_episode`; the contracts it relies on are in :mod:`skillmemo.protocol.contracts`.

Recorded timeline (T = number of control steps taken)::

    obs[t]      observation the policy saw before its t-th action (obs[0] = reset observation)
    action[t]   the (action_dim,) action it returned, as sent to env.step
    t_k         k / control_hz seconds since the episode started
    meta["telemetry"][t]  policy.telemetry() right after act(obs[t])  (only if the policy has any;
                          strict JSON: arrays as lists, NaN as null)

**Success** is the task's success predicate *when the episode ended*: ``StepResult.success`` of
the last step taken, whether the environment said ``done`` or ``max_steps`` cut the episode.
It is not "held at any step": an object that touches the goal and falls off again is a failure.
The tabletop ends an episode as soon as its predicate has held for ``success_hold_steps``
consecutive steps, so a tabletop success always ends the episode with the predicate holding;
the two readings differ only for an episode whose predicate held for fewer steps than that and
then stopped holding, which this loop counts as a failure, as both loops it replaced did (they
scored the last step), so the tabletop's results are unchanged (tests/sim_bridge/test_expert.py
checks it on the expert's episodes).

Example (runs as is)::

    import numpy as np
    from skillmemo.protocol.contracts import StepResult
    from skillmemo.protocol.rollout import run_episode

    class Line:  # a 1-D point that must reach x >= 1
        obs_dim, action_dim, control_hz, max_steps, task = 1, 1, 10.0, 20, "reach"
        task_tokens = np.zeros(1, np.int64)
        def reset(self, seed=None, options=None):
            self.x = 0.0; return np.array([self.x], np.float32)
        def step(self, a):
            self.x += float(a[0]); ok = self.x >= 1.0
            return StepResult(np.array([self.x], np.float32), ok, ok)
        def close(self): pass

    class Push:
        def reset(self, task, task_tokens): pass
        def act(self, obs): return np.array([0.3], np.float32)

    r = run_episode(Line(), Push(), seed=0)
    assert r.success and r.steps == 4 and r.episode.timestamps[-1] == 0.3
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from .contracts import Policy, env_config, env_names, policy_telemetry
from .episodes import Episode, jsonable


@dataclass
class RolloutResult:
    episode: Episode  # the recorded episode (obs, action, timestamps, task, success, meta)
    success: bool  # the success predicate when the episode ended (see the module docstring)
    steps: int  # control steps taken, T
    wall_time: float  # s, reset to end_episode included
    telemetry: list[dict] = field(default_factory=list)  # per step, strict JSON; [] for a policy without any
    end: Any = None  # what policy.end_episode(success) returned, if the policy has it


def telemetry_jsonable(v: Any) -> Any:
    """Telemetry as strict JSON: arrays to lists, numpy scalars to Python, NaN/Inf to None."""
    return jsonable(v, strict=True)


def episode_from_rollout(obs, actions, *, control_hz: float, task: str, task_tokens, success: bool,
                         episode_id: str = "", meta: dict[str, Any] | None = None) -> Episode:
    """An :class:`Episode` from per-step observations (T, D_obs) and actions (T, D_act) recorded at
    ``control_hz``: step k gets the timestamp ``k / control_hz`` seconds.  ``meta`` is kept as given
    (the same dict object, so a caller may still add to it)."""
    hz = float(control_hz)
    if not (np.isfinite(hz) and hz > 0):
        raise ValueError(f"control_hz={control_hz!r} must be a positive finite number")
    obs = np.asarray(obs, dtype=np.float32)  # (T, D_obs)
    actions = np.asarray(actions, dtype=np.float32)  # (T, D_act)
    if obs.ndim != 2 or actions.ndim != 2 or obs.shape[0] != actions.shape[0]:
        raise ValueError(f"obs {obs.shape} and actions {actions.shape} must be (T, D_obs) and (T, D_act) with the same T")
    T = obs.shape[0]
    return Episode(obs=obs, action=actions, task=str(task), task_tokens=task_tokens, success=bool(success),
                   timestamps=np.arange(T, dtype=np.float64) / hz, episode_id=episode_id,
                   meta={} if meta is None else meta)


def run_episode(env, policy: Policy, seed: int | None = None, *, options: Mapping[str, Any] | None = None,
                max_steps: int | None = None, policy_name: str = "", on_step: Callable[..., Any] | None = None,
                episode_id: str | None = None, end_episode: bool = True,
                perturb: Callable[[np.ndarray], np.ndarray] | None = None) -> RolloutResult:
    """Reset ``env`` with ``seed`` (and ``options``, only if given), run ``policy`` until the
    environment says done or ``max_steps`` (default ``env.max_steps``) steps were taken.

    ``on_step(k, obs, action, telemetry, step_result)`` is called after every step.  When the
    policy has ``end_episode(success)`` (lifelong memory insert and outcome feedback on the policy
    side) it is called after the last step, unless ``end_episode=False``.

    Episode metadata: ``seed``, ``env`` (class name), ``env_config``, ``control_hz``,
    ``obs_names`` / ``action_names`` (when the env has them), ``policy``, ``task_short``
    (``env.task_spec.short`` when the env has a task spec, else ``env.task``), ``wall_time``, and
    ``telemetry`` / ``end_episode`` when there are any.

    ``perturb`` (DART-style demonstrations): the env executes ``perturb(action)`` while the
    episode records the policy's own ``action`` as the label of the state, so a demonstrator's
    clean corrections are recorded from the states that noisy execution visits.
    """
    limit = max_steps if max_steps is not None else getattr(env, "max_steps", None)
    if limit is not None and int(limit) < 1:
        raise ValueError(f"max_steps={limit!r} must be >= 1")
    obs_names, action_names = env_names(env, "obs"), env_names(env, "action")
    t0 = time.perf_counter()
    obs = env.reset(seed) if options is None else env.reset(seed, options=options)
    policy.reset(env.task, env.task_tokens)
    obs_l, act_l, tel_l = [], [], []
    success = False
    k = 0
    while limit is None or k < limit:
        a = np.asarray(policy.act(obs), dtype=np.float32).reshape(-1)  # (action_dim,)
        tel = policy_telemetry(policy)
        res = env.step(a if perturb is None else np.asarray(perturb(a), dtype=np.float32).reshape(a.shape))
        obs_l.append(obs)
        act_l.append(a)
        if tel:
            tel_l.append(telemetry_jsonable(tel))
        if on_step is not None:
            on_step(k, obs, a, tel, res)
        obs = res.obs
        success = res.success
        k += 1
        if res.done:
            break
    end = policy.end_episode(bool(success)) if end_episode and hasattr(policy, "end_episode") else None
    wall = time.perf_counter() - t0
    if seed is None:
        seed = getattr(env, "seed", None)  # an env that drew its own seed may say which
    task = getattr(env, "task_spec", None)
    meta: dict[str, Any] = {
        "seed": int(seed) if isinstance(seed, (int, np.integer)) else None,
        "env": type(env).__name__,
        "env_config": env_config(env),
        "control_hz": float(env.control_hz),
    }
    if obs_names is not None:
        meta["obs_names"] = obs_names
    if action_names is not None:
        meta["action_names"] = action_names
    meta.update({"policy": policy_name, "task_short": task.short if task is not None else env.task, "wall_time": wall})
    if tel_l:
        meta["telemetry"] = tel_l
    eid = episode_id or f"{meta['task_short']}/seed{meta['seed']}"
    ep = episode_from_rollout(np.stack(obs_l), np.stack(act_l), control_hz=env.control_hz, task=env.task,
                              task_tokens=env.task_tokens, success=bool(success), episode_id=eid, meta=meta)
    if end is not None:
        meta["end_episode"] = telemetry_jsonable(end)
    return RolloutResult(ep, bool(success), k, wall, tel_l, end)
