"""One exit-status convention for every SkillMemo command line.

    0  success
    1  the server refused the request (MemoryRejected)
    2  bad usage or a bad value (argparse errors, ValueError; memd: also a locked data dir)
    3  no server answered (MemoryUnavailable)

``main(argv)`` runs in-process where it can (argparse's usage errors raise SystemExit(2));
memd, whose main installs signal handlers, runs as the real console script.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from skillmemo.memory_server.process import free_port


def status(main, argv) -> int:
    """The exit status ``sys.exit(main(argv))`` would give."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else 1


def script(name: str) -> str:
    return shutil.which(name) or str(Path(sys.executable).with_name(name))


# ---------------------------------------------------------------------------- skillmemo-mem
def test_mem_success_refused_and_bad_values(memd, tmp_path, capsys):
    from skillmemo.memory_server.cli import main

    at = ["--mode", "peer", "--connect", memd.endpoint, "--timeout", "10"]
    assert status(main, [*at, "create", "b", "--dim", "4", "--experts", "2", "--segment-len", "3", "--feature-space", "fs"]) == 0
    assert status(main, [*at, "stats"]) == 0
    assert "b" in capsys.readouterr().out
    # refused by the server: 1, and nothing changed
    assert status(main, [*at, "stats", "nope"]) == 1
    assert "unknown_bank" in capsys.readouterr().err
    assert status(main, [*at, "create", "b", "--dim", "8", "--experts", "2", "--segment-len", "3", "--feature-space", "fs"]) == 1
    assert "bank_exists" in capsys.readouterr().err
    assert memd.client().list_banks()[0].key_dim == 4
    # bad usage: 2
    assert status(main, [*at]) == 2  # no command
    assert status(main, [*at, "frobnicate"]) == 2
    assert status(main, [*at, "prune", "b", "--older-than", "3x"]) == 2
    assert status(main, [*at, "show", "b", "one"]) == 2
    # a bad value: 2
    assert status(main, ["--connect", memd.endpoint, "--timeout", "-1", "stats"]) == 2
    assert "timeout=-1.0" in capsys.readouterr().err
    not_an_export = tmp_path / "x.mcap"
    not_an_export.write_text("hello")
    assert status(main, [*at, "import", str(not_an_export)]) == 2
    assert "cannot read bank export" in capsys.readouterr().err
    assert status(main, [*at, "import", str(tmp_path / "missing.mcap")]) == 2
    assert [s.name for s in memd.client().list_banks()] == ["b"]


def test_mem_no_server_is_3(capsys):
    from skillmemo.memory_server.cli import main

    assert status(main, ["--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "0.3", "stats"]) == 3
    assert "is skillmemo-memd running" in capsys.readouterr().err


# ---------------------------------------------------------------------------- skillmemo-memd
def test_memd_bad_values_are_2(capsys):
    from skillmemo.memory_server.daemon import main

    for argv, field in ((["--workers", "0"], "MemdConfig.workers=0"),
                        (["--half-life", "-5"], "MemdConfig.half_life_s=-5.0"),
                        (["--flush-interval", "nan"], "MemdConfig.flush_interval_s=nan"),
                        (["--log-level", "LOUD"], "MemdConfig.log_level='LOUD'"),
                        (["--data", ""], "MemdConfig.data=''")):
        assert status(main, argv) == 2, argv
        assert field in capsys.readouterr().err
    assert status(main, ["--workers", "four"]) == 2
    assert status(main, ["--config", "/nonexistent.json5"]) == 2
    assert status(main, ["--bogus"]) == 2


def test_memd_locked_data_dir_is_2_and_clean_stop_is_0(memd):
    p = subprocess.run([script("skillmemo-memd"), "--data", str(memd.data_dir), "--listen", f"tcp/127.0.0.1:{free_port()}"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "in use by another skillmemo-memd" in p.stderr
    assert memd.client().list_banks() == []  # the running one is unharmed
    assert memd.stop() == 0


# ---------------------------------------------------------------------------- skillmemo-sim
def test_sim_bad_usage_and_values_are_2(tmp_path, capsys):
    pytest.importorskip("pybullet")
    from skillmemo.sim_bridge.cli import main

    assert status(main, []) == 2
    assert status(main, ["collect", "--tasks", "comp1", "--episodes", "many", "--out", str(tmp_path)]) == 2
    assert status(main, ["collect", "--tasks", "lemon->sink", "--episodes", "1", "--out", str(tmp_path / "d")]) == 2
    assert "sink" in capsys.readouterr().err
    assert status(main, ["view", str(tmp_path / "missing.mcap")]) == 2
    assert not (tmp_path / "d").exists()


# ---------------------------------------------------------------------------- skillmemo-policy, skillmemo-study
def test_policy_bad_usage_and_values_are_2(tmp_path, capsys):
    from skillmemo.policy_client.cli import main

    assert status(main, []) == 2
    assert status(main, ["train", "--demos", "d"]) == 2  # --out missing
    assert status(main, ["train", "--demos", "d", "--out", "p.pt", "--n-experts", "two"]) == 2
    assert status(main, ["build-memory", "--ckpt", "c", "--demos", "d", "--bank", "x", "--insert-batch", "1.5"]) == 2
    pytest.importorskip("torch")
    assert status(main, ["info", "--ckpt", str(tmp_path / "missing.pt")]) == 2


def test_study_bad_usage_and_values_are_2(tmp_path, capsys):
    from skillmemo.study.cli import main

    assert status(main, []) == 2  # --out missing
    assert status(main, ["--out", str(tmp_path), "--preset", "huge"]) == 2
    capsys.readouterr()
    # (there is no --set: argparse's "unrecognized arguments: --set train_steps=0" matched the check below by echo)
    assert status(main, ["--out", str(tmp_path), "--set", "train_steps=0"]) == 2
    assert "unknown option --set" in capsys.readouterr().err
    assert status(main, ["--out", str(tmp_path), "--train-steps", "0"]) == 2
    assert "train_steps=0" in capsys.readouterr().err


def test_console_scripts_are_installed():
    for name in ("skillmemo-mem", "skillmemo-memd", "skillmemo-sim", "skillmemo-policy", "skillmemo-study", "skillmemo-robot"):
        p = subprocess.run([script(name), "--help"], capture_output=True, text=True, timeout=120)
        assert p.returncode == 0 and "usage:" in p.stdout, name
