"""Any Gymnasium environment behind SkillMemo's env contract (``skillmemo.protocol.contracts``).

A lab's benchmark is often a Gymnasium env (or wraps one, as Meta-World does). This adapter makes
one or several of them a :class:`~skillmemo.protocol.contracts.MultiTaskEnv`, so the whole door
works with no other glue: ``skillmemo-sim collect / eval --env-factory gymnasium_env:make_env``,
``skillmemo-policy train``, ``skillmemo-study memory-check``.

What it maps, and what you choose:

- **Tasks and tokens.** ``tasks`` maps a task name to a Gymnasium id (one env per task, as
  Meta-World's MT benchmarks do). Task k of the sorted names gets the one-slot token ``[k]``: a
  benchmark with one token per task. The checkpoint records this map, and a policy refuses an env
  that numbers a task differently.
- **Layouts.** ``reset(seed, options)`` passes both to Gymnasium's ``reset(seed=, options=)``.
  An env whose layout is not drawn from the seed (a recorded scene, a Meta-World task object)
  takes it through ``options``; keys not in ``option_keys`` are refused, as the contract asks.
- **Success.** ``success="terminated"`` (the env ends the episode only on success, e.g.
  MountainCar) or ``success="info:<key>"`` (Meta-World puts ``info["success"]``).
- **Time.** ``control_hz`` is the env's ``metadata["render_fps"]`` unless given; ``max_steps``
  is the env's own limit unless given.

Example (runs as is with gymnasium installed)::

    env = make_env(tasks={"climb": "MountainCarContinuous-v0"}, max_steps=300)
    obs = env.reset(seed=0)
    r = env.step(np.array([1.0], np.float32))
    assert obs.shape == (env.obs_dim,) and env.task_tokens.tolist() == [0] and not r.done
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from skillmemo.protocol.contracts import StepResult


class GymnasiumEnv:
    """One Gymnasium env per task name, behind ``reset(seed, options)`` / ``step(action)``."""

    def __init__(self, tasks: Mapping[str, str], success: str = "terminated", max_steps: int | None = None,
                 control_hz: float | None = None, option_keys: tuple[str, ...] = (), make_kwargs: Mapping[str, Any] | None = None):
        import gymnasium as gym

        if not tasks:
            raise ValueError("GymnasiumEnv: tasks must name at least one {task name: gymnasium id}")
        if success != "terminated" and not success.startswith("info:"):
            raise ValueError(f"GymnasiumEnv: success={success!r} must be 'terminated' or 'info:<key>'")
        self.names = sorted(tasks)
        self.envs = {n: gym.make(tasks[n], **dict(make_kwargs or {})) for n in self.names}
        spaces = {(e.observation_space.shape, e.action_space.shape) for e in self.envs.values()}
        if len(spaces) != 1:
            raise ValueError(f"GymnasiumEnv: the tasks' envs have different observation/action shapes {sorted(spaces)}")
        first = self.envs[self.names[0]]
        for n, e in self.envs.items():
            if not isinstance(e.observation_space, gym.spaces.Box) or not isinstance(e.action_space, gym.spaces.Box):
                raise ValueError(f"GymnasiumEnv: task {n!r} ({tasks[n]}) needs Box observation and action spaces")
        self.obs_dim = int(np.prod(first.observation_space.shape))
        self.action_dim = int(np.prod(first.action_space.shape))
        self.low, self.high = first.action_space.low.reshape(-1), first.action_space.high.reshape(-1)
        limit = first.spec.max_episode_steps if first.spec is not None else None
        self.max_steps = int(max_steps or limit or 1000)
        self.control_hz = float(control_hz or first.metadata.get("render_fps") or 10.0)
        self.success, self.option_keys = success, tuple(option_keys)
        self._k, self._t, self._ready = 0, 0, False

    @property
    def tasks(self) -> list[str]:
        return list(self.names)

    @property
    def task(self) -> str:
        return self.names[self._k]

    @property
    def task_tokens(self) -> np.ndarray:
        return np.array([self._k], np.int64)  # (1,): one token per task

    def set_task(self, task: str) -> None:
        if task not in self.names:
            raise ValueError(f"GymnasiumEnv task {task!r} is not one of {self.names}")
        self._k = self.names.index(task)

    def reset(self, seed: int | None = None, options: Mapping[str, Any] | None = None) -> np.ndarray:
        unknown = sorted(set(options or {}) - set(self.option_keys))
        if unknown:
            raise ValueError(f"GymnasiumEnv.reset options {unknown} are not known; known: {list(self.option_keys)}")
        obs, _ = self.envs[self.task].reset(seed=seed, options=dict(options) if options else None)
        self._t, self._ready = 0, True
        return np.asarray(obs, np.float32).reshape(-1)  # (obs_dim,)

    def step(self, action) -> StepResult:
        if not self._ready:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, np.float32).reshape(-1)
        if a.shape != (self.action_dim,) or not np.isfinite(a).all():
            raise ValueError(f"action must be {self.action_dim} finite numbers, got {np.asarray(action).tolist()}")
        obs, _, terminated, truncated, info = self.envs[self.task].step(np.clip(a, self.low, self.high))
        self._t += 1
        ok = bool(terminated) if self.success == "terminated" else bool(info.get(self.success[5:], False))
        done = ok or bool(terminated) or bool(truncated) or self._t >= self.max_steps
        return StepResult(np.asarray(obs, np.float32).reshape(-1), done, ok, {"t": self._t})

    def close(self) -> None:
        for e in self.envs.values():
            e.close()


def make_env(tasks: Mapping[str, str] | None = None, **kwargs: Any) -> GymnasiumEnv:
    """Factory for ``--env-factory gymnasium_env:make_env --env-arg 'tasks={"climb": "MountainCarContinuous-v0"}'``
    (default: that one task)."""
    return GymnasiumEnv(tasks or {"climb": "MountainCarContinuous-v0"}, **kwargs)


class EnergyPump:
    """Scripted demonstrator for MountainCarContinuous: push along the velocity (pumps energy)."""

    def __init__(self, env: Any = None, noise: float = 0.0):
        self.noise, self._rng = noise, np.random.default_rng(0)

    def seed(self, seq) -> None:
        self._rng = np.random.default_rng(seq)

    def reset(self, task, task_tokens) -> None:
        pass

    def act(self, obs) -> np.ndarray:
        v = float(obs[1])
        a = 1.0 if v >= 0 else -1.0
        return np.array([np.clip(a + self.noise * self._rng.standard_normal(), -1, 1)], np.float32)


def make_demonstrator(env: Any, **kwargs: Any) -> EnergyPump:
    """Demonstrator factory: ``--demonstrator gymnasium_env:make_demonstrator``."""
    return EnergyPump(env, **kwargs)
