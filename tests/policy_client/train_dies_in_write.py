"""Run ``skillmemo-policy train`` (argv as given) and die by SIGKILL in the middle of its N-th
training-state write: the temp file cut to half its bytes, not yet renamed.  N is the env
variable DIE_IN_WRITE (1 = the first write).  Used by tests/policy_client/test_train_state.py."""

import os
import signal
import sys

from skillmemo.policy_client import train_state
from skillmemo.policy_client.cli import main

calls = {"n": 0}
real_fsync = os.fsync
die_at = int(os.environ["DIE_IN_WRITE"])


def fsync_then_die(fd):
    name = os.readlink(f"/proc/self/fd/{fd}") if os.path.exists(f"/proc/self/fd/{fd}") else ""
    if ".state.pt.tmp-" in name:
        calls["n"] += 1
        if calls["n"] == die_at:
            size = os.fstat(fd).st_size
            os.ftruncate(fd, size // 2)  # the write got half way
            os.kill(os.getpid(), signal.SIGKILL)
    return real_fsync(fd)


train_state.os.fsync = fsync_then_die  # the module's os is the process's os: patched for the write only here
sys.exit(main(sys.argv[1:]))
