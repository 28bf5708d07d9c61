"""A non-tabletop environment for the end-to-end tests: a 2-D point mass reaching one of K targets.

numpy only, no pybullet.  It implements skillmemo.protocol.contracts.MultiTaskEnv and plugs into
``skillmemo-sim collect/eval --env-factory pointmass_env:make_env`` (with this folder on PYTHONPATH).

Dynamics at ``control_hz`` (dt = 1 / control_hz)::

    action (2,) in [-1, 1]       acceleration, times MAX_ACC (m/s^2)
    vel <- vel * (1 - DAMPING dt) + acc dt;   pos <- clip(pos + vel dt, -BOUND, BOUND)

Observation (4 + 2K,): x, y, vx, vy, then the K targets' x, y (fixed per episode by the seed, or
given as ``reset(seed, options={"targets": (K, 2) array})``).  Task ``"target k"``: tokens ``[k]``;
success when the point is within RADIUS of target k (the episode then ends).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from skillmemo.protocol.contracts import StepResult

MAX_ACC, DAMPING, BOUND, RADIUS = 2.0, 1.0, 1.2, 0.1


@dataclass
class PointMassConfig:
    n_targets: int = 3
    control_hz: float = 10.0
    max_steps: int = 60
    # token of task "target k" is token_order[k] (default: k); another order stands for an env
    # that numbers its tasks differently from the one the demos came from
    token_order: tuple | None = None

    def __post_init__(self):
        if not (1 <= self.n_targets <= 8):
            raise ValueError(f"PointMassConfig.n_targets={self.n_targets!r}: must be in [1, 8]")
        if self.token_order is not None and sorted(self.token_order) != list(range(self.n_targets)):
            raise ValueError(f"PointMassConfig.token_order={self.token_order!r}: must be a permutation of 0..{self.n_targets - 1}")
        if self.max_steps < 1:
            raise ValueError(f"PointMassConfig.max_steps={self.max_steps!r}: must be >= 1")

    def to_dict(self) -> dict:
        return asdict(self)


class PointMassEnv:
    action_dim = 2
    action_names = ("ax", "ay")

    def __init__(self, config: PointMassConfig):
        self.config = config
        self.n_targets = config.n_targets
        self.control_hz = float(config.control_hz)
        self.max_steps = int(config.max_steps)
        self.obs_dim = 4 + 2 * self.n_targets
        self.obs_names = ("x", "y", "vx", "vy") + tuple(f"target{k}_{c}" for k in range(self.n_targets) for c in "xy")
        self._k = 0
        self.targets = None
        self.closed = False

    @property
    def tasks(self) -> list[str]:
        return [f"target {k}" for k in range(self.n_targets)]

    @property
    def task(self) -> str:
        return f"target {self._k}"

    @property
    def task_tokens(self) -> np.ndarray:
        order = self.config.token_order
        return np.array([order[self._k] if order is not None else self._k], np.int64)

    def set_task(self, task: str) -> None:
        if task not in self.tasks:
            raise ValueError(f"PointMassEnv task {task!r} is not one of {self.tasks}")
        self._k = int(task.split()[1])

    def reset(self, seed=None, options=None) -> np.ndarray:
        unknown = sorted(set(options or {}) - {"targets"})
        if unknown:
            raise ValueError(f"PointMassEnv.reset options {unknown} are not known; known: ['targets']")
        rng = np.random.default_rng(seed)
        if options and options.get("targets") is not None:
            t = np.asarray(options["targets"], np.float64)
            if t.shape != (self.n_targets, 2):
                raise ValueError(f"PointMassEnv.reset options['targets'] has shape {t.shape}, expected ({self.n_targets}, 2)")
            self.targets = t
        else:
            while True:  # targets at least 0.5 apart
                t = rng.uniform(-1.0, 1.0, (self.n_targets, 2))
                d = np.linalg.norm(t[:, None] - t[None], axis=-1) + 10 * np.eye(self.n_targets)
                if d.min() > 0.5:
                    break
            self.targets = t
        self.pos = rng.uniform(-0.3, 0.3, 2)
        self.vel = np.zeros(2)
        self.t = 0
        return self._obs()

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.pos, self.vel, self.targets.ravel()]).astype(np.float32)  # (4 + 2K,)

    def step(self, action) -> StepResult:
        if self.targets is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, np.float64).reshape(-1)
        if a.shape != (2,) or not np.isfinite(a).all():
            raise ValueError(f"action must be 2 finite numbers, got {np.asarray(action).tolist()}")
        dt = 1.0 / self.control_hz
        self.vel = self.vel * (1 - DAMPING * dt) + np.clip(a, -1, 1) * MAX_ACC * dt
        self.pos = np.clip(self.pos + self.vel * dt, -BOUND, BOUND)
        self.t += 1
        success = bool(np.linalg.norm(self.pos - self.targets[self._k]) < RADIUS)
        return StepResult(self._obs(), success or self.t >= self.max_steps, success, {"t": self.t})

    def close(self) -> None:
        self.closed = True


def make_env(**kwargs) -> PointMassEnv:
    """Environment factory: ``--env-factory pointmass_env:make_env --env-arg n_targets=3``."""
    return PointMassEnv(PointMassConfig(**kwargs))


class Reacher:
    """Scripted demonstrator: a PD controller on the task's target, with optional seeded noise."""

    def __init__(self, kp: float = 1.5, kd: float = 1.2, noise: float = 0.0):
        self.kp, self.kd, self.noise = kp, kd, noise
        self._rng = np.random.default_rng(0)
        self.k = None

    def seed(self, seq) -> None:
        self._rng = np.random.default_rng(seq)

    def reset(self, task, task_tokens) -> None:
        self.k = int(np.asarray(task_tokens)[0])

    def act(self, obs) -> np.ndarray:
        pos, vel = obs[0:2], obs[2:4]
        target = obs[4 + 2 * self.k : 6 + 2 * self.k]
        a = self.kp * (target - pos) - self.kd * vel
        if self.noise:
            a = a + self._rng.normal(0, self.noise, 2)
        return np.clip(a, -1, 1).astype(np.float32)

    def telemetry(self) -> dict:
        return {"target": self.k}


def make_demonstrator(env, noise: float = 0.0) -> Reacher:
    """Demonstrator factory: ``--demonstrator pointmass_env:make_demonstrator`` (receives the env)."""
    if not isinstance(env, PointMassEnv):
        raise ValueError(f"make_demonstrator drives a PointMassEnv, not {type(env).__name__}")
    return Reacher(noise=noise)


class PickyReacher(Reacher):
    """Reaches for target ``only`` and holds still on every other task (so never succeeds there)."""

    def __init__(self, only: int = 0):
        super().__init__()
        self.only = only

    def act(self, obs) -> np.ndarray:
        return super().act(obs) if self.k == self.only else np.zeros(2, np.float32)


def make_picky_demonstrator(env, only: int = 0) -> PickyReacher:
    """Demonstrator that succeeds on ``target ONLY`` alone: a task no attempt succeeds on, for tests."""
    return PickyReacher(only)


def make_oracle(**kwargs) -> Reacher:
    """Policy factory for ``skillmemo-sim eval --policy pointmass_env:make_oracle``."""
    return Reacher(**kwargs)
