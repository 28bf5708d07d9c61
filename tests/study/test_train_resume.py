"""The study's training jobs resume a model in mid-training: a job killed by SIGKILL and run again
goes on from its last training state and ends with the weights of an uninterrupted job."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("pybullet")

sys.path.insert(0, str(Path(__file__).parents[1] / "policy_client"))
from policy_synth import TINY_MODEL, make_episodes  # noqa: E402

from skillmemo.policy_client.config import ModelConfig  # noqa: E402
from skillmemo.protocol.episodes import write_episodes  # noqa: E402
from skillmemo.study.experiment import ExperimentConfig, _train_cfg  # noqa: E402

GUARD_S = 300  # bounds a hang only


def job(tmp_path: Path, name: str, demos: Path) -> dict:
    cfg = ExperimentConfig(train_steps=60, batch_size=8, checkpoint_every=5, train={"lr_schedule": "constant"})
    return {"split": "comp1", "method": "egts", "demos": str(demos), "ckpt": str(tmp_path / f"{name}.pt"),
            "result": str(tmp_path / f"{name}.json"), "model": ModelConfig(**{**TINY_MODEL, "n_experts": 3}).to_dict(),
            "train": _train_cfg(cfg, 0, True).to_dict()}


def run_job(j: dict) -> subprocess.Popen:
    code = "import json, sys; from skillmemo.study.experiment import _train_job; _train_job(json.loads(sys.argv[1]))"
    return subprocess.Popen([sys.executable, "-c", code, json.dumps(j)], env={**os.environ, "OMP_NUM_THREADS": "1"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_a_training_job_killed_mid_run_resumes_from_its_state(tmp_path):
    demos = tmp_path / "demos.mcap"
    write_episodes(demos, make_episodes(3))
    ref, cut = job(tmp_path, "ref", demos), job(tmp_path, "cut", demos)
    p = run_job(ref)
    assert p.wait(timeout=GUARD_S) == 0, p.stderr.read()
    state = tmp_path / "cut.state.pt"
    p = run_job(cut)
    t0 = time.monotonic()
    while not state.exists() and p.poll() is None and time.monotonic() - t0 < GUARD_S:
        time.sleep(0.005)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=GUARD_S)
    assert not Path(cut["result"]).exists()
    p = run_job(cut)
    assert p.wait(timeout=GUARD_S) == 0, p.stderr.read()
    res = json.loads(Path(cut["result"]).read_text())
    assert res["resumed_from"] > 0  # from the last state written before the kill, not step 0
    a = torch.load(ref["ckpt"], weights_only=True)["state_dict"]
    b = torch.load(cut["ckpt"], weights_only=True)["state_dict"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
