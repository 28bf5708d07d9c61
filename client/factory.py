"""``open_memory(spec)``: the one way callers open a :class:`~skillmemo.protocol.interface.Memory`.

Specs::

    local                        in-process, RAM only            LocalMemory()
    local:/path/to/dir           in-process, durable             LocalMemory("/path/to/dir")
    zenoh:tcp/127.0.0.1:7447     a remote memd (Zenoh client)    MemoryClient(connect=..., mode="client")
    zenoh:tcp/a:7447,tcp/b:7447  several endpoints
    zenoh:/etc/robot.json5       a Zenoh JSON5 config file       MemoryClient(zenoh_args=ZenohArgs(config=...))
    /etc/robot.json5             the same (any path ending in .json5)
    zenoh-shards:tcp/127.0.0.1:7447#a,b,c   a bank sharded over memd shards a, b, c   ShardedMemory(["a", "b", "c"], ...)
    zenoh-shards:/etc/robot.json5#a,b,c     the same through a Zenoh config file

Keyword overrides: ``timeout`` (the client's default per-call deadline, seconds; validated and
ignored by a local memory) and ``mode`` (the Zenoh mode of a remote one; default ``client`` for
an endpoint, the file's own for a config file).

The in-process implementation, ``LocalMemory``, belongs to the memory server package, which
this package may not import (imports only go down).  It is found through the package entry-point group
``skillmemo.memory`` (name ``local``), declared in pyproject.toml and looked up with
:mod:`importlib.metadata`: the dependency stays one of installed metadata rather than of code,
a deployment without the server (a robot image) gets a clear error instead of an ImportError
deep inside, and another distribution could register its own implementation under another name.

Example::

    from skillmemo.client.factory import open_memory
    with open_memory("local") as mem:
        print(mem.list_banks())
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from skillmemo.protocol.contracts import load_factory
from skillmemo.protocol.errors import MemoryRejected
from skillmemo.protocol.interface import Memory, check_timeout

ENTRY_POINT_GROUP = "skillmemo.memory"
SPEC_FORMS = ("local", "local:/path/to/dir", "zenoh:tcp/HOST:PORT[,tcp/HOST:PORT...]", "zenoh:/path/config.json5",
              "/path/config.json5", "zenoh-shards:tcp/HOST:PORT[,...]#SHARD,SHARD...", "zenoh-shards:/path/config.json5#SHARD,...")
_ENDPOINT_RE = re.compile(r"^[a-z][a-z0-9+-]*/\S+$")  # tcp/127.0.0.1:7447, tls/host:7447, ...


def _bad(spec, why: str) -> ValueError:
    return ValueError(f"memory spec {spec!r} {why}; accepted forms: {', '.join(SPEC_FORMS)}")


def implementation(name: str) -> type[Memory]:
    """The Memory class registered under ``name`` in the ``skillmemo.memory`` entry-point group."""
    if ":" in name:
        raise ValueError(f"memory implementation {name!r}: give the name of an entry point in {ENTRY_POINT_GROUP!r}")
    try:
        cls = load_factory(name, what="memory implementation", group=ENTRY_POINT_GROUP)
    except ValueError as e:
        raise ValueError(f"{e} (is the skillmemo distribution with its memory server installed? pip install -e .)") from None
    if not (isinstance(cls, type) and issubclass(cls, Memory)):
        raise ValueError(f"entry point {ENTRY_POINT_GROUP}:{name} is {cls!r}, not a Memory class")
    return cls


def _check_timeout(timeout) -> float | None:
    try:
        return check_timeout(timeout)
    except MemoryRejected as exc:
        raise ValueError(exc.message) from None


def open_memory(spec: str | os.PathLike, *, timeout: float | None = None, mode: str | None = None) -> Memory:
    """Open the memory ``spec`` names (see the module docstring); the caller closes it.

    Bad specs raise ValueError naming the spec and the accepted forms.
    """
    if isinstance(spec, os.PathLike):
        spec = os.fspath(spec)
    if not isinstance(spec, str) or not spec.strip():
        raise _bad(spec, "is not a non-empty string")
    t = _check_timeout(timeout)
    kind, sep, rest = spec.partition(":")
    if spec.endswith(".json5") and kind != "local":
        kind, rest = "zenoh", (rest if kind == "zenoh" else spec)
    if kind == "local":
        if mode is not None:
            raise _bad(spec, f"is in-process: mode={mode!r} applies only to zenoh specs")
        if sep and not rest:
            raise _bad(spec, "has an empty directory after 'local:'")
        cls = implementation("local")
        return cls(rest) if rest else cls()
    if kind == "zenoh-shards":
        return _open_shards(spec, rest, t, mode)
    if kind != "zenoh":
        raise _bad(spec, f"has an unknown kind {kind!r}")
    if not rest:
        raise _bad(spec, "names no endpoint or config file after 'zenoh:'")
    from .client import MemoryClient  # (zenoh is imported only when a remote memory is opened)
    from .session import ZenohArgs

    kw = {} if t is None else {"timeout": t}
    if rest.endswith(".json5"):
        if not Path(rest).is_file():
            raise _bad(spec, f"names the Zenoh config file {rest!r}, which does not exist")
        return MemoryClient(zenoh_args=ZenohArgs(mode=mode, config=rest), **kw)
    endpoints = [e.strip() for e in rest.split(",")]
    for ep in endpoints:
        if not _ENDPOINT_RE.match(ep):
            raise _bad(spec, f"has {ep!r}, which is neither a Zenoh endpoint (tcp/HOST:PORT) nor a .json5 config file")
    return MemoryClient(zenoh_args=ZenohArgs(mode=mode or "client", connect=endpoints), **kw)


def _open_shards(spec: str, rest: str, t: float | None, mode: str | None) -> Memory:
    """``zenoh-shards:<endpoints or config file>#<shard>,<shard>...`` -> ShardedMemory."""
    where, sep, names = rest.rpartition("#")
    if not sep or not names.strip():
        raise _bad(spec, "names no shards: end it with '#' and the shard names, e.g. '#a,b,c'")
    if not where:
        raise _bad(spec, "names no endpoint or config file between 'zenoh-shards:' and '#'")
    from .sharded import ShardedMemory, check_shards
    from .session import ZenohArgs

    try:
        shards = check_shards([n.strip() for n in names.split(",")])
    except ValueError as exc:
        raise _bad(spec, f"has bad shard names ({exc})") from None
    kw = {} if t is None else {"timeout": t}
    if where.endswith(".json5"):
        if not Path(where).is_file():
            raise _bad(spec, f"names the Zenoh config file {where!r}, which does not exist")
        return ShardedMemory(shards, zenoh_args=ZenohArgs(mode=mode, config=where), **kw)
    endpoints = [e.strip() for e in where.split(",")]
    for ep in endpoints:
        if not _ENDPOINT_RE.match(ep):
            raise _bad(spec, f"has {ep!r}, which is neither a Zenoh endpoint (tcp/HOST:PORT) nor a .json5 config file")
    return ShardedMemory(shards, zenoh_args=ZenohArgs(mode=mode or "client", connect=endpoints), **kw)
