"""Pre-checks P0-P3: paired arms, intervals, the JSON the CLI writes."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("skillmemo.memory_server.local")

from policy_synth import TINY_MODEL, make_episodes  # noqa: E402

from skillmemo.policy_client.cli import main  # noqa: E402
from skillmemo.policy_client.config import MemoryBuildConfig, ModelConfig, TrainConfig  # noqa: E402
from skillmemo.policy_client.diagnostics import BANK_ALL, BANK_KEEP, bootstrap_mean, open_loop_error, precheck  # noqa: E402
from skillmemo.policy_client.model import EGTSPolicy  # noqa: E402
from skillmemo.policy_client.trainer import train_policy  # noqa: E402
from skillmemo.protocol.episodes import write_episodes  # noqa: E402
from skillmemo.client.factory import open_memory  # noqa: E402

torch.set_num_threads(1)

CFG = {**TINY_MODEL, "horizon": 8, "action_steps": 4}
UNSEEN = ((0, 1), (1, 0))


def _policy(seed=0):
    torch.manual_seed(seed)
    pol = EGTSPolicy(ModelConfig(**CFG)).eval()
    with torch.no_grad():
        for p in pol.moe.router.parameters():
            p.mul_(8.0)
    return pol


def test_bootstrap_mean_interval():
    r = bootstrap_mean(np.array([1.0, 2.0, 3.0, 4.0]), n_boot=2000)
    assert r["mean"] == 2.5 and r["lo"] < 2.5 < r["hi"] and r["n"] == 4
    c = bootstrap_mean(np.full(5, 0.3))
    assert c["lo"] == pytest.approx(0.3) and c["hi"] == pytest.approx(0.3)
    with pytest.raises(ValueError, match="non-empty 1-D"):
        bootstrap_mean(np.array([]))


def test_open_loop_error_is_paired_and_memory_moves_it():
    pol = _policy()
    train, unseen = make_episodes(3), make_episodes(2, pairs=UNSEEN)
    perfect = open_loop_error(pol, unseen, seed=1)
    again = open_loop_error(pol, unseen, seed=1)
    np.testing.assert_array_equal(perfect["per_episode"], again["per_episode"])  # same seed, same noise
    assert perfect["per_episode"].shape == (4,) and perfect["chunks"] == 4 * 10  # 40 steps, Ta = 4
    from skillmemo.policy_client.memory import build_memory

    with open_memory("local") as mem:
        build_memory(pol, train, mem, MemoryBuildConfig(bank="b", segment_len=8))
        keep = open_loop_error(pol, unseen, 1, mem, "b", lam=1.0, delta=-1.0)  # lambda 1: the policy's own gate
        took = open_loop_error(pol, unseen, 1, mem, "b", lam=0.0, delta=-1.0)  # lambda 0: the memory's
    np.testing.assert_allclose(keep["per_episode"], perfect["per_episode"], atol=1e-6)
    assert keep["weight_l1"] == pytest.approx(0.0, abs=1e-6) and keep["reliable_fraction"] == 1.0
    assert took["weight_l1"] > 0 and not np.allclose(took["per_episode"], perfect["per_episode"])


def test_precheck_reports_every_figure_with_an_interval():
    eps, unseen = make_episodes(5), make_episodes(3, pairs=UNSEEN)
    res, _ = train_policy(eps, CFG, TrainConfig(steps=60, batch_size=16, progress=False))
    rep = precheck(res.policy, eps, unseen, n_boot=200, n_sensitivity=32)
    assert rep["n_held"] == 2 and rep["n_unseen"] == 6
    for fig in (rep["P0"]["held"], rep["P0"]["unseen"], rep["P1"]["held"]["mi_top1_task_bits"],
                rep["P1"]["unseen"]["mi_top1_progress_bits"], rep["P2"]["d_noise"], rep["P2"]["d_swap"],
                rep["P2"]["d_memory"], rep["P3"]["held"]["diff"], rep["P3"]["unseen"]["diff"]):
        assert fig["lo"] <= fig["mean"] + 1e-12 and fig["mean"] <= fig["hi"] + 1e-12, fig
    u = rep["P3"]["unseen"]
    assert u["diff"]["mean"] == pytest.approx(u["with"]["mean"] - u["without"]["mean"])
    assert u["passes"] == (u["diff"]["hi"] < 0) and u["reliable_fraction"] == 1.0
    assert rep["P3"]["bank_segments_all"] == 10 * 5  # every training demo, 5 segments of 8 each
    # the report names the in-process banks it used, not MemoryBuildConfig's default "skills"
    assert "bank" not in rep["build"] and set(rep["banks"]) == {BANK_KEEP, BANK_ALL}
    assert rep["build"]["kind"] == "gate"  # the kind of memory built, apart from the banks' names
    assert rep["P2"]["bank"] == rep["P3"]["held"]["bank"] == BANK_KEEP and u["bank"] == BANK_ALL
    assert rep["banks"][BANK_KEEP].startswith(f"the {rep['n_train'] - rep['n_held']} training demos")
    # lambda = 1: fusion is the identity, so memory changes nothing, exactly
    same = precheck(res.policy, eps, unseen, lam=1.0, n_boot=50, n_sensitivity=16)
    assert same["P3"]["unseen"]["diff"]["mean"] == pytest.approx(0.0, abs=1e-7) and not same["P3"]["unseen"]["passes"]
    assert same["P2"]["d_memory"]["mean"] == pytest.approx(0.0, abs=1e-6)
    json.dumps(rep)  # JSON-ready


def test_cli_precheck_writes_json(tmp_path, capsys):
    write_episodes(tmp_path / "d.mcap", make_episodes(5))
    write_episodes(tmp_path / "u.mcap", make_episodes(2, pairs=UNSEEN))
    res, ds = train_policy(make_episodes(5), CFG, TrainConfig(steps=5, batch_size=8, progress=False))
    from skillmemo.policy_client.checkpoint import save_checkpoint

    save_checkpoint(tmp_path / "p.pt", res.policy, task_names=ds.task_names)
    out = tmp_path / "sub" / "p.json"
    assert main(["precheck", "--ckpt", str(tmp_path / "p.pt"), "--demos", str(tmp_path / "d.mcap"), "--unseen-demos",
                 str(tmp_path / "u.mcap"), "--out", str(out), "--n-boot", "50", "--samples", "16",
                 "--key", "start", "--value", "chunk", "--stride", "2", "--align", "index", "--bank", "fleet"]) == 0
    line = json.loads(capsys.readouterr().out)
    rep = json.loads(out.read_text())
    assert line["out"] == str(out) and rep["build"]["key"] == "start" and rep["fusion"]["align"] == "index"
    assert "fleet" not in out.read_text() and rep["P3"]["unseen"]["bank"] == BANK_ALL  # --bank names no bank it used
    assert rep["model_config"]["horizon"] == 8 and "unseen" in rep["P3"] and line["P3_passes"] == rep["P3"]["unseen"]["passes"]
    assert main(["precheck", "--ckpt", str(tmp_path / "p.pt"), "--demos", str(tmp_path / "nope"), "--out", str(out)]) == 2
    assert "--demos" in capsys.readouterr().err
    assert main(["precheck", "--ckpt", str(tmp_path / "p.pt"), "--demos", str(tmp_path / "d.mcap"), "--out", str(out),
                 "--value", "chunk", "--segment-len", "16"]) == 2
    assert "segment_len=16" in capsys.readouterr().err
    # without unseen demos only the held-out bank exists, and the report says so
    assert main(["precheck", "--ckpt", str(tmp_path / "p.pt"), "--demos", str(tmp_path / "d.mcap"), "--out", str(out),
                 "--n-boot", "20", "--samples", "8"]) == 0
    capsys.readouterr()
    rep = json.loads(out.read_text())
    assert set(rep["banks"]) == {BANK_KEEP} and "unseen" not in rep["P3"] and rep["P3"]["held"]["bank"] == BANK_KEEP
