"""CLI: train -> build-memory -> info on recorded MCAP demonstrations."""

import json

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("skillmemo.memory_server.local")

from policy_synth import make_episodes  # noqa: E402

from skillmemo.policy_client.cli import main  # noqa: E402
from skillmemo.protocol.episodes import write_episodes  # noqa: E402

torch.set_num_threads(1)

TINY = ["--latent-dim", "16", "--encoder-hidden", "16", "--channels", "8", "--expert-hidden", "8",
        "--router-hidden", "8", "--task-embed-dim", "2", "--diffusion-steps", "10", "--ddim-steps", "2",
        "--horizon", "8", "--action-steps", "4"]


def test_train_build_info(tmp_path, capsys):
    write_episodes(tmp_path / "demos.mcap", make_episodes(2))
    ck = tmp_path / "p.pt"
    assert main(["train", "--demos", str(tmp_path / "demos.mcap"), "--out", str(ck), *TINY,
                 "--steps", "5", "--batch-size", "8", "--no-progress", "--n-experts", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes"] == 4 and len(out["feature_space"]) == 16
    assert main(["info", "--ckpt", str(ck)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["model_config"]["n_experts"] == 3 and info["model_config"]["obs_dim"] == 17
    assert info["model_config"]["task_vocab"] == [2, 2] and info["feature_space"] == out["feature_space"]
    assert main(["build-memory", "--ckpt", str(ck), "--demos", str(tmp_path / "demos.mcap"),
                 "--data", str(tmp_path / "bank"), "--bank", "demo"]) == 0
    built = json.loads(capsys.readouterr().out)
    assert built["inserted"] == 4 * 5 and built["bank"]["segment_len"] == 8 and built["entries"] == 20
    assert built["bank"]["feature_space"] == out["feature_space"]


def test_bad_flag_values_are_one_line_errors(tmp_path, capsys):
    write_episodes(tmp_path / "d.mcap", make_episodes(1))
    rc = main(["train", "--demos", str(tmp_path / "d.mcap"), "--out", str(tmp_path / "p.pt"), "--top-k", "9"])
    assert rc == 2
    assert "ModelConfig.top_k=9" in capsys.readouterr().err


def test_build_memory_into_a_live_memd_with_the_shared_zenoh_flags(tmp_path, capsys, memd):
    write_episodes(tmp_path / "demos.mcap", make_episodes(2))
    ck = tmp_path / "p.pt"
    assert main(["train", "--demos", str(tmp_path / "demos.mcap"), "--out", str(ck), *TINY,
                 "--steps", "3", "--batch-size", "8", "--no-progress"]) == 0
    fs = json.loads(capsys.readouterr().out)["feature_space"]
    assert main(["build-memory", "--ckpt", str(ck), "--demos", str(tmp_path / "demos.mcap"),
                 "--connect", memd.endpoint, "--mode", "peer", "--bank", "remote"]) == 0
    built = json.loads(capsys.readouterr().out)
    assert built["entries"] == 20
    st = memd.client().stats("remote")
    assert st["entries"] == 20 and st["schema"]["feature_space"] == fs


def test_exit_status_refused_is_1_and_no_server_is_3(tmp_path, capsys, memd):
    from skillmemo.memory_server.process import free_port
    from skillmemo.protocol.schema import BankSchema

    write_episodes(tmp_path / "demos.mcap", make_episodes(1))
    ck = tmp_path / "p.pt"
    assert main(["train", "--demos", str(tmp_path / "demos.mcap"), "--out", str(ck), *TINY,
                 "--steps", "2", "--batch-size", "8", "--no-progress"]) == 0
    memd.client().create_bank(BankSchema("taken", 3, 2, 2, "another-encoder"))
    build = ["build-memory", "--ckpt", str(ck), "--demos", str(tmp_path / "demos.mcap"), "--mode", "peer", "--bank", "taken"]
    assert main([*build, "--connect", memd.endpoint]) == 1  # the bank exists with another schema
    assert "refused" in capsys.readouterr().err
    assert memd.client().stats("taken")["entries"] == 0
    assert main([*build, "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "0.3"]) == 3
    assert "is skillmemo-memd running" in capsys.readouterr().err


def test_build_memory_flags_name_one_memory_spec():
    from skillmemo.policy_client.cli import build_parser, memory_spec

    def spec(*flags):
        return memory_spec(build_parser().parse_args(["build-memory", "--ckpt", "c", "--demos", "d", *flags]))

    assert spec() == "local"
    assert spec("--memory", "zenoh:tcp/10.0.0.2:7447") == "zenoh:tcp/10.0.0.2:7447"
    assert spec("--data", "/tmp/bank") == "local:/tmp/bank"
    assert spec("--connect", "tcp/a:1", "--connect", "tcp/b:2") == "zenoh:tcp/a:1,tcp/b:2"
    assert spec("--config", "robot.json5") == "zenoh:robot.json5"
    with pytest.raises(ValueError, match="give one of --memory, --data, --connect, --config"):
        spec("--data", "/tmp/bank", "--connect", "tcp/a:1")
    with pytest.raises(ValueError, match="--listen"):
        spec("--listen", "tcp/0.0.0.0:7447")


def test_build_memory_opens_the_spec_through_open_memory(tmp_path):
    from skillmemo.policy_client.cli import _memory, build_parser

    def mem(*flags):
        return _memory(build_parser().parse_args(["build-memory", "--ckpt", "c", "--demos", "d", *flags]))

    with mem("--memory", f"local:{tmp_path / 'bank'}") as m:
        assert not m.remote and m.store is not None
    with pytest.raises(ValueError, match="memory spec 'zenoh:nowhere'.*accepted forms"):
        mem("--memory", "zenoh:nowhere")
    with pytest.raises(ValueError, match="--mode peer applies only to a remote memory"):
        mem("--data", str(tmp_path / "bank"), "--mode", "peer")
