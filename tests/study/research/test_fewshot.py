"""study/research/fewshot.py: the offline error is paired (same noise in every arm), the summary renders the
results written, and a bad mechanism name is refused before any work."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
sys.path.insert(0, str(Path(__file__).parents[2] / "policy_client"))

from policy_synth import TINY_MODEL, make_episodes  # noqa: E402

from skillmemo.policy_client.action_memory import ActionMemory, Mechanism  # noqa: E402
from skillmemo.policy_client.config import ModelConfig  # noqa: E402
from skillmemo.policy_client.dataset import EpisodeDataset  # noqa: E402
from skillmemo.policy_client.trainer import build_policy  # noqa: E402
from skillmemo.study.research import fewshot  # noqa: E402


def test_chunk_errors_are_paired_and_memory_changes_them():
    eps = make_episodes(2)
    pol = build_policy(ModelConfig(**TINY_MODEL), EpisodeDataset(eps, 2, 16), seed=0).eval()
    a = fewshot.chunk_errors(pol, eps, Mechanism(), None, seed=1)
    b = fewshot.chunk_errors(pol, eps, Mechanism(), None, seed=1)
    assert a.shape == (len(eps),) and np.array_equal(a, b)
    mem = ActionMemory.from_episodes(pol, eps, key="obs")
    replay = fewshot.chunk_errors(pol, eps, Mechanism(task_filter=True, interp_sharpness=0.0, top_n=1), mem, seed=1)
    assert replay.mean() < 1e-5 < a.mean()  # the demo itself is in memory: replaying it is exact


def test_summary_and_bad_mechanism(tmp_path, capsys):
    ci = {"mean": -0.01, "lo": -0.02, "hi": 0.0}
    rep = {"mechanism": "regent", "model": "regent", "no_memory": {"mean": 0.5, "lo": 0.4, "hi": 0.6},
           "k": {str(k): {"diff_vs_no_memory": ci} for k in fewshot.KS}}
    (tmp_path / "offline").mkdir()
    (tmp_path / "offline" / "regent.json").write_text(json.dumps(rep))
    text = fewshot.summarise(tmp_path)
    assert "| regent | regent | 0.500 [0.400, 0.600] | -0.010 [-0.020, +0.000]" in text
    assert (tmp_path / "summary.md").read_text() == text
    assert fewshot.main(["--mechanisms", "nope", "--work", str(tmp_path / "w"), "--out", str(tmp_path)]) == 2
    assert "FewShotConfig.mechanisms=('nope',) names 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()
