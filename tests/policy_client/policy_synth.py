"""Synthetic demonstrations for the policy tests (numpy only, no simulator).

Each episode is a two-phase reach: the "gripper" moves to the object picked by task token 0,
closes, then moves to the receptacle picked by token 1 and opens.  Observation: gripper xyz,
grip, the two candidate object xyz and two candidate receptacle xyz (16 dims).  Action: xyz delta
and grip command (4 dims).
"""

from __future__ import annotations

import numpy as np

from skillmemo.protocol.episodes import Episode

OBS_DIM, ACT_DIM = 16, 4
OBJECTS = ["strawberry", "lemon"]
RECEPTACLES = ["bowl", "plate"]


def make_episode(obj: int, rec: int, seed: int, T: int = 40) -> Episode:
    rng = np.random.default_rng(seed)
    objs = rng.uniform(-1, 1, (2, 3)).astype(np.float32)
    recs = rng.uniform(-1, 1, (2, 3)).astype(np.float32)
    pos = np.zeros(3, np.float32)
    grip = 0.0
    obs, act = [], []
    for t in range(T):
        target = objs[obj] if t < T // 2 else recs[rec]
        delta = np.clip(target - pos, -0.15, 0.15)
        g_cmd = 1.0 if T // 2 - 4 <= t < T - 4 else 0.0
        obs.append(np.concatenate([pos, [grip], objs.ravel(), recs.ravel()[:6]]))
        act.append(np.concatenate([delta, [g_cmd]]))
        pos = pos + delta
        grip = g_cmd
    task = f"put {OBJECTS[obj]} in {RECEPTACLES[rec]}"
    return Episode(
        obs=np.array(obs, np.float32)[:, :OBS_DIM],
        action=np.array(act, np.float32),
        task=task,
        task_tokens=np.array([obj, rec]),
        success=True,
        timestamps=np.arange(T) * 0.1,
        episode_id=f"ep{obj}{rec}-{seed}",
    )


def make_episodes(n: int = 4, pairs=((0, 0), (1, 1)), T: int = 40) -> list[Episode]:
    return [make_episode(o, r, seed=100 * i + 10 * o + r, T=T) for i in range(n) for (o, r) in pairs]



class ReachEnv:
    """The same two-phase reach as a ManipulationEnv (used to test the generic control loop)."""

    obs_dim, action_dim, control_hz, max_steps = OBS_DIM, ACT_DIM, 10.0, 40

    def __init__(self, obj: int = 0, rec: int = 0):
        self.obj, self.rec = obj, rec

    @property
    def task(self) -> str:
        return f"put {OBJECTS[self.obj]} in {RECEPTACLES[self.rec]}"

    @property
    def task_tokens(self) -> np.ndarray:
        return np.array([self.obj, self.rec], np.int64)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.pos, [self.grip], self.objs.ravel(), self.recs.ravel()[:6]]).astype(np.float32)

    def reset(self, seed=None):
        rng = np.random.default_rng(seed)
        self.objs = rng.uniform(-1, 1, (2, 3)).astype(np.float32)
        self.recs = rng.uniform(-1, 1, (2, 3)).astype(np.float32)
        self.pos = np.zeros(3, np.float32)
        self.grip, self.t, self.held = 0.0, 0, False
        return self._obs()

    def step(self, action):
        from skillmemo.policy_client.env import StepResult

        a = np.asarray(action, np.float32)
        self.pos = self.pos + np.clip(a[:3], -0.15, 0.15)
        self.grip = float(a[3] > 0.5)
        self.t += 1
        if self.grip and np.linalg.norm(self.pos - self.objs[self.obj]) < 0.2:
            self.held = True
        success = bool(self.held and not self.grip and np.linalg.norm(self.pos - self.recs[self.rec]) < 0.2)
        return StepResult(self._obs(), success or self.t >= self.max_steps, success, {})

    def close(self):
        pass
