import pytest

from skillmemo.protocol import keys
from skillmemo.protocol.errors import ErrorCode, MemoryRejected


def test_keys_are_versioned_and_parse_back():
    k = keys.bank_key("skills-1", "retrieve")
    assert k == "skillmemo/v1/skills-1/retrieve"
    assert keys.parse_bank_key(k) == ("skills-1", "retrieve")
    assert keys.admin_key("stats") == "skillmemo/v1/_admin/stats"
    assert keys.memd_liveliness("abc") == "skillmemo/v1/_alive/memd/abc"


@pytest.mark.parametrize("name", ["", "_admin", "a/b", "a*", "x" * 65, "has space", "**"])
def test_bad_bank_names_rejected(name):
    with pytest.raises(MemoryRejected) as ei:
        keys.bank_key(name, "insert")
    assert ei.value.code is ErrorCode.BAD_REQUEST


def test_unknown_op_is_a_programming_error():
    with pytest.raises(ValueError):
        keys.bank_key("b", "drop_all")


def test_foreign_key_rejected():
    with pytest.raises(MemoryRejected):
        keys.parse_bank_key("skillmemo/v2/b/insert")
