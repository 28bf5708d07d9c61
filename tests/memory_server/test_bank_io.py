"""Bank export and import through MCAP, in-process, with garbage files refused."""

import numpy as np
import pytest

from skillmemo.memory_server.bank_io import BankFileError, export_bank, import_bank, read_bank_file
from skillmemo.memory_server.local import LocalMemory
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
