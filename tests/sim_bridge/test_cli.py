"""skillmemo-sim collect / eval / view, run in-process with small counts; and the policy plug-in hook."""

import json
import sys

import numpy as np
import pytest

pytest.importorskip("pybullet")

from skillmemo.protocol.episodes import read_episodes  # noqa: E402
from skillmemo.sim_bridge.cli import main  # noqa: E402
from skillmemo.sim_bridge.policy_api import Policy, load_policy, parse_policy_args  # noqa: E402


class ConstantPolicy:
    def __init__(self, grip: float = -1.0):
        self.grip = grip
        self.resets = 0

    def reset(self, task, task_tokens):
        self.resets += 1

    def act(self, obs):
        return np.array([0, 0, 0, 0, self.grip], dtype=np.float32)


def make_policy(grip=-1.0):
    return ConstantPolicy(grip)


def not_a_policy():
    return object()


def test_load_policy_hook():
    mod = sys.modules[__name__].__name__
    p = load_policy(f"{mod}:make_policy", grip=1.0)
    assert isinstance(p, Policy) and p.grip == 1.0
    assert type(load_policy("expert")).__name__ == "ScriptedExpert"
    with pytest.raises(ValueError, match="cannot import"):
        load_policy("no_such_module_xyz:make")
    with pytest.raises(ValueError, match="no callable"):
        load_policy(f"{mod}:missing")
    with pytest.raises(ValueError, match="lacks"):  # FactoryFailed
        load_policy(f"{mod}:not_a_policy")
    assert parse_policy_args(["ckpt=a/b.pt", "lam=0.5", "flag=true"]) == {"ckpt": "a/b.pt", "lam": 0.5, "flag": True}


def test_collect_eval_view(tmp_path, capsys):
    demos, ev = tmp_path / "demos", tmp_path / "eval"
    assert main(["collect", "--tasks", "lemon->bowl", "--episodes", "2", "--out", str(demos), "--quiet"]) == 0
    assert len(read_episodes(demos)) == 2
    assert main(["eval", "--policy", "expert", "--tasks", "lemon->bowl", "--episodes", "2", "--out", str(ev),
                 "--mcap", "--rrd", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "| lemon->bowl | - | 2 | 2 | 100.0% |" in out
    assert json.loads((ev / "eval.json").read_text())["tasks"][0]["successes"] == 2
    assert (ev / "eval.md").exists() and (ev / "episodes.rrd").exists()
    assert main(["view", str(ev / "episodes.mcap"), "--rrd", str(tmp_path / "v.rrd")]) == 0
    out = capsys.readouterr().out
    assert "2 episodes, 2 successful" in out and (tmp_path / "v.rrd").read_bytes()[:4] == b"RRF2"


def test_eval_plugged_policy_and_env_override(tmp_path, capsys):
    mod = sys.modules[__name__].__name__
    rc = main(["eval", "--policy", f"{mod}:make_policy", "--policy-arg", "grip=1", "--tasks", "corn->pot",
               "--episodes", "1", "--seeds", "val", "--env", "max_steps=5", "--out", str(tmp_path), "--quiet"])
    assert rc == 0
    rep = json.loads((tmp_path / "eval.json").read_text())
    assert rep["tasks"][0]["successes"] == 0 and rep["tasks"][0]["mean_steps"] == 5
    assert rep["seed_range"] == "val" and rep["env_overrides"] == {"max_steps": 5}


def test_cli_errors_are_clear(tmp_path, capsys):
    assert main(["view", str(tmp_path / "none.mcap")]) == 2
    assert "no such episode file" in capsys.readouterr().err
    # a bad --env is a bad value: exit 2, one line (it was SystemExit(1) with the message)
    assert main(["eval", "--policy", "expert", "--out", str(tmp_path), "--env", "bogus=1", "--tasks", "corn->pot"]) == 2
    assert "'bogus': not a TabletopConfig field" in capsys.readouterr().err
    assert main(["eval", "--out", str(tmp_path)]) == 2
    assert "give --split or --tasks" in capsys.readouterr().err
    f = tmp_path / "afile"
    f.write_text("x")
    assert main(["collect", "--out", str(f / "sub"), "--tasks", "lemon->bowl", "--episodes", "1", "--quiet"]) == 2
    assert "Not a directory" in capsys.readouterr().err
    assert main(["eval", "--out", str(f), "--split", "comp1", "--episodes", "1", "--quiet"]) == 2
    assert "File exists" in capsys.readouterr().err


def test_eval_with_a_wrong_bank_says_how_to_name_one(memd, tmp_path, capsys):
    """issue 18.4: a refusal, exit 1, one line that names the flag (--policy-arg bank=NAME)."""
    torch = pytest.importorskip("torch")
    from skillmemo.policy_client.checkpoint import save_checkpoint
    from skillmemo.policy_client.config import MemoryBuildConfig, ModelConfig
    from skillmemo.policy_client.memory import bank_schema
    from skillmemo.policy_client.model import EGTSPolicy

    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig()).eval()
    save_checkpoint(tmp_path / "p.pt", pol)
    memd.client(timeout=20).create_bank(bank_schema(pol, MemoryBuildConfig(bank="skills")))
    rc = main(["eval", "--policy", "skillmemo.policy_client.runtime:load_policy", "--policy-arg", f"ckpt={tmp_path / 'p.pt'}",
               "--policy-arg", f"memory=zenoh:{memd.endpoint}", "--policy-arg", "mode=peer", "--policy-arg", "memory_timeout=20",
               "--policy-arg", "bank=skils", "--tasks", "lemon->bowl", "--episodes", "1", "--out", str(tmp_path / "ev"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 1, err
    assert len(err.splitlines()) == 1 and "unknown_bank" in err and "--policy-arg bank=NAME" in err and "'skills'" in err


def test_misspelt_sim_flag_names_the_nearest(capsys):
    with pytest.raises(SystemExit) as e:
        main(["eval", "--polcy", "expert", "--split", "comp1", "--out", "x"])
    assert e.value.code == 2
    assert "unknown option --polcy; did you mean --policy?" in capsys.readouterr().err


def test_sigint_during_collect_leaves_no_cut_off_file(tmp_path):
    """Ctrl-C while the second task is being recorded: the first task's file is kept whole, the
    second's is not left under its final name, so the folder reads; the same command redoes it."""
    import os
    import shutil
    import signal
    import subprocess
    import time
    from pathlib import Path

    exe = shutil.which("skillmemo-sim") or str(Path(sys.executable).with_name("skillmemo-sim"))
    out, err = tmp_path / "demos", tmp_path / "err.txt"
    cmd = [exe, "collect", "--tasks", "strawberry->bowl,lemon->plate", "--episodes", "3", "--out", str(out)]
    with open(err, "wb") as ef:
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=ef, start_new_session=True)
        try:
            t_end = time.monotonic() + 300  # a guard against a hang, not a timing bound
            while b"lemon->plate kept 1/" not in err.read_bytes():  # the second file has a demo and is not done
                assert p.poll() is None and time.monotonic() < t_end, err.read_text(errors="replace")[-2000:]
                time.sleep(0.05)
            os.killpg(p.pid, signal.SIGINT)
            rc = p.wait(timeout=300)
        finally:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
    text = err.read_text(errors="replace")
    assert rc == 130 and "Traceback" not in text, text[-3000:]
    assert sorted(f.name for f in out.glob("*.mcap")) == ["strawberry-bowl.mcap"]
    assert len(read_episodes(out)) == 3  # the folder reads: no cut-off file under a final name
    assert main(["collect", "--tasks", "strawberry->bowl,lemon->plate", "--episodes", "3", "--out", str(out), "--quiet"]) == 0
    assert len(read_episodes(out)) == 6 and not list(out.glob("*.partial"))
