"""docs/robot_guide.md's simulation sequence, run as written: memd on the study's data,
skillmemo-robot on the pybullet UR5e, then the same against the UR controller emulator with
the real ur-rtde.

The blocks marked ``<!-- guide-test: sim -->`` are read from the guide and run line by line
(a line whose comment says "leave it running" is a server, started and waited for).  What the test changes, and only
that: the ports (free ones), the emulator's loopback address (one of its own), ``runs/`` (under
a temporary directory), and the ``skillmemo-study`` line, whose output (the checkpoint
``runs/quick/ckpt/comp1/egts-s0.pt`` and memd's data with the bank ``comp1-s0``) is made
small here in the same layout, since the study itself takes minutes."""

from __future__ import annotations

import json
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("pybullet")
pytest.importorskip("airo_models")
pytest.importorskip("rtde_control")
torch = pytest.importorskip("torch")

from skillmemo.memory_server.process import MemdProcess, free_port  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
GUIDE = REPO / "docs" / "robot_guide.md"
BIN = Path(sys.executable).parent


def guide_commands(text: str, marker: str = "<!-- guide-test: sim -->") -> list[str]:
    """The shell lines of the fenced blocks right after ``marker``, continuations joined, comments dropped."""
    out = []
    for m in re.finditer(re.escape(marker) + r"\s*```bash\n(.*?)```", text, re.S):
        block = m.group(1).replace("\\\n", " ")
        out += [ln.strip() for ln in block.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    return out


def _make_study_output(run: Path) -> None:
    """What ``skillmemo-study --out runs/quick`` leaves that the guide uses, made small."""
    from test_policy_memd import MODEL, _episodes, _ready

    from skillmemo.policy_client.checkpoint import save_checkpoint
    from skillmemo.policy_client.config import MemoryBuildConfig, ModelConfig
    from skillmemo.policy_client.memory import build_memory
    from skillmemo.policy_client.model import EGTSPolicy

    torch.manual_seed(0)
    pol = EGTSPolicy(ModelConfig(**MODEL)).eval()
    ckpt = run / "ckpt" / "comp1" / "egts-s0.pt"
    ckpt.parent.mkdir(parents=True)
    save_checkpoint(ckpt, pol)
    memd = MemdProcess(run / "memd").start()
    try:
        client = memd.client(timeout=5.0)
        try:
            _ready(client)
            build_memory(pol, _episodes(), client, MemoryBuildConfig(bank="comp1-s0", segment_len=8, robot_id="demo"))
        finally:
            client.close()
    finally:
        memd.close()


def _wait_port(host: str, port: int, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t_end = time.monotonic() + timeout
    while True:
        assert proc.poll() is None, f"the server exited: {proc.communicate()[1][-2000:]}"
        try:
            socket.create_connection((host, port), timeout=1.0).close()
            return
        except OSError:
            assert time.monotonic() < t_end, f"nothing on {host}:{port} after {timeout:.0f} s"
            time.sleep(0.2)


@pytest.mark.timeout(900)
def test_the_guides_simulation_sequence_runs(tmp_path):
    from test_ur_rtde import _free_loopback_host_with_port

    cmds = guide_commands(GUIDE.read_text())
    assert any(c.startswith("skillmemo-memd") for c in cmds) and sum(c.startswith("skillmemo-robot") for c in cmds) == 2
    assert all("--async-planning" in c for c in cmds if c.startswith("skillmemo-robot"))
    _make_study_output(tmp_path / "runs" / "quick")
    ports = {p: str(free_port()) for p in ("7447", "7460", "7461")}
    emu_host = _free_loopback_host_with_port(30004)
    servers: list[tuple[str, subprocess.Popen]] = []
    try:
        for cmd in cmds:
            if cmd.startswith("skillmemo-study"):
                continue  # made above, in the same layout
            cmd, _, comment = cmd.partition("#")
            background = "leave it running" in comment
            cmd = cmd.strip()
            for old, new in ports.items():
                cmd = cmd.replace(f":{old}", f":{new}")
            cmd = cmd.replace("--host 127.0.0.1", f"--host {emu_host}").replace('"host": "127.0.0.1"', f'"host": "{emu_host}"')
            cmd = re.sub(r"(?<![\w/.])runs/", f"{tmp_path}/runs/", cmd)
            argv = shlex.split(cmd)
            if argv[0] == "python":
                argv[0] = sys.executable
                argv[1] = str(REPO / argv[1])
            elif argv[0].startswith("skillmemo-"):
                argv[0] = str(BIN / argv[0])
            if background:
                proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
                servers.append((argv[0], proc))
                if "skillmemo-memd" in argv[0]:
                    _wait_port("127.0.0.1", int(ports["7447"]), proc)
                else:
                    _wait_port(emu_host, 30004, proc)
                continue
            p = subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=tmp_path)
            assert p.returncode == 0, f"{cmd}\n{p.stdout[-2000:]}\n{p.stderr[-3000:]}"
            if "skillmemo-mem" in argv[0] and "banks" in argv:
                assert "comp1-s0" in p.stdout
            if "skillmemo-robot" in argv[0]:
                log = Path(argv[argv.index("--log") + 1])
                recs = [json.loads(ln) for ln in log.read_text().splitlines()]
                assert len(recs) == 2 and all(r["ended"]["why"] in ("max_steps", "success") for r in recs), recs
                assert all(r["ended"]["sent"] > 0 and r["ended"]["refused"] == 0 for r in recs)
                assert "2 episodes" in p.stderr.splitlines()[-1]
    finally:
        outs = {}
        for name, proc in reversed(servers):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
            try:
                outs[name] = proc.communicate(timeout=60)[0]
            except subprocess.TimeoutExpired:
                proc.kill()
                outs[name] = proc.communicate()[0]
    emu_out = next(o for n, o in outs.items() if n == sys.executable)
    assert "'servoStop'" in emu_out and "'stopScript'" in emu_out and "'servoL'" in emu_out
