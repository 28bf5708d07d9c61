"""Every Zenoh key expression SkillMemo uses, built from one versioned prefix.

Server, client and CLI all import this module; nothing else spells a key.

Layout (``<bank>`` matches :data:`NAME_PATTERN`, ``[A-Za-z0-9][A-Za-z0-9_.-]{0,63}``)::

    skillmemo/v1/_admin/banks            GET  list banks          PUT-like: create bank
    skillmemo/v1/_admin/create           GET  create a bank
    skillmemo/v1/_admin/stats            GET  stats of every bank (JSON, readable by any Zenoh tool)
    skillmemo/v1/<bank>/insert           GET  insert a batch of entries
    skillmemo/v1/<bank>/retrieve         GET  top-N retrieval with reliability gate
    skillmemo/v1/<bank>/feedback         GET  episode outcome against entry ids
    skillmemo/v1/<bank>/prune            GET  prune by criteria (or dry run)
    skillmemo/v1/<bank>/delete           GET  delete entries by id
    skillmemo/v1/<bank>/stats            GET  stats of one bank (JSON)
    skillmemo/v1/<bank>/entries          GET  page through entry metadata
    skillmemo/v1/<bank>/entry            GET  one entry with its arrays
    skillmemo/v1/<bank>/usage            GET  uses / failures a sharded client reports after merging
    skillmemo/v1/_alive/memd/<server_id> liveliness token of a running memd

A bank sharded over several memd processes (``skillmemo-memd --shard <shard>``; ``<shard>``
matches :data:`NAME_PATTERN` too) is served under a per-shard prefix instead; a shard's memd
declares its queryable on ``skillmemo/v1/_shard/<shard>/**`` only, so it never answers the
unsharded keys above (an insert there would reach every shard)::

    skillmemo/v1/_shard/<shard>/<bank>/<op>      GET  <op> of BANK_OPS on one shard (insert, feedback, ...)
    skillmemo/v1/_shard/<shard>/_admin/<op>      GET  <op> of ADMIN_OPS on one shard (create, banks, stats)
    skillmemo/v1/_shard/*/<bank>/retrieve        GET  ONE query every shard answers, each on its own key
    skillmemo/v1/_shard/*/<bank>/stats           GET  every shard's stats of one bank (JSON)
    skillmemo/v1/_shard/*/_admin/stats           GET  every shard's stats (JSON, one reply per shard)
    skillmemo/v1/_shard/*/_admin/banks           GET  every shard's banks

A wildcard shard name is for these fan-out reads only (:data:`SHARD_FANOUT_OPS`): a shard
refuses any other op (insert, feedback, usage, delete, prune, entries, entry, create) with
``bad_request`` unless the key names the shard itself, so a write sent to ``_shard/*`` is
stored nowhere instead of on every shard.
    skillmemo/v1/_alive/shard/<shard>/<server_id> liveliness token of the memd serving <shard>

Why the prefix stays ``v1`` while the message schema is v2 (:data:`~skillmemo.protocol.wire.SCHEMA_VERSION`):
the *key layout* above has changed only by additions (the ``usage`` op, the shard keys), the messages incompatibly.  A server on the same keys can
answer an old client's v1 message with ``bad_version`` ("upgrade the client or server"), which
``tests/memory_server/test_bad_inputs.py`` (the "v1 client" payload) and
``tests/memory_server/test_low_latency.py`` check.  Had the prefix moved to ``v2``, an old
client on ``skillmemo/v1/...`` would reach no queryable and just time out, told nothing.
``PROTOCOL_VERSION`` changes only when the key layout does.
"""

from __future__ import annotations

import re

from . import limits
from .errors import ErrorCode, reject

PROTOCOL_VERSION = 1
PREFIX = f"skillmemo/v{PROTOCOL_VERSION}"

ADMIN = "_admin"
ALIVE = "_alive"
SHARD = "_shard"
BANK_OPS = ("insert", "retrieve", "feedback", "prune", "delete", "stats", "entries", "entry", "usage")
ADMIN_OPS = ("create", "banks", "stats")
SHARD_FANOUT_OPS = ("retrieve", "stats", "banks")  # the only ops a shard answers on a wildcard shard name

# bank names, feature-space ids and the name fields of configs: 1 to MAX_NAME_LEN characters
NAME_PATTERN = f"[A-Za-z0-9][A-Za-z0-9_.-]{{0,{limits.MAX_NAME_LEN - 1}}}"
_NAME_RE = re.compile(NAME_PATTERN)


def is_name(name) -> bool:
    """Whether ``name`` is a string matching :data:`NAME_PATTERN` in full (no trailing newline)."""
    return isinstance(name, str) and _NAME_RE.fullmatch(name) is not None


def check_name(name: str, what: str = "bank") -> str:
    """Validate a bank name (also used for feature-space ids); raise MemoryRejected if bad."""
    if not is_name(name):
        raise reject(ErrorCode.BAD_REQUEST, f"{what} name {name!r} must match {NAME_PATTERN}")
    return name


def bank_key(bank: str, op: str) -> str:
    if op not in BANK_OPS:
        raise ValueError(f"unknown bank op {op!r}")
    return f"{PREFIX}/{check_name(bank)}/{op}"


def admin_key(op: str) -> str:
    if op not in ADMIN_OPS:
        raise ValueError(f"unknown admin op {op!r}")
    return f"{PREFIX}/{ADMIN}/{op}"


def parse_bank_key(key: str) -> tuple[str, str]:
    """Split ``skillmemo/v1/<bank>/<op>`` into (bank, op)."""
    parts = str(key).split("/")
    if len(parts) != 4 or "/".join(parts[:2]) != PREFIX:
        raise reject(ErrorCode.BAD_REQUEST, f"not a skillmemo v{PROTOCOL_VERSION} key: {key!r}")
    return parts[2], parts[3]


def memd_liveliness(server_id: str) -> str:
    return f"{PREFIX}/{ALIVE}/memd/{server_id}"


def memd_liveliness_wildcard() -> str:
    return f"{PREFIX}/{ALIVE}/memd/*"


# ---------------------------------------------------------------------------- shards
def _shard_prefix(shard: str) -> str:
    return f"{PREFIX}/{SHARD}/{check_name(shard, 'shard')}"


def shard_bank_key(shard: str, bank: str, op: str) -> str:
    """``skillmemo/v1/_shard/<shard>/<bank>/<op>``: one bank op on one shard."""
    if op not in BANK_OPS:
        raise ValueError(f"unknown bank op {op!r}")
    return f"{_shard_prefix(shard)}/{check_name(bank)}/{op}"


def shard_admin_key(shard: str, op: str) -> str:
    """``skillmemo/v1/_shard/<shard>/_admin/<op>``: one admin op on one shard."""
    if op not in ADMIN_OPS:
        raise ValueError(f"unknown admin op {op!r}")
    return f"{_shard_prefix(shard)}/{ADMIN}/{op}"


def shard_fanout_key(bank: str, op: str = "retrieve") -> str:
    """``skillmemo/v1/_shard/*/<bank>/<op>``: one query that reaches every shard (each replies on
    its own :func:`shard_bank_key`); ``bank`` may be ``_admin`` for an admin op."""
    ops = ADMIN_OPS if bank == ADMIN else BANK_OPS
    if op not in ops:
        raise ValueError(f"unknown op {op!r}")
    if op not in SHARD_FANOUT_OPS:
        raise ValueError(f"{op!r} is not a fan-out op ({', '.join(SHARD_FANOUT_OPS)}): a write names its shard")
    return f"{PREFIX}/{SHARD}/*/{bank if bank == ADMIN else check_name(bank)}/{op}"


def shard_queryable(shard: str) -> str:
    """What the memd serving ``shard`` declares its queryable on."""
    return f"{_shard_prefix(shard)}/**"


def parse_shard_key(key: str) -> tuple[str, str, str]:
    """Split ``skillmemo/v1/_shard/<shard>/<bank>/<op>`` into (shard, bank, op); ``shard`` may be a
    wildcard chunk (a fan-out query), ``bank`` may be ``_admin``.  Names are not checked here."""
    parts = str(key).split("/")
    if len(parts) != 6 or "/".join(parts[:2]) != PREFIX or parts[2] != SHARD:
        raise reject(ErrorCode.BAD_REQUEST, f"not a skillmemo v{PROTOCOL_VERSION} shard key "
                     f"({PREFIX}/{SHARD}/<shard>/<bank>/<op>): {key!r}")
    return parts[3], parts[4], parts[5]


def shard_liveliness(shard: str, server_id: str) -> str:
    """The liveliness token the memd serving ``shard`` declares (besides its memd token)."""
    return f"{PREFIX}/{ALIVE}/shard/{check_name(shard, 'shard')}/{server_id}"


def shard_liveliness_wildcard() -> str:
    return f"{PREFIX}/{ALIVE}/shard/*/*"


def parse_shard_liveliness(key: str) -> tuple[str, str]:
    """(shard, server_id) of a :func:`shard_liveliness` key."""
    parts = str(key).split("/")
    if len(parts) != 6 or "/".join(parts[:4]) != f"{PREFIX}/{ALIVE}/shard":
        raise reject(ErrorCode.BAD_REQUEST, f"not a shard liveliness key: {key!r}")
    return parts[4], parts[5]
