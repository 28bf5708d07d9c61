"""A user's mistakes with skillmemo-memd and skillmemo-mem: one line that says what is wrong and
what to do, the project's exit status (tests/test_exit_codes.py), no traceback, nothing changed.

Each case is one a newcomer hit (issue 18, point 4).  memd runs as its real console script
(its main installs signal handlers); skillmemo-mem runs in-process where it can.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skillmemo.memory_server.process import free_port
from skillmemo.protocol.schema import BankSchema, Provenance


def script(name: str) -> str:
    return shutil.which(name) or str(Path(sys.executable).with_name(name))


def run(*cmd, timeout=120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout, **kw)


def one_line_error(p: subprocess.CompletedProcess, code: int) -> str:
    """The stderr of a failed command: exit ``code``, no traceback, no Rust source path, and the
    error in one line (memd logs it with a timestamp prefix)."""
    assert p.returncode == code, (p.returncode, p.stderr)
    assert "Traceback" not in p.stderr, p.stderr
    assert ".rs:" not in p.stderr, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    return lines[0]


def status(main, argv) -> int:
    try:
        return main(argv)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else 1


# ---------------------------------------------------------------------------- skillmemo-memd --data
def memd(data, *extra):
    return run(script("skillmemo-memd"), "--data", data, "--listen", f"tcp/127.0.0.1:{free_port()}", *extra, timeout=60)


def test_memd_data_is_a_file(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    line = one_line_error(memd(f), 2)
    assert str(f) in line and "not a directory" in line
    assert f.read_text() == "x"


def test_memd_data_under_a_file(tmp_path):
    f = tmp_path / "afile"
    f.write_text("x")
    line = one_line_error(memd(f / "sub"), 2)
    assert str(f / "sub") in line and "not a directory" in line


def _as_unprivileged(cmd: list[str]) -> list[str]:
    """``cmd`` run without the privilege to ignore file permissions: as root, with
    CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH and CAP_FOWNER dropped (setpriv); a non-root user
    needs nothing."""
    if os.geteuid() != 0:
        return cmd
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("running as root without setpriv: cannot make a directory read-only to memd")
    return [setpriv, "--bounding-set=-dac_override,-dac_read_search,-fowner", *cmd]


def test_memd_data_read_only(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        probe = run(*_as_unprivileged(["touch", str(ro / "probe")]), timeout=30)
        if probe.returncode == 0:
            pytest.skip("this user can write into a read-only directory")
        for data in (ro, ro / "sub"):
            p = run(*_as_unprivileged([script("skillmemo-memd"), "--data", str(data), "--listen", f"tcp/127.0.0.1:{free_port()}"]),
                    timeout=60)
            line = one_line_error(p, 2)
            assert "permission denied" in line.lower() and str(ro) in line
    finally:
        ro.chmod(0o755)
    assert list(ro.iterdir()) == []


# ---------------------------------------------------------------------------- --config
@pytest.mark.parametrize("text,what", [
    ('{mode: "client", connect: {endpoints: [', "line"),  # malformed json5
    ("{mode: 5}", "expected either 'router'"),  # wrong type
    ('{connect: {endpoints: "tcp/127.0.0.1:7447"}}', "endpoints"),
    ("{mood: 'client'}", "mood"),  # unknown field
])
def test_bad_zenoh_config_is_one_line_for_mem_and_memd(tmp_path, text, what):
    cfg = tmp_path / "z.json5"
    cfg.write_text(text)
    line = one_line_error(run(script("skillmemo-mem"), "--config", cfg, "banks", timeout=60), 2)
    assert str(cfg) in line and what in line
    line = one_line_error(memd(tmp_path / "data", "--config", cfg), 2)
    assert str(cfg) in line and what in line


# ---------------------------------------------------------------------------- export, import
@pytest.fixture
def filled(memd):
    c = memd.client()
    c.create_bank(BankSchema("skills", 8, 3, 4, "fs"))
    rng = np.random.default_rng(0)
    c.insert("skills", rng.normal(size=(40, 8)), rng.dirichlet(np.ones(3), size=(40, 4)), Provenance("r", "t", "e"), "fs")
    return memd


def mem(memd_proc, *args):
    return run(script("skillmemo-mem"), "--mode", "peer", "--connect", memd_proc.endpoint, "--timeout", "20", *args)


def test_export_to_an_existing_directory(filled, tmp_path):
    d = tmp_path / "out"
    d.mkdir()
    line = one_line_error(mem(filled, "export", "skills", d), 2)
    assert "is a directory" in line and str(d) in line
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".partial")]  # none left beside it
    assert list(d.iterdir()) == []


def test_export_into_a_missing_directory(filled, tmp_path):
    line = one_line_error(mem(filled, "export", "skills", tmp_path / "nope" / "s.mcap"), 2)
    assert "nope" in line
    assert not (tmp_path / "nope").exists()


@pytest.mark.parametrize("damage", ["flip", "zero"])
def test_import_of_a_damaged_export(filled, tmp_path, damage):
    f = tmp_path / "s.mcap"
    assert mem(filled, "export", "skills", f).returncode == 0
    data = bytearray(f.read_bytes())
    mid = len(data) // 2
    if damage == "flip":
        for i in range(mid, mid + 64, 3):
            data[i] ^= 0xFF
    else:
        data[mid : mid + 512] = bytes(512)
    f.write_bytes(bytes(data))
    line = one_line_error(mem(filled, "import", f, "--as", "copy"), 2)
    assert "cannot read bank export" in line and str(f) in line
    assert [b.name for b in filled.client().list_banks()] == ["skills"]  # nothing half-imported


# ---------------------------------------------------------------------------- no server
def test_refused_connection_fails_fast_in_one_line():
    # a 600 s --timeout: only failing at once on the refused connection ends this within the guard
    port = free_port()
    p = run(script("skillmemo-mem"), "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "600", "stats", timeout=120)
    line = one_line_error(p, 3)
    assert f"tcp/127.0.0.1:{port}" in line and "is skillmemo-memd running" in line
    assert "retrying" not in line


# ---------------------------------------------------------------------------- flags
def test_misspelt_flag_says_unknown_option_and_the_nearest(capsys):
    from skillmemo.memory_server.cli import main

    assert status(main, ["--conect", "tcp/127.0.0.1:7447", "stats"]) == 2
    err = capsys.readouterr().err
    assert "unknown option --conect" in err and "did you mean --connect" in err
    assert "invalid choice" not in err
    assert status(main, ["stats", "--jsn"]) == 2
    assert "did you mean --json" in capsys.readouterr().err
    assert status(main, ["prune", "b", "--min-failure-ratio", "0.5"]) == 2
    assert "did you mean --failure-ratio" in capsys.readouterr().err


# ---------------------------------------------------------------------------- banks, names
def test_banks_says_when_there_are_none_and_names_the_nearest(memd, capsys):
    from skillmemo.memory_server.cli import main

    at = ["--mode", "peer", "--connect", memd.endpoint, "--timeout", "20"]
    assert status(main, [*at, "banks"]) == 0
    assert capsys.readouterr().out.strip() == "no banks (create one with skillmemo-mem create, or skillmemo-policy build-memory)"
    memd.client().create_bank(BankSchema("skills", 8, 3, 4, "fs"))
    assert status(main, [*at, "stats", "skils"]) == 1
    err = capsys.readouterr().err
    assert "unknown_bank" in err and "did you mean 'skills'?" in err and len(err.strip().splitlines()) == 1
    assert status(main, [*at, "ls", "zzzzzz"]) == 1
    err = capsys.readouterr().err
    assert "did you mean" not in err and "skillmemo-mem banks" in err


def test_bank_exists_names_the_cli_flag(memd, capsys):
    from skillmemo.memory_server.cli import main

    at = ["--mode", "peer", "--connect", memd.endpoint, "--timeout", "20"]
    create = [*at, "create", "b", "--dim", "4", "--experts", "2", "--segment-len", "3", "--feature-space", "fs"]
    assert status(main, create) == 0
    capsys.readouterr()
    assert status(main, create) == 1
    err = capsys.readouterr().err
    assert "bank_exists" in err and "--exist-ok" in err and "pass exist_ok" not in err
    assert status(main, [*create, "--exist-ok"]) == 0
