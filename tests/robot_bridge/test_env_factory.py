"""``--env-factory ur5e``: the entry point builds a UR5eEnv that follows the env contract, and
skillmemo-robot takes the flag; config errors name the field."""

import pytest

pytest.importorskip("pybullet")
pytest.importorskip("airo_models")

from skillmemo.memory_server.process import free_port
from skillmemo.protocol.contracts import ManipulationEnv, MultiTaskEnv


def test_entry_point_builds_a_conforming_env():
    from skillmemo.sim_bridge.policy_api import load_env
    from skillmemo.sim_bridge.tasks import Task

    env = load_env("ur5e", sim_perception=True, listen=[f"tcp/127.0.0.1:{free_port()}"], perception_wait_s=60.0)
    try:
        assert isinstance(env, ManipulationEnv) and isinstance(env, MultiTaskEnv)
        env.set_task(Task("lemon", "plate"))  # what skillmemo-robot passes
        assert env.task == "put lemon on plate" and env.task_tokens.tolist() == [1, 1]
        obs = env.reset(2_000_000)
        assert obs.shape == (env.obs_dim,) == (70,)
        assert len(env.obs_names) == 70 and env.action_names[-1] == "grip"
    finally:
        env.close()


def test_fleet_parser_takes_env_factory():
    from skillmemo.study.fleet import build_parser

    a = build_parser().parse_args(["--ckpt", "x.pt", "--log", "l.jsonl", "--bank", "b", "--robot-id", "r",
                                   "--env-factory", "ur5e", "--env-arg", "speed_scale=0.25"])
    assert a.env_factory == "ur5e" and a.env_arg == ["speed_scale=0.25"]


@pytest.mark.parametrize("kw, field", [({"speed_scale": 2.0}, "speed_scale"), ({"safety": {"bogus": 1}}, "safety"),
                                       ({"hold_after_s": 5.0}, "hold_after_s"), ({"task": "cake->bowl"}, "cake")])
def test_bad_settings_are_refused_naming_them(kw, field):
    from skillmemo.robot_bridge.env import UR5eEnv

    with pytest.raises(ValueError, match=field):
        UR5eEnv(**kw)
