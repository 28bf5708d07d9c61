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

