"""Two client processes inserting and retrieving at once; no acknowledged insert goes missing,
not even when memd is killed with SIGKILL right after."""

import json
import subprocess
import sys
import textwrap

import numpy as np

from skillmemo.protocol.schema import BankSchema

D, N, L = 32, 5, 8

WORKER = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from skillmemo.client.client import MemoryClient
    from skillmemo.protocol.schema import Provenance
    endpoint, robot, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    rng = np.random.default_rng(int(robot[-1]))
    acked = []
    with MemoryClient(endpoint, mode="peer", timeout=10) as c:
        for i in range(n):
            k = rng.normal(size=(2, %(D)d))
            v = rng.dirichlet(np.ones(%(N)d), size=(2, %(L)d))
            acked += c.insert("b", k, v, Provenance(robot, "t", f"ep{i}"), "fs")
            c.retrieve("b", k[0], 8, "fs")
    print(json.dumps(acked))
    """ % {"D": D, "N": N, "L": L}
)


def test_two_processes_no_acknowledged_insert_lost(memd):
    c = memd.client()
    c.create_bank(BankSchema("b", D, N, L, "fs", capacity=10_000))
    procs = [
        subprocess.Popen([sys.executable, "-c", WORKER, memd.endpoint, f"robot{i}", "60"], stdout=subprocess.PIPE, text=True)
        for i in range(2)
    ]
    acked = []
    for p in procs:
        out, _ = p.communicate(timeout=120)
        assert p.returncode == 0
        acked += json.loads(out)
    assert len(acked) == len(set(acked)) == 240
    present = {e.id for e in c.entries("b", limit=10_000)}
    assert set(acked) <= present
    st = c.stats("b")
    assert st["robots"] == {"robot0": 120, "robot1": 120}
    assert st["retrievals"] == 120
    # a crash right after: every acknowledged entry is still there on restart
    memd.kill()
    memd.start()
    c2 = memd.client()
    present = {e.id for e in c2.entries("b", limit=10_000)}
    assert set(acked) <= present
