"""open_memory finds the in-process memory through the skillmemo.memory entry point, and says
clearly when an implementation is not registered or is not a Memory."""

import pytest

from skillmemo.client.factory import implementation
from skillmemo.protocol.interface import Memory


def test_local_is_registered_and_is_a_memory():
    cls = implementation("local")
    assert issubclass(cls, Memory) and cls.__name__ == "LocalMemory"


@pytest.mark.parametrize("name,why", [("nope", "entry point in group 'skillmemo.memory'"),
                                      ("builtins:dict", "give the name of an entry point")])
def test_unknown_or_dotted_names_are_refused(name, why):
    with pytest.raises(ValueError, match=why):
        implementation(name)
