"""Bank export and import through MCAP, in-process, with garbage files refused."""

import numpy as np
import pytest

from skillmemo.memory_server.bank_io import BankFileError, export_bank, import_bank, read_bank_file
from skillmemo.memory_server.local import LocalMemory
from skillmemo.protocol.errors import MemoryRejected
from skillmemo.protocol.schema import BankSchema, Provenance


def test_round_trip_between_memories(tmp_path):
    rng = np.random.default_rng(0)
    src = LocalMemory()
    src.create_bank(BankSchema("s", 8, 3, 4, "fs", capacity=3000, delta=0.3))
    provs = [Provenance(f"r{i % 3}", f"task{i % 5}", f"ep{i}", 1e9 + i) for i in range(2500)]
    src.insert("s", rng.normal(size=(2500, 8)), rng.dirichlet(np.ones(3), size=(2500, 4)), provs, "fs")
    f = tmp_path / "s.mcap"
    assert export_bank(src, "s", f) == 2500
    assert not (tmp_path / "s.mcap.partial").exists()
    dst = LocalMemory(tmp_path / "dst")
    schema, ids = import_bank(dst, f)
    assert schema == src.list_banks()[0] and len(ids) == 2500
    a = src.entries("s", limit=3000, with_arrays=True)
    b = dst.entries("s", limit=3000, with_arrays=True)
    for x, y in zip(a, b):
        assert x.provenance == y.provenance
        np.testing.assert_array_equal(x.key, y.key)
        np.testing.assert_array_equal(x.value, y.value)
    dst.close()


@pytest.mark.parametrize("content", [b"", b"hello", b"not an mcap file at all", b"\x89MCAP0\r\n" + b"\x00" * 40])
def test_garbage_file_refused(tmp_path, content):
    f = tmp_path / "bad.mcap"
    f.write_bytes(content)
    with pytest.raises(BankFileError):
        read_bank_file(f)


def test_truncated_export_refused(tmp_path):
    src = LocalMemory()
    src.create_bank(BankSchema("s", 8, 3, 4, "fs"))
    rng = np.random.default_rng(1)
    src.insert("s", rng.normal(size=(50, 8)), rng.dirichlet(np.ones(3), size=(50, 4)), Provenance(), "fs")
    f = tmp_path / "s.mcap"
    export_bank(src, "s", f)
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    dst = LocalMemory()
    with pytest.raises(BankFileError):
        import_bank(dst, f)
    assert dst.list_banks() == []  # nothing half-imported


def test_large_entries_export_and_import_through_memd(memd, tmp_path):
    """A bank of entries of 256 KB each, whose 1000-entry page would be 32x the message limit:
    export pages and import batches are sized in bytes, so both go through a real memd (and an
    insert of 40 of them, over the limit, is split by the client)."""
    from skillmemo.memory_server.bank_io import PAGE, entry_bytes, page_size
    from skillmemo.protocol import limits

    d, N, L, n = 8, 64, 1024, 80  # 80 x 256 KB = 20 MB: over the limit even as one page
    schema = BankSchema("big", d, N, L, "fs", capacity=1000)
    assert PAGE * entry_bytes(schema) > 3.9 * limits.MAX_PAYLOAD_BYTES and n * 4 * L * N > limits.MAX_PAYLOAD_BYTES
    assert page_size(schema) * entry_bytes(schema) <= limits.MAX_PAYLOAD_BYTES // 2
    c = memd.client(timeout=60)
    c.create_bank(schema)
    rng = np.random.default_rng(0)
    keys = rng.normal(size=(n, d)).astype(np.float32)
    for i in range(0, n, 40):
        vals = rng.dirichlet(np.ones(N), size=(40, L)).astype(np.float32)  # (40, L, N)
        c.insert("big", keys[i : i + 40], vals, [Provenance("r", "t", f"e{j}", 1e9 + j) for j in range(i, i + 40)], "fs")
    f = tmp_path / "big.mcap"
    assert export_bank(c, "big", f) == n
    schema2, ids = import_bank(c, f, rename="big2")
    assert len(ids) == n and c.stats("big2")["entries"] == n
    src = {e.provenance.episode: e.id for e in c.entries("big", limit=n)}
    dst = {e.provenance.episode: e.id for e in c.entries("big2", limit=n)}
    assert src.keys() == dst.keys()
    for ep in ("e0", "e39", f"e{n - 1}"):
        a, b = c.entry("big", src[ep]), c.entry("big2", dst[ep])
        assert a.provenance == b.provenance
        np.testing.assert_array_equal(a.key, b.key)
        np.testing.assert_array_equal(a.value, b.value)


def test_export_clamps_out_of_range_creation_times(tmp_path):
    """An entry stored before timestamps were bounded (created=1e300) still exports; its log time
    is clamped to MCAP's uint64 range, and the file keeps the stored value."""
    from skillmemo.memory_server.bank import Bank

    mem = LocalMemory()
    mem.create_bank(BankSchema("s", 4, 2, 3, "fs"))
    mem.insert("s", np.ones((2, 4)) + np.eye(2, 4), np.full((2, 3, 2), 0.5), Provenance("r"), "fs")
    b: Bank = mem.bank("s")
    b._created[:2] = [1e300, 2e11]  # as a store written before the bound would load it
    f = tmp_path / "s.mcap"
    assert export_bank(mem, "s", f) == 2
    schema, entries = read_bank_file(f)
    assert sorted(e.provenance.created for e in entries) == [2e11, 1e300]
    with pytest.raises(MemoryRejected, match="provenance.created=1e"):
        import_bank(LocalMemory(), f)  # an import is a new insert: the bound applies


def _bank_with_entries(n: int = 100, seed: int = 0) -> LocalMemory:
    rng = np.random.default_rng(seed)
    mem = LocalMemory()
    mem.create_bank(BankSchema("s", 8, 3, 4, "fs", capacity=1000))
    provs = [Provenance(f"r{i % 3}", "t", f"ep{i}", 1e9 + i) for i in range(n)]
    mem.insert("s", rng.normal(size=(n, 8)), rng.dirichlet(np.ones(3), size=(n, 4)), provs, "fs")
    return mem


def test_importing_a_file_again_adds_nothing(tmp_path):
    src = _bank_with_entries()
    f = tmp_path / "s.mcap"
    export_bank(src, "s", f)
    dst = LocalMemory(tmp_path / "dst")
    _, first = import_bank(dst, f)
    assert len(first) == 100
    for _ in range(2):
        _, again = import_bank(dst, f, max_message_bytes=20_000)  # other pages: identity is per entry
        assert again == [] and dst.stats("s")["entries"] == 100
    dst.close()
    dst = LocalMemory(tmp_path / "dst")  # also after a restart (nothing lives in RAM only)
    assert import_bank(dst, f)[1] == [] and dst.stats("s")["entries"] == 100
    dst.close()


def test_an_import_cut_short_is_completed_by_the_next(tmp_path):
    src = _bank_with_entries()
    f = tmp_path / "s.mcap"
    export_bank(src, "s", f)
    dst = LocalMemory()
    dst.create_bank(src.list_banks()[0])
    part = src.entries("s", 0, 37, with_arrays=True)  # as if the first import stopped after 37 entries
    dst.insert("s", np.stack([e.key for e in part]), np.stack([e.value for e in part]), [e.provenance for e in part], "fs")
    _, ids = import_bank(dst, f)
    assert len(ids) == 63 and dst.stats("s")["entries"] == 100
    got = sorted(e.provenance.episode for e in dst.entries("s", limit=1000))
    assert got == sorted(f"ep{i}" for i in range(100))


def test_import_identity_is_content_and_provenance(tmp_path):
    """An entry differing only in its value, or only in its creation time, is another entry; a
    file that holds one entry twice is imported as two copies, once."""
    src = _bank_with_entries(n=3)
    e = src.entry("s", 1)
    src.insert("s", e.key, e.value, e.provenance, "fs")  # the same entry twice in the source bank
    src.insert("s", e.key, e.value[::-1], e.provenance, "fs")  # same provenance, another value
    src.insert("s", e.key, e.value, Provenance(e.provenance.robot_id, e.provenance.task, e.provenance.episode, 2e9), "fs")
    f = tmp_path / "s.mcap"
    assert export_bank(src, "s", f) == 6
    dst = LocalMemory()
    assert len(import_bank(dst, f)[1]) == 6
    assert import_bank(dst, f)[1] == [] and dst.stats("s")["entries"] == 6
    # into a bank that holds one copy of the doubled entry already: the second copy is added
    dst2 = LocalMemory()
    dst2.create_bank(src.list_banks()[0])
    dst2.insert("s", e.key, e.value, e.provenance, "fs")
    assert len(import_bank(dst2, f)[1]) == 5 and dst2.stats("s")["entries"] == 6


def test_cli_import_three_times_through_memd(memd, tmp_path):
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    src = _bank_with_entries()
    f = tmp_path / "s.mcap"
    export_bank(src, "s", f)
    exe = shutil.which("skillmemo-mem") or str(Path(sys.executable).with_name("skillmemo-mem"))
    counts = []
    for _ in range(3):
        p = subprocess.run([exe, "--connect", memd.endpoint, "--timeout", "10", "import", str(f)],
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        counts.append(memd.client().stats("s")["entries"])
    assert counts == [100, 100, 100]
    assert "imported 0 entries" in p.stdout
def test_export_never_replaces_what_is_not_a_regular_file(tmp_path):
    """An export's atomic rename would replace a directory entry of any kind (as root, a device
    node: ``export b /dev/full`` did): anything but a regular file is refused and left alone."""
    import os

    src = LocalMemory()
    src.create_bank(BankSchema("s", 4, 2, 3, "fs"))
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    for target in (fifo, tmp_path):
        with pytest.raises(BankFileError, match="not a regular file"):
            export_bank(src, "s", target)
    assert fifo.is_fifo() and not list(tmp_path.glob("*.partial"))
