"""The pybullet UR5e through the whole robot stack, in real time: safety layer, servo loop,
perception over Zenoh (two real sessions on loopback), the env contract; and its faults.

No timing asserts: checks are counts (commands outside limits, faults, frames, steps)."""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("airo_models")

from skillmemo.protocol.rollout import run_episode
from skillmemo.robot_bridge.observation import TabletopObservation


class Constant:
    """A policy that always returns the same action; optionally freezes once at step ``freeze_at``."""

    def __init__(self, action, freeze_at: int | None = None, freeze_s: float = 0.0):
        self.a = np.asarray(action, np.float32)
        self.freeze_at, self.freeze_s, self.k = freeze_at, freeze_s, 0

    def reset(self, task, tokens):
        self.k = 0

    def act(self, obs):
        self.k += 1
        if self.k == self.freeze_at:
            time.sleep(self.freeze_s)
        return self.a.copy()


def test_observation_equals_the_tabletops(rig):
    """The robot's observation, from arm state + perception frame, is the tabletop's own vector."""
    arm = rig.arm
    b = TabletopObservation()
    for seed, task in ((0, "strawberry->bowl"), (5, "lemon->plate"), (9, "corn->pot")):
        arm.set_task(task)
        arm.reset(seed)
        with arm.lock:
            want = arm.env._obs()
            got = b.build(arm.state(), arm.perception_frame(0), b.task(task))
        np.testing.assert_allclose(got, want, atol=1e-5)  # float32 of the same float64 numbers
        assert b.task(task).tokens.tolist() == arm.env.task_tokens.tolist()
        assert b.task(task).text == arm.env.task


@pytest.mark.timeout(600)
def test_expert_episodes_end_to_end(rig):
    from skillmemo.sim_bridge.expert import ScriptedExpert

    env = rig.env(task="strawberry->bowl", max_steps=150)
    expert = ScriptedExpert()
    for seed in (0, 1):
        r = run_episode(env, expert, seed)
        info = env.last_info
        assert info["safety"] is None and info["stale"] is None, info
        rep = info["servo"]
        assert rep["outside_limits"] == 0 and rep["sent"] > 0 and rep["fault"] == ""
        assert r.steps == 150 or r.success  # ended by success or the time limit, nothing else
        assert r.episode.obs.shape == (r.steps, 70)
    assert env.perception.received > 0 and env.perception.bad_frames == 0


@pytest.mark.timeout(300)
def test_limit_violation_is_a_simulated_protective_stop(rig):
    """The software floor is set below the controller's safety plane: driving down crosses it,
    the controller protective-stops, and the episode ends with info["safety"]."""
    env = rig.env(max_steps=200, safety={"workspace_lo": (0.20, -0.45, -0.05), "z_floor": -0.05})
    r = run_episode(env, Constant([0, 0, -1, 0, 0]), 3)
    assert env.last_info["safety"] == "protective_stop"
    assert r.steps < 200 and rig.arm.stop_reason.startswith("target z=")
    assert env.last_info["servo"]["outside_limits"] == 0


@pytest.mark.timeout(300)
def test_software_floor_keeps_the_arm_above_the_plane(rig):
    """The same policy with the default limits: the floor holds, no stop, commands within limits."""
    env = rig.env(max_steps=40)
    r = run_episode(env, Constant([0, 0, -1, 0, 0]), 3)
    z = r.episode.obs[:, 2]
    floor = env.limits.z_floor
    assert env.last_info["safety"] is None and r.steps == 40
    # down until the fingertips rest on the table (TCP about 23 mm up), never below the floor
    assert z.min() > floor - 0.005 and z[-1] < 0.03
    assert env.last_info["servo"]["outside_limits"] == 0 and rig.arm.stop_reason == ""


@pytest.mark.timeout(300)
def test_frozen_policy_trips_the_command_watchdog(rig):
    env = rig.env(max_steps=100, hold_after_s=0.1, stop_after_s=0.5)
    r = run_episode(env, Constant([0.2, 0, 0, 0, 0], freeze_at=4, freeze_s=2.0), 1)
    assert env.last_info["safety"].startswith("command_timeout")
    assert env.last_info["servo"]["holds"] >= 1 and r.steps < 100
    assert rig.arm.stop_calls >= 1


@pytest.mark.timeout(300)
def test_stale_perception_stops_the_episode(rig):
    env = rig.env(max_steps=200, staleness_s=0.5)
    pub = rig.publisher

    def pause(k, *a):
        if k == 3:
            pub.pause()

    try:
        r = run_episode(env, Constant([0, 0, 0, 0, 0]), 2, on_step=pause)
    finally:
        pub.resume()
    assert env.last_info["stale"] is not None and env.last_info["stale"] > 0.5
    assert r.steps < 200 and env.last_info["safety"] is None


def test_emergency_stop_ends_the_episode_with_info(rig):
    env = rig.env(max_steps=200)

    def estop(k, *a):
        if k == 2:
            rig.arm.trigger_emergency_stop()

    r = run_episode(env, Constant([0, 0, 0, 0, 0]), 4, on_step=estop)
    assert env.last_info["safety"] == "emergency_stop" and r.steps < 200
    assert not env.servo.running and rig.arm.stop_calls >= 1
    env.reset(5)  # the simulated arm's reset clears the stop, as an operator would
    assert env.servo.running


def test_nan_actions_hold(rig):
    env = rig.env(max_steps=8)
    obs0 = env.reset(6)
    res = None
    for _ in range(8):
        res = env.step(np.array([np.nan, 0, np.inf, 0, 0], np.float32))
        assert res.info["rejected"]
        if res.done:
            break
    assert np.linalg.norm(res.obs[:3] - obs0[:3]) < 0.01  # it held (settling moves it by less)
    assert env.last_info["servo"]["outside_limits"] == 0
    env.close()
