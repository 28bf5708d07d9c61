"""Checkpoint round trip: config, normalisation, feature space, identical outputs."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from policy_synth import TINY_MODEL, make_episodes  # noqa: E402

from skillmemo.policy_client.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from skillmemo.policy_client.config import ModelConfig, TrainConfig  # noqa: E402
from skillmemo.policy_client.dataset import EpisodeDataset  # noqa: E402
from skillmemo.policy_client.trainer import build_policy  # noqa: E402

torch.set_num_threads(1)

CFG = dict(TINY_MODEL)


def test_round_trip(tmp_path):
    ds = EpisodeDataset(make_episodes(2), 2, 16)
    pol = build_policy(ModelConfig(**CFG), ds, seed=3).eval()
    tc = TrainConfig(steps=7)
    fs = save_checkpoint(tmp_path / "p.pt", pol, tc, ds.task_names, extra={"note": "x"})
    pol2, meta = load_checkpoint(tmp_path / "p.pt")
    assert fs == meta.feature_space == pol2.feature_space() == pol.feature_space()
    assert meta.model_config == pol.cfg and meta.train_config == tc
    assert meta.task_names == ds.task_names and meta.extra == {"note": "x"}
    assert meta.normalization["action"] == pol.action_norm.stats()
    np.testing.assert_allclose(pol2.encoder.obs_norm.scale.numpy(), pol.encoder.obs_norm.scale.numpy())
    b = ds.batch(np.arange(5))
    obs, tok = torch.from_numpy(b["obs"]), torch.from_numpy(b["tokens"])
    a1 = pol.sample(pol.plan(obs, tok), generator=torch.Generator().manual_seed(0))
    a2 = pol2.sample(pol2.plan(obs, tok), generator=torch.Generator().manual_seed(0))
    assert torch.equal(a1, a2)


def test_refuses_tampered_and_foreign_files(tmp_path):
    pol = build_policy(ModelConfig(**CFG), seed=0).eval()
    save_checkpoint(tmp_path / "p.pt", pol)
    blob = torch.load(tmp_path / "p.pt", weights_only=True)
    blob["state_dict"]["encoder.mlp.0.bias"] += 1.0
    torch.save(blob, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="fingerprint"):
        load_checkpoint(tmp_path / "bad.pt")
    torch.save({"hello": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a skillmemo.policy checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def test_files_without_prediction_field_load_as_epsilon(tmp_path):
    pol = build_policy(ModelConfig(**{**CFG, "prediction": "epsilon"}), seed=0).eval()
    save_checkpoint(tmp_path / "p.pt", pol)
    blob = torch.load(tmp_path / "p.pt", weights_only=True)
    del blob["model_config"]["prediction"]  # as written before the field existed
    torch.save(blob, tmp_path / "old.pt")
    old, _ = load_checkpoint(tmp_path / "old.pt")
    assert old.cfg.prediction == "epsilon" and old.schedule.prediction == "epsilon"


def _not_checkpoints(tmp_path):
    """Files a user may pass as --ckpt by mistake, each a different failure inside torch.load."""
    import pickle
    import zipfile

    pol = build_policy(ModelConfig(**CFG), seed=0).eval()
    save_checkpoint(tmp_path / "good.pt", pol)
    good = (tmp_path / "good.pt").read_bytes()
    files = {
        "garbage": np.random.default_rng(0).bytes(1000),  # not a zip, not a pickle
        "empty": b"",
        "truncated": good[: len(good) // 2],  # a checkpoint cut off mid-copy
        "pickle": pickle.dumps({"a": {1, 2}}, protocol=4),  # a pickle the weights-only loader refuses
    }
    for name, data in files.items():
        (tmp_path / f"{name}.pt").write_bytes(data)
    with zipfile.ZipFile(tmp_path / "zip.pt", "w") as z:  # a zip that is not a torch archive
        z.writestr("a.txt", "hello")
    torch.save([1, 2, 3], tmp_path / "list.pt")  # a torch file of something else
    torch.save({"format": "skillmemo.policy", "version": 1}, tmp_path / "hollow.pt")  # the header only
    blob = torch.load(tmp_path / "good.pt", weights_only=True)
    blob["model_config"] = {"no_such_field": 1}
    torch.save(blob, tmp_path / "badcfg.pt")
    blob = torch.load(tmp_path / "good.pt", weights_only=True)
    blob["state_dict"] = {"w": torch.zeros(2)}
    torch.save(blob, tmp_path / "badweights.pt")
    return ["garbage", "empty", "truncated", "pickle", "zip", "list", "hollow", "badcfg", "badweights"]


def test_files_that_are_not_checkpoints_raise_value_error(tmp_path):
    for name in _not_checkpoints(tmp_path):
        with pytest.raises(ValueError, match="not a skillmemo.policy checkpoint") as e:
            load_checkpoint(tmp_path / f"{name}.pt")
        assert str(tmp_path / f"{name}.pt") in str(e.value), name
    with pytest.raises(FileNotFoundError):  # a missing file stays a missing file
        load_checkpoint(tmp_path / "missing.pt")


def test_policy_info_on_a_file_that_is_not_a_checkpoint_is_one_line_exit_2(tmp_path, capsys):
    from skillmemo.policy_client.cli import main

    for name in _not_checkpoints(tmp_path):
        assert main(["info", "--ckpt", str(tmp_path / f"{name}.pt")]) == 2, name
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "not a skillmemo.policy checkpoint" in err, (name, err)
