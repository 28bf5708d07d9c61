"""Scripted expert: succeeds on every object-receptacle pair, through the public action interface,
with a real friction grasp (no constraint attaches the object)."""

import numpy as np
import pytest

pytest.importorskip("pybullet")

from skillmemo.protocol.rollout import run_episode  # noqa: E402
from skillmemo.sim_bridge.env import TabletopEnv  # noqa: E402
from skillmemo.sim_bridge.expert import PHASES, ScriptedExpert  # noqa: E402
from skillmemo.sim_bridge.policy_api import Policy  # noqa: E402
from skillmemo.sim_bridge.tasks import ALL_PAIRS, VAL_SEEDS  # noqa: E402

EPISODES_PER_PAIR = 2  # small in CI; the full check is bench/bench_sim.py and `skillmemo-sim eval`


@pytest.fixture(scope="module")
def env():
    e = TabletopEnv()
    yield e
    e.close()


def test_expert_is_a_policy():
    assert isinstance(ScriptedExpert(), Policy)


@pytest.mark.parametrize("task", ALL_PAIRS, ids=lambda t: t.short)
def test_expert_succeeds_on_each_pair(env, task):
    env.set_task(task)
    expert = ScriptedExpert()
    for i in range(EPISODES_PER_PAIR):
        r = run_episode(env, expert, VAL_SEEDS.start + 100 * i + 7)
        assert r.success, f"{task.short} seed {r.episode.meta['seed']}: ended in phase {PHASES[expert.phase]} after {r.steps} steps"
        assert r.steps < env.max_steps
        assert r.episode.obs.shape == (r.steps, env.obs_dim) and r.episode.action.shape == (r.steps, env.action_dim)


def test_success_is_the_predicate_when_the_episode_ended(env):
    """The loop scores the last step; on the tabletop that is also "the predicate held at some step",
    because the env ends an episode once the predicate held success_hold_steps steps in a row."""
    hold = env.config.success_hold_steps
    for task in ALL_PAIRS[::4]:
        env.set_task(task)
        flags = []
        r = run_episode(env, ScriptedExpert(), VAL_SEEDS.start + 3, on_step=lambda k, o, a, t, res: flags.append(res.success))
        assert len(flags) == r.steps and r.success == flags[-1] == any(flags)
        assert flags[-hold:] == [True] * hold and not any(all(flags[i : i + hold]) for i in range(r.steps - hold))


def test_grasp_is_by_friction_and_lifts_the_object(env):
    env.set_task("corn->pot")
    p = env._pb
    expert = ScriptedExpert()
    obs = env.reset(VAL_SEEDS.start + 1)
    expert.reset(env.task, env.task_tokens)
    lifted = False
    fingers = set(env._fingers)
    for _ in range(env.max_steps):
        res = env.step(expert.act(obs))
        obs = res.obs
        if PHASES[expert.phase] == "transport":
            pos, _ = env.object_pose("corn")
            links = {c[4] for c in p.getContactPoints(env.objects["corn"], env.robot, physicsClientId=env.client)}
            if pos[2] > 0.1 and fingers <= links:
                lifted = True
        if res.done:
            break
    assert p.getNumConstraints(physicsClientId=env.client) == 0
    assert lifted, "the corn was never carried between both fingers"
    assert res.success


def test_doing_nothing_never_succeeds(env):
    class Idle:
        def reset(self, task, tokens):
            pass

        def act(self, obs):
            return np.zeros(5, dtype=np.float32)

    for task in ("strawberry->bowl", "chip_bucket->table"):
        env.set_task(task)
        r = run_episode(env, Idle(), VAL_SEEDS.start + 3)
        assert not r.success and r.steps == env.max_steps


def test_blocked_descent_retries_turned():
    """The static plate's rim right where a finger would go: the expert notices and comes again at 90 degrees."""
    import math

    from skillmemo.sim_bridge.scene import RECEPTACLE_SPECS

    env = TabletopEnv(task="strawberry->bowl", n_distractor_receptacles=2, n_distractor_objects=0)
    p = env._pb
    try:
        for seed in range(VAL_SEEDS.start + 500, VAL_SEEDS.start + 700):
            obs = env.reset(seed)
            if "plate" not in env.layout.receptacles:
                continue
            yaw = math.atan2(obs[3], obs[4])
            s_xy = env.object_pose("strawberry")[0][:2]
            line = np.array([math.sin(yaw), -math.cos(yaw)])  # the tool y axis: where the fingers go
            plate_xy = s_xy + (0.0545 + RECEPTACLE_SPECS["plate"].footprint - 0.012) * line
            others = [(xy, RECEPTACLE_SPECS[r].footprint) for r, xy in env.layout.receptacles.items() if r != "plate"]
            if all(np.linalg.norm(plate_xy - np.asarray(xy)) > f + RECEPTACLE_SPECS["plate"].footprint + 0.01 for xy, f in others) \
                    and 0.25 < plate_xy[0] < 0.75 and abs(plate_xy[1]) < 0.4:
                break
        else:
            pytest.fail("no seed leaves room for the blocking plate")
        p.resetBasePositionAndOrientation(env.receptacles["plate"], [*plate_xy, 0.0], [0, 0, 0, 1], physicsClientId=env.client)
        env.layout.receptacles["plate"] = tuple(float(v) for v in plate_xy)
        obs = env._obs()
        from skillmemo.sim_bridge.expert import GRASP_TOL_Z, grasp_height

        expert = ScriptedExpert()
        expert.reset(env.task, env.task_tokens)
        lowest = np.inf
        for _ in range(env.max_steps):
            res = env.step(expert.act(obs))
            obs = res.obs
            if PHASES[expert.phase] in ("approach", "descend", "close"):
                lowest = min(lowest, float(obs[2]))
            if res.done:
                break
        assert res.success
        # the rim stops a finger: either the TCP still gets within the close tolerance (the grasp
        # works from there) or the expert notices the blocked descent and comes again turned
        assert lowest < grasp_height("strawberry") + GRASP_TOL_Z[0] or expert.retries >= 1
    finally:
        env.close()


def test_noisy_expert_is_diverse_and_still_succeeds(env):
    env.set_task("butter->plate")
    seed = VAL_SEEDS.start + 42
    clean = run_episode(env, ScriptedExpert(), seed)
    noisy = [run_episode(env, ScriptedExpert(noise=0.2, seed=s), seed) for s in (1, 2)]
    assert clean.success and all(r.success for r in noisy)
    a0, a1, a2 = (r.episode.action for r in (clean, *noisy))
    assert not np.array_equal(a1[: len(a0)], a0[: len(a1)]) and not np.array_equal(a1[: len(a2)], a2[: len(a1)])
    again = run_episode(env, ScriptedExpert(noise=0.2, seed=1), seed)
    np.testing.assert_array_equal(again.episode.action, a1)  # noise is seeded


def test_expert_action_is_a_function_of_the_observation(env):
    """Imitability: replaying a demo's observations into a fresh expert at every step gives the
    demo's actions (no hidden counters or integrated targets; only the rare blocked-descent retry
    keeps state)."""
    for task in ("strawberry->bowl", "lemon->plate"):
        env.set_task(task)
        r = run_episode(env, ScriptedExpert(), VAL_SEEDS.start + 11)
        assert r.success
        for t in range(r.steps):
            fresh = ScriptedExpert()
            fresh.reset(env.task, env.task_tokens)
            np.testing.assert_allclose(fresh.act(r.episode.obs[t]), r.episode.action[t], atol=1e-6, err_msg=f"{task} t={t}")
