"""TabletopEnv: spaces, determinism by seed, IK tracking, action validation, rendering on demand."""

import math

import numpy as np
import pytest

pytest.importorskip("pybullet")

from skillmemo.protocol.contracts import ManipulationEnv  # noqa: E402
from skillmemo.sim_bridge.env import (  # noqa: E402
    ACTION_DIM,
    OBS_DIM,
    OBS_NAMES,
    TabletopConfig,
    TabletopEnv,
    obj_slot,
    rec_slot,
)
from skillmemo.sim_bridge.tasks import OBJECTS, RECEPTACLES  # noqa: E402


@pytest.fixture(scope="module")
def env():
    e = TabletopEnv(task="lemon->plate")
    yield e
    e.close()


def _rollout(env, seed, actions):
    obs = [env.reset(seed)]
    for a in actions:
        obs.append(env.step(a).obs)
    return np.stack(obs)


def test_implements_manipulation_env(env):
    assert isinstance(env, ManipulationEnv)
    assert env.obs_dim == OBS_DIM == len(OBS_NAMES) == 70
    assert env.action_dim == ACTION_DIM == 5
    assert env.control_hz == 10.0
    assert env.task == "put lemon on plate"
    assert env.task_tokens.tolist() == [OBJECTS.index("lemon"), RECEPTACLES.index("plate")]


def test_reset_takes_a_layout_object_through_options(env):
    from skillmemo.sim_bridge.scene import Layout

    assert env.obs_names == OBS_NAMES and len(env.action_names) == ACTION_DIM
    env.reset(11)
    lay = env.layout
    swapped = Layout(objects=dict(lay.objects), receptacles=dict(lay.receptacles))
    obs = env.reset(12, options={"layout": swapped})
    assert env.layout is swapped and env.seed == 12
    for name, (x, y, _yaw) in lay.objects.items():
        np.testing.assert_allclose(obs[obj_slot(name)][1:3], (x, y), atol=2e-3)  # placed where the layout says
    before = env.layout
    for bad, match in (({"layout": "x"}, "expected a scene.Layout"), ({"seed": 3}, r"options \['seed'\] are not known"),
                       ({"layout": Layout({"corn": (0.5, 0.0, 0.0)}, {"pot": (0.5, 0.2)})}, "lacks the task's 'lemon'")):
        with pytest.raises(ValueError, match=match):
            env.reset(13, options=bad)
        assert env.layout is before and env.seed == 12  # a rejected reset changes nothing


def test_observation_layout_matches_scene(env):
    obs = env.reset(7)
    assert obs.shape == (OBS_DIM,) and obs.dtype == np.float32
    lay = env.layout
    assert "lemon" in lay.objects and "plate" in lay.receptacles
    assert len(lay.objects) == 3 and len(lay.receptacles) == 3  # defaults: 2 + 2 distractors
    for name in OBJECTS:
        s = obs[obj_slot(name)]
        if name in lay.objects:
            assert s[0] == 1.0
            pos, _ = env.object_pose(name)
            np.testing.assert_allclose(s[1:4], pos, atol=1e-6)
            assert abs(np.linalg.norm(s[4:8]) - 1) < 1e-5 and s[7] >= 0
        else:
            assert np.all(s == 0)
    for name in RECEPTACLES:
        s = obs[rec_slot(name)]
        if name in lay.receptacles:
            np.testing.assert_allclose(s, [1.0, *lay.receptacles[name], 0.0], atol=1e-6)
        else:
            assert np.all(s == 0)
    ee, yaw = env.ee_pose()
    np.testing.assert_allclose(obs[0:3], ee, atol=1e-6)
    assert abs(obs[5] - 1.0) < 0.02  # gripper starts open


def test_goal_features_are_the_task_items_relative_to_the_tcp(env):
    import math

    from skillmemo.sim_bridge.env import GOAL_SLICE
    from skillmemo.sim_bridge.expert import long_axis_yaw

    for task in ("lemon->plate", "strawberry->bowl"):
        env.set_task(task)
        obs = env.reset(11)
        for _ in range(3):
            obs = env.step(np.array([0.5, -0.3, -0.2, 0.4, -1.0], np.float32)).obs
        g = obs[GOAL_SLICE]
        obj, rec = env.task_spec.obj, env.task_spec.receptacle
        pos, q = env.object_pose(obj)
        np.testing.assert_allclose(g[0:3], pos - obs[0:3], atol=1e-5)
        np.testing.assert_allclose(g[3:6], [*env.receptacle_xy(rec), 0.0] - obs[0:3], atol=1e-5)
        if obj == "lemon":  # long-axis yaw relative to the gripper's, doubled (the grasp is symmetric)
            d = long_axis_yaw(q) - math.atan2(obs[3], obs[4])
            np.testing.assert_allclose(g[6:8], [math.sin(2 * d), math.cos(2 * d)], atol=1e-5)
        else:  # round: no preferred yaw
            np.testing.assert_allclose(g[6:8], [0.0, 1.0], atol=1e-6)
    env.set_task("lemon->plate")


def test_goal_features_all_give_every_item_without_task_selection():
    import math

    from skillmemo.sim_bridge.env import GOAL_OFFSET, OBS_DIM_ALL, OBS_NAMES_ALL
    from skillmemo.sim_bridge.expert import long_axis_yaw

    e = TabletopEnv(task="lemon->plate", goal_features="all")
    try:
        assert e.obs_dim == OBS_DIM_ALL == len(OBS_NAMES_ALL) == 99 and e.obs_names == OBS_NAMES_ALL
        assert TabletopEnv.obs_dim == OBS_DIM  # the default observation is unchanged
        for task in ("lemon->plate", "strawberry->bowl"):
            e.set_task(task)
            obs = e.reset(11)
            for _ in range(3):
                obs = e.step(np.array([0.5, -0.3, -0.2, 0.4, -1.0], np.float32)).obs
            assert obs.shape == (99,)
            yaw = math.atan2(obs[3], obs[4])
            for i, name in enumerate(OBJECTS):
                d = obs[GOAL_OFFSET + 3 * i: GOAL_OFFSET + 3 * i + 3]
                sc = obs[89 + 2 * i: 89 + 2 * i + 2]
                if name in e.layout.objects:
                    pos, q = e.object_pose(name)
                    np.testing.assert_allclose(d, pos - obs[0:3], atol=1e-5)
                    if name == "lemon":
                        a = long_axis_yaw(q) - yaw
                        np.testing.assert_allclose(sc, [math.sin(2 * a), math.cos(2 * a)], atol=1e-5)
                else:
                    np.testing.assert_allclose(d, 0.0)
                    np.testing.assert_allclose(sc, [0.0, 1.0])
            for i, name in enumerate(RECEPTACLES):
                d = obs[77 + 3 * i: 77 + 3 * i + 3]
                if name in e.layout.receptacles:
                    np.testing.assert_allclose(d, [*e.receptacle_xy(name), 0.0] - obs[0:3], atol=1e-5)
                else:
                    np.testing.assert_allclose(d, 0.0)
    finally:
        e.close()


def test_goal_features_all_keeps_the_first_62_and_is_task_blind(env):
    from skillmemo.sim_bridge.scene import Layout

    e = TabletopEnv(task="lemon->plate", goal_features="all")
    try:
        env.set_task("lemon->plate")
        base = env.reset(21)
        o_all = e.reset(21)
        np.testing.assert_allclose(o_all[:62], base[:62], atol=1e-6)  # the slots are the same observation
        lay = Layout(objects=dict(e.layout.objects), receptacles=dict(e.layout.receptacles))
        # another task in the same layout: the default observation changes its goal features, "all" does not
        other = next(f"{o}->{r}" for o in lay.objects for r in lay.receptacles if (o, r) != ("lemon", "plate"))
        o_task = e.reset(21, options={"layout": lay})  # the start pose drawn on the same path as below
        e.set_task(other)
        o_other = e.reset(21, options={"layout": lay})
        np.testing.assert_allclose(o_other, o_task, atol=1e-5)
        env.set_task(other)
        assert not np.allclose(env.reset(21, options={"layout": lay})[62:70], base[62:70], atol=1e-3)
        env.set_task("lemon->plate")
    finally:
        e.close()


def test_reset_and_step_deterministic_by_seed(env):
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (25, ACTION_DIM)).astype(np.float32)
    a = _rollout(env, 123, actions)
    _rollout(env, 5, actions[:10])  # something else in between
    b = _rollout(env, 123, actions)
    np.testing.assert_array_equal(a, b)
    fresh = TabletopEnv(task="lemon->plate")
    try:
        c = _rollout(fresh, 123, actions)
    finally:
        fresh.close()
    np.testing.assert_array_equal(a, c)
    d = _rollout(env, 124, actions)
    assert not np.allclose(a[0], d[0])  # another seed, another layout
    env.set_task("chip_bucket->pot")  # other objects present and parked in between
    _rollout(env, 123, actions[:10])
    env.set_task("lemon->plate")
    np.testing.assert_array_equal(_rollout(env, 123, actions), a)


def test_deltas_move_tcp_and_ik_tracks(env):
    obs = env.reset(3)
    start = obs[0:3].copy()
    for _ in range(5):
        obs = env.step(np.array([1.0, -0.5, -0.25, 0.0, -1.0])).obs
    for _ in range(3):
        obs = env.step(np.zeros(5)).obs  # let the arm settle on the target
    expected = start + 5 * 0.04 * np.array([1.0, -0.5, -0.25])
    np.testing.assert_allclose(obs[0:3], expected, atol=0.004)
    y0 = math.atan2(obs[3], obs[4])
    for _ in range(2):
        obs = env.step(np.array([0, 0, 0, 1.0, -1.0])).obs
    obs = env.step(np.zeros(5)).obs
    assert abs(math.atan2(obs[3], obs[4]) - y0 - 0.6) < 0.03


def test_gripper_closes_and_opens(env):
    env.reset(3)
    for _ in range(3):
        obs = env.step(np.array([0, 0, 0, 0, 1.0])).obs
    assert obs[5] < 0.05
    for _ in range(3):
        obs = env.step(np.array([0, 0, 0, 0, -1.0])).obs
    assert obs[5] > 0.95


def test_actions_validated(env):
    env.reset(0)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0, np.nan, 0, 0, 0]))
    env.step(np.full(5, 7.0))  # out of range is clipped, not an error
    obs = env.step(np.zeros(5)).obs
    assert np.isfinite(obs).all()


def test_time_limit_ends_episode():
    e = TabletopEnv(task="corn->pot", max_steps=4)
    try:
        e.reset(1)
        dones = [e.step(np.zeros(5)).done for _ in range(4)]
        assert dones == [False, False, False, True]
    finally:
        e.close()


@pytest.mark.parametrize(
    "kw, field_name",
    [
        ({"control_hz": 7.0}, "control_hz"),  # does not divide 240
        ({"max_steps": 0}, "max_steps"),
        ({"n_distractor_objects": 5}, "n_distractor_objects"),
        ({"task": "put lemon in sink"}, "task"),
        ({"max_dpos": -0.1}, "max_dpos"),
        ({"camera_width": 2}, "camera_width"),
        ({"goal_features": "some"}, "goal_features"),
    ],
)
def test_config_errors_name_field_and_value(kw, field_name):
    with pytest.raises(ValueError) as ei:
        TabletopConfig(**kw)
    msg = str(ei.value)
    assert f"TabletopConfig.{field_name}=" in msg and repr(next(iter(kw.values()))) in msg


def test_config_help_covers_every_field():
    h = TabletopConfig.help()
    assert h and all(v for v in h.values())


def test_rendering_off_by_default_and_on_when_asked(env):
    env.reset(2)
    r = env.step(np.zeros(5))
    assert "rgb" not in r.info and env.render_count == 0
    cam = TabletopEnv(task="lemon->plate", camera=True, camera_width=64, camera_height=48)
    try:
        cam.reset(2)
        r = cam.step(np.zeros(5))
        img = r.info["rgb"]
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8
        assert cam.render_count == 1
        assert img.std() > 5  # a real scene, not a blank frame
        # the image shows the scene: moving the arm changes it
        for _ in range(4):
            r2 = cam.step(np.array([0, 0.8, -0.5, 0, 0]))
        assert np.abs(r2.info["rgb"].astype(int) - img.astype(int)).sum() > 0
    finally:
        cam.close()
    img = env.render()  # on demand, even with the camera off
    assert img.shape == (96, 96, 3)


def test_object_falling_off_the_table_ends_the_episode():
    from skillmemo.sim_bridge.scene import TABLE_CENTER, TABLE_HALF

    e = TabletopEnv(task="butter->bowl")
    try:
        e.reset(4)
        e.place_object("butter", [TABLE_CENTER[0] + TABLE_HALF[0] + 0.1, 0.0, 0.05])
        for _ in range(10):
            r = e.step(np.zeros(5))
            if r.done:
                break
        assert r.done and r.info["fell"] and not r.success and e._steps < 10
    finally:
        e.close()


def test_deterministic_across_processes(env):
    """The same seed and actions give bit-identical observations in a fresh interpreter."""
    import hashlib
    import subprocess
    import sys

    code = (
        "import hashlib, numpy as np\n"
        "from skillmemo.sim_bridge.env import TabletopEnv\n"
        "e = TabletopEnv(task='lemon->plate')\n"
        "acts = np.random.default_rng(1).uniform(-1, 1, (15, 5)).astype(np.float32)\n"
        "o = [e.reset(77)] + [e.step(a).obs for a in acts]\n"
        "print(hashlib.sha256(np.stack(o).tobytes()).hexdigest())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True).stdout
    acts = np.random.default_rng(1).uniform(-1, 1, (15, 5)).astype(np.float32)
    env.set_task("lemon->plate")
    mine = hashlib.sha256(_rollout(env, 77, acts).tobytes()).hexdigest()
    assert out.strip().splitlines()[-1] == mine


def test_random_actions_keep_the_simulation_sane(env):
    """Flailing (arm into the table, receptacles and objects) never produces NaNs or launched objects."""
    rng = np.random.default_rng(5)
    env.set_task("chip_bucket->bowl")
    for ep in range(4):
        obs = env.reset(900 + ep)
        for _ in range(120):
            a = rng.uniform(-1, 1, 5)
            a[2] -= 0.3  # biased down, into things
            r = env.step(a)
            obs = r.obs
            assert np.isfinite(obs).all()
            ee = obs[0:3]
            assert -0.02 < ee[2] < 0.4 and abs(ee[1]) < 0.5 and 0.15 < ee[0] < 0.85
            for name in env.layout.objects:
                pos, _ = env.object_pose(name)
                lin, _ = env._pb.getBaseVelocity(env.objects[name], physicsClientId=env.client)
                assert np.linalg.norm(lin) < 5.0 and np.all(np.abs(pos) < 3.0), (name, pos, lin)
            if r.done:
                break


def _expert_actions(env, task, seed, noise):
    """A noisy scripted-expert episode of ``task`` on ``seed``, run to max_steps: its actions (T, 5)."""
    from skillmemo.sim_bridge.expert import scripted_expert

    env.set_task(task)
    obs = env.reset(seed)
    expert = scripted_expert(env, noise=noise, seed=seed)
    expert.reset(env.task, env.task_tokens)
    actions = []
    for _ in range(env.max_steps):
        a = expert.act(obs)
        actions.append(a)
        obs = env.step(a).obs
    return np.stack(actions)


def test_reset_is_independent_of_the_episodes_run_before():
    """The same seed after other episodes replays the same trajectory, bit for bit.

    Bitwise equality is the right bar here, not a tolerance: both rollouts are the same binary in the
    same process doing the same floating-point operations in the same order, so any difference is state
    carried over from earlier episodes. Before reset rebuilt the world, restoreState left the last
    step's contact manifolds in place, and this replay diverged from step 75 by up to 0.07 (the held
    object's pose) after the grasping episodes below.
    """
    task, seed = "chip_bucket->plate", 1
    fresh = TabletopEnv()
    used = TabletopEnv()
    try:
        actions = _expert_actions(fresh, task, seed, noise=0.5)
        fresh_env_for_replay = TabletopEnv()
        try:
            fresh_env_for_replay.set_task(task)
            ref = _rollout(fresh_env_for_replay, seed, actions)
        finally:
            fresh_env_for_replay.close()
        # other episodes first: grasps, drops and pushes of other objects, then the same seed
        for i, other in enumerate(("strawberry->bowl", "butter->pot", "lemon->plate", "chip_bucket->bowl")):
            _expert_actions(used, other, 100 + i, noise=0.5)
        used.set_task(task)
        got = _rollout(used, seed, actions)
        np.testing.assert_array_equal(got, ref)
    finally:
        fresh.close()
        used.close()
