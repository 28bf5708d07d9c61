"""A plug-in factory (policy, environment or demonstrator) that fails ends ``skillmemo-sim eval`` and
``collect`` with its error in one line and exit status 2, in this process and with workers: never a
pool that re-creates failing workers forever (issue 30; the pool re-created them 1,333 times in ten
minutes).  The point-mass env of tests/pointmass_env.py, real spawned workers."""

import pickle
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(TESTS), str(TESTS / "sim_bridge")]  # spawned workers inherit sys.path

from skillmemo.protocol.errors import ErrorCode, MemoryRejected  # noqa: E402
from skillmemo.sim_bridge.cli import main  # noqa: E402
from skillmemo.sim_bridge.collect import collect_demos  # noqa: E402
from skillmemo.sim_bridge.evaluate import EvalWorkers, PolicySpec, evaluate  # noqa: E402
from skillmemo.sim_bridge.policy_api import FactoryFailed  # noqa: E402

ENV = ["--env-factory", "pointmass_env:make_env", "--env-arg", "n_targets=2", "--tasks", "target 0,target 1"]


def one_error_line(capsys, command: str) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert err.startswith(f"skillmemo-sim {command}: error: "), err
    return err


@pytest.mark.parametrize("workers", ["1", "2"])
def test_eval_ends_on_a_policy_factory_that_fails(tmp_path, capsys, workers):
    at = ["eval", *ENV, "--episodes", "2", "--out", str(tmp_path), "--quiet", "--workers", workers]
    # the signature does not take the argument: the parent says so before any worker starts
    assert main([*at, "--policy", "failing_plugins:make_scripted_policy", "--policy-arg", "ckpt=run/a.pt"]) == 2
    err = one_error_line(capsys, "eval")
    assert "policy 'failing_plugins:make_scripted_policy' failed: TypeError" in err and "'ckpt'" in err
    # it raises when called (in every worker with --workers 2): the first job ends the run
    assert main([*at, "--policy", "failing_plugins:make_policy_that_raises"]) == 2
    err = one_error_line(capsys, "eval")
    assert "policy 'failing_plugins:make_policy_that_raises' failed: TypeError: make_scripted_policy() got an unexpected" in err
    # it returns no policy
    assert main([*at, "--policy", "failing_plugins:make_policy_that_is_none"]) == 2
    assert "returned NoneType, which lacks reset" in one_error_line(capsys, "eval")
    assert not (tmp_path / "eval.json").exists()


@pytest.mark.parametrize("workers", ["1", "2"])
def test_eval_ends_on_an_env_factory_that_fails(tmp_path, capsys, workers):
    at = ["eval", "--policy", "pointmass_env:make_oracle", "--tasks", "target 0", "--episodes", "2", "--out", str(tmp_path),
          "--quiet", "--workers", workers]
    assert main([*at, "--env-factory", "failing_plugins:make_env_that_raises"]) == 2
    assert "environment 'failing_plugins:make_env_that_raises' failed: RuntimeError: the arm is not there" in \
        one_error_line(capsys, "eval")
    assert main([*at, "--env-factory", "pointmass_env:make_env", "--env-arg", "n_targets=2", "--env-arg", "colour=red"]) == 2
    assert "environment 'pointmass_env:make_env' failed" in one_error_line(capsys, "eval")


@pytest.mark.parametrize("workers", ["1", "2"])
def test_collect_ends_on_a_factory_that_fails(tmp_path, capsys, workers):
    at = ["collect", "--episodes", "1", "--out", str(tmp_path / "d"), "--quiet", "--workers", workers]
    assert main([*at, *ENV, "--demonstrator", "failing_plugins:make_demonstrator_that_raises"]) == 2
    assert "demonstrator 'failing_plugins:make_demonstrator_that_raises' failed: KeyError: 'gripper'" in \
        one_error_line(capsys, "collect")
    assert main([*at, *ENV, "--demonstrator", "pointmass_env:make_demonstrator", "--demonstrator-arg", "speed=2"]) == 2
    assert "demonstrator 'pointmass_env:make_demonstrator' failed: TypeError" in one_error_line(capsys, "collect")
    assert main([*at, "--env-factory", "failing_plugins:make_env_that_raises", "--tasks", "target 0,target 1",
                 "--demonstrator", "pointmass_env:make_demonstrator"]) == 2
    assert "environment 'failing_plugins:make_env_that_raises' failed: RuntimeError" in one_error_line(capsys, "collect")
    assert not list((tmp_path / "d").glob("*.mcap*"))


def test_kept_workers_end_on_a_policy_factory_that_fails(tmp_path):
    """EvalWorkers (the study's kept processes) build the policy in the job: its error ends the call,
    and the workers serve the next call."""
    env = dict(env_factory="pointmass_env:make_env", env_args={"n_targets": 2})
    with EvalWorkers(2) as kept:
        with pytest.raises(FactoryFailed, match="make_policy_that_raises' failed: TypeError"):
            evaluate(PolicySpec("failing_plugins:make_policy_that_raises"), ["target 0"], episodes=2, workers=kept,
                     progress=False, **env)
        rep = evaluate(PolicySpec("pointmass_env:make_oracle"), ["target 0"], episodes=2, workers=kept, progress=False, **env)
        assert rep.tasks[0].episodes == 2


def test_an_error_that_would_not_unpickle_still_reaches_the_parent():
    """A job's error crosses to the parent as an error that unpickles there (the pool's result
    thread would die on one that does not, and the parent wait forever)."""
    with pytest.raises(RuntimeError, match="Unpicklable: act: the camera froze"):
        evaluate(PolicySpec("failing_plugins:make_policy_that_fails_to_act"), ["target 0"], episodes=2, workers=2,
                 env_factory="pointmass_env:make_env", env_args={"n_targets": 2}, progress=False)
    e = MemoryRejected(ErrorCode.UNKNOWN_BANK, "no bank 'x'")  # the memory's refusal, raised in a worker's episode
    back = pickle.loads(pickle.dumps(e))
    assert (type(back), back.code, back.message, str(back)) == (MemoryRejected, e.code, e.message, str(e))


def test_collect_checks_the_factories_in_the_parent_first(tmp_path):
    with pytest.raises(FactoryFailed, match=r"demonstrator 'pointmass_env:make_demonstrator' failed: TypeError: .*'speed'"):
        collect_demos(["target 0", "target 1"], 1, tmp_path, env_factory="pointmass_env:make_env", env_args={"n_targets": 2},
                      demonstrator="pointmass_env:make_demonstrator", demonstrator_args={"speed": 2}, workers=2, progress=False)
