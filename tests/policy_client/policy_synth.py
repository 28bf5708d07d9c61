"""Synthetic demonstrations and a matching toy environment for the policy tests (numpy only).

A two-phase, Markov pick-and-place "reach": the gripper moves to the object chosen by task
token 0, closes (the object is now held), moves to the receptacle chosen by token 1 and opens.

Observation (17): gripper xyz, grip (0/1), held (0/1), two candidate objects' xyz, two candidate
receptacles' xyz.  Action (4): xyz delta (clipped to 0.15 per axis) and grip command (> 0.5 =
close).  The scripted expert is a function of the observation and the task tokens only, so a
policy can learn it; episodes are padded to a fixed length T with "stay" actions after release.
"""

from __future__ import annotations

import numpy as np

from skillmemo.protocol.episodes import Episode

OBS_DIM, ACT_DIM = 17, 4
# the tiny EGTS architecture most policy tests build (CPU-fast; add horizon / action_steps as needed)
TINY_MODEL = dict(obs_dim=OBS_DIM, action_dim=ACT_DIM, task_vocab=(2, 2), latent_dim=24, encoder_hidden=32,
                  channels=16, expert_hidden=16, router_hidden=16, task_embed_dim=4, diffusion_steps=20, ddim_steps=4)
OBJECTS = ["strawberry", "lemon"]
RECEPTACLES = ["bowl", "plate"]
STEP = 0.15
TOGGLE = 0.05  # the expert closes/opens when within this distance (per axis) of its target


def _parse(obs):
    return obs[:3], obs[3], obs[4], obs[5:11].reshape(2, 3), obs[11:17].reshape(2, 3)


def expert_action(obs: np.ndarray, obj: int, rec: int) -> np.ndarray:
    pos, grip, held, objs, recs = _parse(obs)
    if held > 0.5 and grip < 0.5:  # released: stay
        return np.zeros(ACT_DIM, np.float32)
    target = objs[obj] if held < 0.5 else recs[rec]
    d = target - pos
    if np.abs(d).max() < TOGGLE:  # arrived: toggle the gripper
        return np.array([0, 0, 0, 0.0 if held > 0.5 else 1.0], np.float32)
    return np.concatenate([np.clip(d, -STEP, STEP), [1.0 if held > 0.5 else 0.0]]).astype(np.float32)


class ReachEnv:
    """The toy task as a ManipulationEnv (skillmemo.protocol.contracts)."""

    obs_dim, action_dim, control_hz, max_steps = OBS_DIM, ACT_DIM, 10.0, 40
    tol = 0.25  # grasp and place tolerance (m)

    def __init__(self, obj: int = 0, rec: int = 0):
        self.obj, self.rec = obj, rec

    @property
    def task(self) -> str:
        return f"put {OBJECTS[self.obj]} in {RECEPTACLES[self.rec]}"

    @property
    def task_tokens(self) -> np.ndarray:
        return np.array([self.obj, self.rec], np.int64)

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.pos, [self.grip, self.held], self.objs.ravel(), self.recs.ravel()]).astype(np.float32)

    def reset(self, seed=None):
        rng = np.random.default_rng(seed)
        self.objs = rng.uniform(-1, 1, (2, 3)).astype(np.float32)
        self.recs = rng.uniform(-1, 1, (2, 3)).astype(np.float32)
        self.pos = np.zeros(3, np.float32)
        self.grip, self.held, self.t = 0.0, 0.0, 0
        return self._obs()

    def step(self, action, terminate: bool = True):
        from skillmemo.protocol.contracts import StepResult

        a = np.asarray(action, np.float32)
        self.pos = (self.pos + np.clip(a[:3], -STEP, STEP)).astype(np.float32)
        close = float(a[3] > 0.5)
        if close and not self.grip and np.linalg.norm(self.pos - self.objs[self.obj]) < self.tol:
            self.held = 1.0
        released = self.grip and not close
        self.grip = close
        self.t += 1
        success = bool(self.held and released and np.linalg.norm(self.pos - self.recs[self.rec]) < self.tol)
        self.success = getattr(self, "success", False) or success
        done = (success and terminate) or self.t >= self.max_steps
        return StepResult(self._obs(), done, success, {})

    def close(self):
        pass


def make_episode(obj: int, rec: int, seed: int, T: int = 40, noise: float = 0.02) -> Episode:
    """One expert demonstration; the executed motion gets N(0, noise) per axis (DART-style), the
    recorded action is the expert's clean one, so the data covers states slightly off the path."""
    env = ReachEnv(obj, rec)
    env.max_steps = 10**6
    o = env.reset(seed)
    env.success = False
    obs, act = [], []
    rng = np.random.default_rng(seed + 7919)
    for _ in range(T):
        a = expert_action(o, obj, rec)
        obs.append(o)
        act.append(a)
        executed = a.copy()
        executed[:3] += rng.normal(0, noise, 3).astype(np.float32) if noise > 0 else 0.0
        o = env.step(executed, terminate=False).obs
    return Episode(
        obs=np.array(obs, np.float32),
        action=np.array(act, np.float32),
        task=env.task,
        task_tokens=np.array([obj, rec]),
        success=bool(env.success),
        timestamps=np.arange(T) * 0.1,
        episode_id=f"ep{obj}{rec}-{seed}",
    )


def make_episodes(n: int = 4, pairs=((0, 0), (1, 1)), T: int = 40) -> list[Episode]:
    return [make_episode(o, r, seed=100 * i + 10 * o + r, T=T) for i in range(n) for (o, r) in pairs]
