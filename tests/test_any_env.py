"""Any environment through one door: a 2-D point mass (tests/pointmass_env.py), not the tabletop, taken
through collect -> train -> build a bank -> eval with and without memory, from the CLI and from Python."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("zenoh")

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import pointmass_env as P  # noqa: E402

from skillmemo.memory_server.local import LocalMemory  # noqa: E402
from skillmemo.memory_server.process import MemdProcess  # noqa: E402
from skillmemo.policy_client.config import FusionConfig, MemoryBuildConfig, TrainConfig  # noqa: E402
from skillmemo.policy_client.memory import build_memory  # noqa: E402
from skillmemo.policy_client.runtime import SkillMemoPolicy  # noqa: E402
from skillmemo.policy_client.trainer import train_policy  # noqa: E402
from skillmemo.protocol.contracts import FactorySpec, MultiTaskEnv  # noqa: E402
from skillmemo.protocol.episodes import read_episodes  # noqa: E402
from skillmemo.protocol.rollout import run_episode  # noqa: E402
from skillmemo.sim_bridge.collect import collect_demos  # noqa: E402
from skillmemo.sim_bridge.evaluate import evaluate  # noqa: E402

torch.set_num_threads(1)

ENV = ["--env-factory", "pointmass_env:make_env", "--env-arg", "n_targets=3"]
TASKS = "target 0,target 1,target 2"
TINY = ["--latent-dim", "16", "--encoder-hidden", "32", "--channels", "16", "--expert-hidden", "16", "--router-hidden", "16",
        "--task-embed-dim", "4", "--diffusion-steps", "20", "--ddim-steps", "4", "--horizon", "8", "--action-steps", "4",
        "--n-experts", "3"]
TINY_PY = dict(latent_dim=16, encoder_hidden=32, channels=16, expert_hidden=16, router_hidden=16, task_embed_dim=4,
               diffusion_steps=20, ddim_steps=4, horizon=8, action_steps=4, n_experts=3)


def run(*args, pythonpath=(), timeout=180):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), *map(str, pythonpath), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    p = subprocess.run([sys.executable, "-m", *args], env=env, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"{args[:2]} exited {p.returncode}:\n{p.stderr[-3000:]}"
    return p.stdout


def status_counts(report: dict) -> dict:
    out: dict = {}
    for t in report["tasks"]:
        for k, v in (t["memory"].get("status") or {}).items():
            out[k] = out.get(k, 0) + v
    return out


def plugin_dir(tmp_path: Path) -> Path:
    """An installed-distribution stand-in that registers the point mass as entry points."""
    d = tmp_path / "plugins"
    info = d / "pointmass_plugin-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: pointmass-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[skillmemo.envs]\npointmass = pointmass_env:make_env\n\n"
                                           "[skillmemo.policies]\npointmass-oracle = pointmass_env:make_oracle\n")
    return d


def test_cli_collect_train_bank_eval(tmp_path):
    demos, ck, bank = tmp_path / "demos", tmp_path / "p.pt", tmp_path / "bank"
    out = run("skillmemo.sim_bridge.cli", "collect", *ENV, "--demonstrator", "pointmass_env:make_demonstrator",
              "--demonstrator-arg", "noise=0.1", "--tasks", TASKS, "--episodes", "4", "--out", str(demos), "--quiet")
    assert "12 demos" in out
    assert sorted(p.name for p in demos.glob("*.mcap")) == ["target_0.mcap", "target_1.mcap", "target_2.mcap"]
    eps = read_episodes(demos)
    assert len(eps) == 12 and all(e.success for e in eps)  # the scripted demonstrator succeeds, first try
    assert json.loads((demos / "collect.json").read_text())["attempts"] == {f"target {k}": 4 for k in range(3)}
    m = eps[0].meta
    assert m["env"] == "PointMassEnv" and m["env_config"]["n_targets"] == 3 and m["policy"] == "pointmass_env:make_demonstrator"
    assert m["obs_names"][:4] == ["x", "y", "vx", "vy"] and len(m["obs_names"]) == 10 and m["action_names"] == ["ax", "ay"]
    assert "expert_noise" not in m and {tuple(e.task_tokens) for e in eps} == {(0,), (1,), (2,)}
    np.testing.assert_allclose(eps[0].timestamps, np.arange(len(eps[0])) / 10.0)

    # obs/action sizes and the task vocabulary are not given: they come from the demos
    trained = json.loads(run("skillmemo.policy_client", "train", "--demos", str(demos), "--out", str(ck), *TINY,
                             "--steps", "200", "--batch-size", "32", "--no-progress", "--num-threads", "1"))
    info = json.loads(run("skillmemo.policy_client", "info", "--ckpt", str(ck)))["model_config"]
    assert (info["obs_dim"], info["action_dim"], info["task_vocab"]) == (10, 2, [3])
    built = json.loads(run("skillmemo.policy_client", "build-memory", "--ckpt", str(ck), "--demos", str(demos),
                           "--data", str(bank), "--bank", "skills"))
    assert built["inserted"] > 0 and built["bank"]["feature_space"] == trained["feature_space"]

    ev = ["skillmemo.sim_bridge.cli", "eval", *ENV, "--tasks", "target 0,target 2", "--episodes", "2", "--seeds", "val",
          "--policy", "skillmemo.policy_client.runtime:load_policy", "--policy-arg", f"ckpt={ck}", "--quiet"]
    memd = MemdProcess(bank).start()  # serves the bank build-memory wrote
    try:
        run(*ev, "--policy-arg", f"connect={memd.endpoint}", "--policy-arg", "mode=peer", "--policy-arg", "bank=skills",
            "--policy-arg", "delta=-1", "--policy-arg", "deadline_s=1.0", "--out", str(tmp_path / "mem"), "--mcap")
    finally:
        memd.close()
    rep = json.loads((tmp_path / "mem" / "eval.json").read_text())
    assert [t["task"] for t in rep["tasks"]] == ["target 0", "target 2"] and all(t["episodes"] == 2 for t in rep["tasks"])
    counts = status_counts(rep)
    assert counts.get("ok", 0) > 0 and set(counts) <= {"ok", "late"}, counts  # memory was queried and used
    assert rep["env_overrides"] == {"n_targets": 3}
    assert all("memory_status" in t for e in read_episodes(tmp_path / "mem" / "episodes.mcap") for t in e.meta["telemetry"])

    run(*ev, "--out", str(tmp_path / "off"))
    counts = status_counts(json.loads((tmp_path / "off" / "eval.json").read_text()))
    assert set(counts) == {"off"} and counts["off"] > 0

    # the entry-point form: names registered by an installed distribution
    run("skillmemo.sim_bridge.cli", "eval", "--env-factory", "pointmass", "--policy", "pointmass-oracle", "--tasks", "target 1",
        "--episodes", "3", "--out", str(tmp_path / "oracle"), "--quiet", pythonpath=[plugin_dir(tmp_path)])
    rep = json.loads((tmp_path / "oracle" / "eval.json").read_text())
    assert rep["tasks"][0]["successes"] == 3 and rep["seed_range"] == "test"


def test_python_collect_train_bank_eval(tmp_path):
    env_args = {"n_targets": 3}
    stats = collect_demos(["target 0", "target 1", "target 2"], 3, tmp_path / "demos", env_factory=P.make_env,
                          env_args=env_args, demonstrator=P.make_demonstrator, demonstrator_args={"noise": 0.1}, progress=False)
    assert stats.kept == stats.attempts == {f"target {k}": 3 for k in range(3)}
    # the same demos from two worker processes (factories as specs, rebuilt in each worker)
    par = collect_demos(["target 0", "target 1", "target 2"], 3, tmp_path / "par", env_factory=FactorySpec("pointmass_env:make_env"),
                        env_args=env_args, demonstrator=FactorySpec("pointmass_env:make_demonstrator", {"noise": 0.1}),
                        progress=False, workers=2)
    assert par.kept == stats.kept
    a, b = read_episodes(tmp_path / "demos"), read_episodes(tmp_path / "par")
    assert [e.episode_id for e in a] == [e.episode_id for e in b] and a[0].episode_id == "target 0/train0"
    assert all(np.array_equal(x.obs, y.obs) and np.array_equal(x.action, y.action) for x, y in zip(a, b))

    res, ds = train_policy(tmp_path / "demos", TINY_PY, TrainConfig(steps=150, batch_size=32, progress=False))
    cfg = res.policy.cfg
    assert (cfg.obs_dim, cfg.action_dim, cfg.task_vocab) == (10, 2, (3,))
    with LocalMemory(tmp_path / "bank") as mem:
        built = build_memory(res.policy, ds.episodes, mem, MemoryBuildConfig(bank="skills", segment_len=8))
        assert len(built.ids) > 0
        with_mem = SkillMemoPolicy(res.policy, mem, FusionConfig(bank="skills", delta=-1.0, deadline_s=0.0))
        rep = evaluate(with_mem, ["target 0", "target 1"], episodes=2, seeds="val", env_factory=P.make_env, env_args=env_args,
                       progress=False)
        assert [t.task for t in rep.tasks] == ["target 0", "target 1"] and rep.tasks[0].instruction == "target 0"
        assert sum(t.memory["status"].get("ok", 0) for t in rep.tasks) > 0 and with_mem.counters["ok"] > 0
    off = SkillMemoPolicy(res.policy, None, FusionConfig(use_memory=False))
    rep = evaluate(off, ["target 2"], episodes=2, seeds="val", env_factory=P.make_env, env_args=env_args, progress=False)
    assert set(rep.tasks[0].memory["status"]) == {"off"} and rep.tasks[0].episodes == 2
    # the scripted demonstrator, evaluated as a policy, succeeds
    rep = evaluate(P.make_oracle(), ["target 0", "target 1", "target 2"], episodes=3, env_factory="pointmass_env:make_env",
                   env_args=env_args, progress=False)
    assert [t.successes for t in rep.tasks] == [3, 3, 3] and rep.tasks[0].memory == {}


def test_env_contract_options_and_clear_errors(tmp_path):
    env = P.make_env(n_targets=2)
    assert isinstance(env, MultiTaskEnv)
    env.set_task("target 1")
    targets = np.array([[0.5, 0.5], [-0.5, 0.2]])
    r = run_episode(env, P.make_oracle(), 4, options={"targets": targets})  # a layout that is an object
    assert r.success and np.allclose(r.episode.obs[0][4:], targets.ravel()) and r.episode.meta["seed"] == 4
    assert r.episode.meta["task_short"] == "target 1" and r.episode.meta["telemetry"][0] == {"target": 1}
    with pytest.raises(ValueError, match=r"options \['layout'\] are not known"):
        run_episode(env, P.make_oracle(), 4, options={"layout": 1})
    with pytest.raises(ValueError, match="max_steps=0"):
        run_episode(env, P.make_oracle(), 4, max_steps=0)

    ea = {"n_targets": 2}
    with pytest.raises(ValueError, match="splits are the tabletop's"):
        evaluate(P.make_oracle(), ["target 0"], split="comp1", env_factory=P.make_env, env_args=ea, progress=False)
    with pytest.raises(ValueError, match="rrd_path"):
        evaluate(P.make_oracle(), ["target 0"], rrd_path=tmp_path / "x.rrd", env_factory=P.make_env, env_args=ea, progress=False)
    with pytest.raises(ValueError, match="are TabletopConfig overrides"):
        evaluate(P.make_oracle(), ["target 0"], env_overrides={"max_steps": 5}, env_factory=P.make_env, progress=False)
    with pytest.raises(ValueError, match=r"task 'target 7' is not one of"):
        evaluate(P.make_oracle(), ["target 7"], env_factory=P.make_env, env_args=ea, progress=False)
    with pytest.raises(ValueError, match=r"cannot import module 'no_such_mod_xyz'"):
        evaluate(P.make_oracle(), ["target 0"], env_factory="no_such_mod_xyz:make", progress=False)
    with pytest.raises(ValueError, match="lacks some of"):  # FactoryFailed
        evaluate(P.make_oracle(), ["target 0"], env_factory="pointmass_env:make_oracle", progress=False)
    with pytest.raises(ValueError, match="noise=0.2 is the scripted expert's"):
        collect_demos(["target 0"], 1, tmp_path / "d", noise=0.2, env_factory=P.make_env, demonstrator=P.make_demonstrator)
    with pytest.raises(ValueError, match="drives the tabletop"):  # the default demonstrator needs the tabletop
        collect_demos(["target 0"], 1, tmp_path / "d", env_factory=P.make_env, progress=False)
    assert not list((tmp_path / "d").glob("*.mcap")) if (tmp_path / "d").exists() else True
    # tasks default to the env's own task
    rep = evaluate(P.make_oracle(), None, episodes=1, env_factory=P.make_env, env_args=ea, progress=False)
    assert [t.task for t in rep.tasks] == ["target 0"]


def test_a_task_no_attempt_succeeds_on_gets_no_file_and_a_nonzero_exit(tmp_path, capsys):
    """Before, collect wrote that task an MCAP with no episode, exited 0, and every reader of the
    folder (train, read_episodes) then failed on the empty file."""
    from skillmemo.sim_bridge.cli import main

    out = tmp_path / "demos"
    rc = main(["collect", *ENV, "--tasks", "target 0,target 1", "--episodes", "2", "--demonstrator",
               "pointmass_env:make_picky_demonstrator", "--out", str(out), "--quiet"])
    cap = capsys.readouterr()
    assert rc == 1, cap.err
    assert "no attempt succeeded for 1 of 2 tasks (target 1), so they have no file" in cap.err
    assert "target 1" in cap.out and "no file written" in cap.out
    assert len(list(out.glob("*.mcap"))) == 1 and not list(out.glob("*.partial"))
    eps = read_episodes(out)  # the folder reads: the task that has demos, and nothing else
    assert [e.task for e in eps] == ["target 0", "target 0"]
    rec = json.loads((out / "collect.json").read_text())
    assert rec["empty"] == ["target 1"] and rec["kept"] == {"target 0": 2, "target 1": 0} and rec["attempts"]["target 1"] >= 3
    # a rerun keeps the finished task and tries the empty one again (same outcome, same exit)
    assert main(["collect", *ENV, "--tasks", "target 0,target 1", "--episodes", "2", "--demonstrator",
                 "pointmass_env:make_picky_demonstrator", "--out", str(out), "--quiet"]) == 1
    assert "(finished before, kept)" in capsys.readouterr().out


def test_cli_env_flag_errors(tmp_path, capsys):
    from skillmemo.sim_bridge.cli import main

    assert main(["eval", "--env-factory", "pointmass_env:make_env", "--env", "max_steps=5", "--out", str(tmp_path)]) == 2
    assert "--env overrides TabletopConfig" in capsys.readouterr().err
    assert main(["eval", "--env-factory", "pointmass_env:make_env", "--env-arg", "n_targets=0", "--policy",
                 "pointmass_env:make_oracle", "--out", str(tmp_path), "--quiet"]) == 2
    assert "PointMassConfig.n_targets=0" in capsys.readouterr().err
    assert main(["eval", "--env-factory", "nope", "--policy", "pointmass_env:make_oracle", "--out", str(tmp_path), "--quiet"]) == 2
    assert "environment 'nope': use 'package.module:factory' or the name of an entry point" in capsys.readouterr().err


def test_eval_refuses_an_env_that_numbers_its_tasks_differently(tmp_path, capsys):
    """The checkpoint carries the task -> token map of its demos; an env that gives a known task
    another token is refused by name (before this, the policy silently ran on another task's token)."""
    from skillmemo.policy_client.checkpoint import load_checkpoint, save_checkpoint
    from skillmemo.sim_bridge.cli import main

    collect_demos(["target 0", "target 1", "target 2"], 1, tmp_path / "demos", env_factory=P.make_env,
                  demonstrator=P.make_demonstrator, progress=False)
    res, ds = train_policy(tmp_path / "demos", TINY_PY, TrainConfig(steps=2, batch_size=8, progress=False))
    assert ds.task_tokens == {"target 0": (0,), "target 1": (1,), "target 2": (2,)}
    ck = tmp_path / "p.pt"
    save_checkpoint(ck, res.policy, task_names=ds.task_names)
    pol, meta = load_checkpoint(ck)
    assert meta.task_tokens == {"target 0": [0], "target 1": [1], "target 2": [2]}
    assert pol.check_task("target 2", [2]).tolist() == [2]
    with pytest.raises(ValueError, match=r"task 'target 2': the environment gives tokens \[0\], but the checkpoint was trained with \[2\]"):
        pol.check_task("target 2", [0])
    with pytest.raises(ValueError, match=r"task 'target 9': token 5 in slot 0 is outside the checkpoint's vocabulary \[3\] "
                                         r"\(the checkpoint's tasks: \['target 0', 'target 1', 'target 2'\]\)"):
        pol.check_task("target 9", [5])
    with pytest.raises(ValueError, match="the checkpoint was trained with"):  # the runtime policy refuses it too
        SkillMemoPolicy(pol, None, FusionConfig(use_memory=False)).reset("target 1", np.array([2]))

    argv = ["eval", "--env-factory", "pointmass_env:make_env", "--tasks", "target 1", "--episodes", "1",
            "--policy", "skillmemo.policy_client.runtime:load_policy", "--policy-arg", f"ckpt={ck}", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "same")]) == 0  # the env the demos came from
    capsys.readouterr()
    rc = main([*argv, "--env-arg", "token_order=[2,0,1]", "--out", str(tmp_path / "permuted")])
    err = capsys.readouterr().err
    assert rc == 2 and "task 'target 1': the environment gives tokens [0], but the checkpoint was trained with [1]" in err, err
    assert "Traceback" not in err
