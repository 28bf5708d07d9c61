"""The Gymnasium adapter (examples/gymnasium_env.py) through the whole door, from the CLIs only:
collect with a scripted demonstrator, train, evaluate; a task's tokens are checked against the
checkpoint's map, and the adapter follows the env contract (unknown reset options refused)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gymnasium")
pytest.importorskip("torch")

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
sys.path.insert(0, str(EXAMPLES))

import gymnasium_env as G  # noqa: E402

from skillmemo.protocol.contracts import MultiTaskEnv  # noqa: E402

ENV = ["--env-factory", "gymnasium_env:make_env", "--env-arg", "max_steps=200"]
TINY = ["--latent-dim", "16", "--encoder-hidden", "32", "--channels", "16", "--expert-hidden", "16", "--router-hidden", "16",
        "--task-embed-dim", "4", "--diffusion-steps", "20", "--ddim-steps", "4", "--horizon", "8", "--action-steps", "4",
        "--n-experts", "3"]


def run(*args, timeout=240):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(EXAMPLES), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    p = subprocess.run([sys.executable, "-m", *args], env=env, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"{args[:2]} exited {p.returncode}:\n{p.stderr[-3000:]}"
    return p.stdout


def test_adapter_follows_the_env_contract():
    env = G.make_env(tasks={"b": "MountainCarContinuous-v0", "a": "MountainCarContinuous-v0"}, max_steps=5)
    assert isinstance(env, MultiTaskEnv) and env.tasks == ["a", "b"] and (env.obs_dim, env.action_dim) == (2, 1)
    env.set_task("b")
    assert env.task_tokens.tolist() == [1]
    o1, o2 = env.reset(seed=3), env.reset(seed=3)
    np.testing.assert_array_equal(o1, o2)  # the same seed, the same start (the same numpy draws)
    with pytest.raises(ValueError, match=r"options \['layout'\] are not known"):
        env.reset(seed=3, options={"layout": 1})
    with pytest.raises(ValueError, match="1 finite numbers"):
        env.step([float("nan")])
    steps = [env.step([0.0]) for _ in range(5)]
    assert [s.done for s in steps] == [False] * 4 + [True] and not any(s.success for s in steps)
    with pytest.raises(ValueError, match="is not one of"):
        env.set_task("c")
    env.close()


def test_cli_collect_train_eval_through_the_door(tmp_path):
    demos, ck = tmp_path / "demos", tmp_path / "p.pt"
    run("skillmemo.sim_bridge.cli", "collect", *ENV, "--demonstrator", "gymnasium_env:make_demonstrator",
        "--demonstrator-arg", "noise=0.2", "--episodes", "3", "--out", str(demos), "--quiet")
    stats = json.loads((demos / "collect.json").read_text())
    assert stats["attempts"] == {"climb": 3}  # the pump reaches the flag every time
    trained = json.loads(run("skillmemo.policy_client", "train", "--demos", str(demos), "--out", str(ck), *TINY,
                             "--steps", "30", "--batch-size", "16", "--no-progress", "--num-threads", "1"))
    assert trained["episodes"] == 3
    run("skillmemo.sim_bridge.cli", "eval", "--env-factory", "gymnasium_env:make_env", "--env-arg", "max_steps=40",
        "--episodes", "1", "--policy", "skillmemo.policy_client.runtime:load_policy",
        "--policy-arg", f"ckpt={ck}", "--out", str(tmp_path / "ev"), "--quiet")
    rep = json.loads((tmp_path / "ev" / "eval.json").read_text())
    assert [(t["task"], t["episodes"]) for t in rep["tasks"]] == [("climb", 1)]
