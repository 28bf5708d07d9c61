"""The env/policy contracts, the factory loader and the one rollout loop (numpy only)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from skillmemo.protocol import contracts
from skillmemo.protocol.contracts import (
    FactorySpec,
    ManipulationEnv,
    MultiTaskEnv,
    Policy,
    StepResult,
    load_factory,
    parse_factory_args,
)
from skillmemo.protocol.rollout import episode_from_rollout, run_episode, telemetry_jsonable


class Line:
    """1-D point that must reach x >= goal; success is re-evaluated every step (it can be lost again)."""

    obs_dim, action_dim, control_hz, max_steps = 1, 1, 4.0, 10
    obs_names, action_names = ("x",), ("dx",)

    def __init__(self, goal=1.0, end_on_success=True):
        self.goal, self.end_on_success, self.resets = goal, end_on_success, []
        self.task, self.task_tokens = "reach", np.array([3], np.int64)

    def reset(self, seed=None, options=None):
        self.resets.append((seed, options))
        self.x = float((options or {}).get("start", 0.0))
        return np.array([self.x], np.float32)

    def step(self, a):
        self.x += float(a[0])
        ok = self.x >= self.goal
        return StepResult(np.array([self.x], np.float32), ok and self.end_on_success, ok, {})

    def close(self):
        pass


class Script:
    def __init__(self, actions, tel=True):
        self.actions, self.k, self.tel, self.ended = list(actions), 0, tel, None

    def reset(self, task, task_tokens):
        self.k = 0

    def act(self, obs):
        a = self.actions[min(self.k, len(self.actions) - 1)]
        self.k += 1
        return np.array([a], np.float32)

    def telemetry(self):
        return {"k": np.int64(self.k), "g": np.array([0.5, np.nan]), "ok": np.bool_(True)} if self.tel else {}

    def end_episode(self, success):
        self.ended = success
        return {"inserted": np.array([1, 2])}


def test_contract_checks():
    env = Line()
    assert isinstance(env, ManipulationEnv) and not isinstance(env, MultiTaskEnv)
    assert isinstance(Script([0]), Policy) and not isinstance(object(), Policy)
    assert contracts.env_names(env, "obs") == ["x"] and contracts.env_config(env) == {}
    env.obs_names = ("x", "y")
    with pytest.raises(ValueError, match="obs_names has 2 names, obs_dim=1"):
        contracts.env_names(env, "obs")


def test_rollout_records_an_episode():
    env, pol = Line(), Script([0.3])
    r = run_episode(env, pol, 5, policy_name="script")
    assert r.success and r.steps == 4 and pol.ended is True and env.resets == [(5, None)]  # no options: reset(seed)
    ep = r.episode
    assert ep.obs.shape == (4, 1) and ep.action.shape == (4, 1) and ep.task == "reach" and ep.task_tokens.tolist() == [3]
    np.testing.assert_allclose(ep.timestamps, [0, 0.25, 0.5, 0.75])
    np.testing.assert_allclose(ep.obs[:, 0], [0, 0.3, 0.6, 0.9], rtol=1e-6)
    assert ep.episode_id == "reach/seed5" and ep.meta["seed"] == 5 and ep.meta["policy"] == "script"
    assert ep.meta["obs_names"] == ["x"] and ep.meta["action_names"] == ["dx"] and ep.meta["env"] == "Line"
    assert r.telemetry[0] == {"k": 1, "g": [0.5, None], "ok": True} and ep.meta["telemetry"] == r.telemetry
    assert r.end["inserted"].tolist() == [1, 2]  # as the policy returned it
    assert ep.meta["end_episode"] == {"inserted": [1, 2]}
    json.dumps(ep.meta, allow_nan=False)  # strict JSON


def test_success_is_the_predicate_when_the_episode_ended():
    # reaches the goal at step 4, then walks back: at the end the predicate no longer holds
    env = Line(end_on_success=False)
    r = run_episode(env, Script([0.3, 0.3, 0.3, 0.3, -0.5]), 0, max_steps=6)
    assert r.steps == 6 and not r.success and not r.episode.success
    r = run_episode(env, Script([0.3]), 0, max_steps=6)
    assert r.success and r.steps == 6


def test_options_max_steps_and_no_telemetry():
    env = Line()
    r = run_episode(env, Script([0.1], tel=False), 1, options={"start": 0.75}, max_steps=2, end_episode=False)
    assert env.resets[-1] == (1, {"start": 0.75}) and r.steps == 2 and not r.success
    assert r.telemetry == [] and "telemetry" not in r.episode.meta and r.end is None
    with pytest.raises(ValueError, match="max_steps=0 must be >= 1"):
        run_episode(env, Script([0.1]), 1, max_steps=0)


def test_episode_from_rollout_and_jsonable():
    ep = episode_from_rollout(np.zeros((3, 2)), np.ones((3, 1)), control_hz=20, task="t", task_tokens=[1, 2], success=True)
    np.testing.assert_allclose(ep.timestamps, [0, 0.05, 0.1])
    with pytest.raises(ValueError, match="control_hz=0"):
        episode_from_rollout(np.zeros((3, 2)), np.ones((3, 1)), control_hz=0, task="t", task_tokens=[1], success=True)
    with pytest.raises(ValueError, match="same T"):
        episode_from_rollout(np.zeros((3, 2)), np.ones((2, 1)), control_hz=10, task="t", task_tokens=[1], success=True)
    assert telemetry_jsonable({"a": (np.float32(np.inf), 1), 2: object}) == {"a": [None, 1], "2": str(object)}


def test_factory_loader():
    assert load_factory("builtins:dict")(**parse_factory_args(["a=1", "b=x", "c=[1, 2]"])) == {"a": 1, "b": "x", "c": [1, 2]}
    assert load_factory("json:JSONDecoder.decode") is json.JSONDecoder.decode  # dotted attribute
    with pytest.raises(ValueError, match="policy 'nocolon': use 'package.module:factory'$"):
        load_factory("nocolon", what="policy")
    with pytest.raises(ValueError, match="or the name of an entry point in group 'skillmemo.envs'"):
        load_factory("nocolon", group="skillmemo.envs")
    with pytest.raises(ValueError, match="cannot import module 'no_such_module_xyz'"):
        load_factory("no_such_module_xyz:f")
    with pytest.raises(ValueError, match="has no callable 'nope'"):
        load_factory("json:nope")
    with pytest.raises(ValueError, match="has no callable '__doc__'"):
        load_factory("json:__doc__")
    with pytest.raises(ValueError, match="'novalue' is not key=value"):
        parse_factory_args(["novalue"])
    with pytest.raises(ValueError, match="empty key"):
        parse_factory_args(["=3"])
    spec = FactorySpec("builtins:dict", {"n": 3})
    assert spec.build() == {"n": 3} and spec.build([("m", 1)]) == {"m": 1, "n": 3}


def test_protocol_stays_torch_and_pybullet_free():
    code = ("import sys, skillmemo.protocol.contracts, skillmemo.protocol.rollout; "
            "bad = [m for m in ('torch', 'pybullet') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
