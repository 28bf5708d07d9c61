"""client/session.py: Zenoh's runtimes chosen per process (ZenohArgs.runtime, --zenoh-runtime)."""

import json
import os
import subprocess
import sys

import pytest

from skillmemo.client.session import RUNTIMES, ZenohArgs

# In a fresh process (Zenoh reads ZENOH_RUNTIME once, when its runtimes start): two sessions on
# loopback, one query answered, then the names of the process's threads (tokio names its workers
# after their runtime: rx-0, tx-0, app-0, ...).
PROBE = r"""
import json, os, sys, time
from skillmemo.client.session import ZenohArgs
from skillmemo.memory_server.process import free_port
ep = f"tcp/127.0.0.1:{free_port()}"
a = ZenohArgs(mode="peer", listen=[ep], runtime=sys.argv[1]).open()
b = ZenohArgs(mode="peer", connect=[ep], runtime=sys.argv[1]).open()
q = a.declare_queryable("probe/x", lambda query: query.reply(query.key_expr, b"pong"))
got = None
for _ in range(200):
    r = list(b.get("probe/x", timeout=2))
    if r:
        got = r[0].ok.payload.to_bytes().decode()
        break
    time.sleep(0.05)
names = sorted({open(f"/proc/self/task/{t}/comm").read().strip().rsplit("-", 1)[0] for t in os.listdir("/proc/self/task")})
print(json.dumps({"reply": got, "env": os.environ.get("ZENOH_RUNTIME"), "threads": names}))
q.undeclare(); b.close(); a.close()
"""


def _probe(runtime: str, env_runtime: str | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if env_runtime is not None:
        env["ZENOH_RUNTIME"] = env_runtime
    out = subprocess.run([sys.executable, "-c", PROBE, runtime], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads thread names from /proc")
def test_the_compact_runtime_runs_zenoh_on_one_thread_and_still_answers():
    own = _probe("zenoh")
    assert own["reply"] == "pong" and own["env"] is None
    assert "rx" in own["threads"] and "tx" in own["threads"]  # Zenoh's own runtimes
    compact = _probe("compact")
    assert compact["reply"] == "pong" and compact["env"] == RUNTIMES["compact"]
    assert "rx" not in compact["threads"] and "tx" not in compact["threads"] and "app" in compact["threads"]


def test_zenoh_runtime_in_the_environment_wins():
    got = _probe("compact", env_runtime="(rx: (worker_threads: 1))")
    assert got["reply"] == "pong" and got["env"] == "(rx: (worker_threads: 1))"
    assert "rx" in got["threads"]


def test_an_unknown_runtime_is_refused_in_one_line():
    with pytest.raises(ValueError, match=r"runtime='fast' must be one of \['compact', 'zenoh'\]"):
        ZenohArgs(runtime="fast")


def test_every_command_takes_the_flag():
    from skillmemo.memory_server.daemon import parse_args

    assert parse_args(["--data", "/tmp/x", "--zenoh-runtime", "compact"]).zenoh.runtime == "compact"
    assert parse_args(["--data", "/tmp/x"]).zenoh.runtime == "zenoh"
