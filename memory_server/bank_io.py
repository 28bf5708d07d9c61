"""Move a bank between machines as one MCAP file: schema, entries, provenance and usage.

Layout of the file (profile ``skillmemo.bank``)::

    /skillmemo/bank      json     one message: {"format", "version", "schema", "exported_at", "entries"}
    /skillmemo/entries   msgpack  one message per entry: the protocol codec's EntryInfo map
                                  (key (d,) and value (L, N) as dtype/shape/bytes arrays)

Log times are the entries' creation times.  Import creates the bank (or reuses one with the
identical schema) and inserts the entries with their provenance, in batches; ids are assigned
anew by the receiving bank, and usage starts from zero there (it described the old bank's
robots).  Works with any :class:`~skillmemo.protocol.interface.Memory`, local or remote.
"""

from __future__ import annotations

import json
import struct
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

from skillmemo.protocol import codec
from skillmemo.protocol.errors import MemoryRejected
from skillmemo.protocol.interface import Memory
from skillmemo.protocol.schema import BankSchema, EntryInfo

FORMAT = "skillmemo.bank"
VERSION = 1
BANK_TOPIC = "/skillmemo/bank"
ENTRY_TOPIC = "/skillmemo/entries"
PAGE = 1000

_BANK_JSONSCHEMA = {
    "type": "object",
    "properties": {
        "format": {"type": "string"},
        "version": {"type": "integer"},
        "schema": {"type": "object"},
        "exported_at": {"type": "number"},
        "entries": {"type": "integer"},
    },
    "required": ["format", "version", "schema"],
}


class BankFileError(ValueError):
    """The file is not a readable SkillMemo bank export."""


def _pages(mem: Memory, bank: str) -> Iterator[list[EntryInfo]]:
    offset = 0
    while True:
        page = mem.entries(bank, offset=offset, limit=PAGE, with_arrays=True)
        if not page:
            return
        yield page
        offset += len(page)


def export_bank(mem: Memory, bank: str, path: str | Path, progress: Callable[[int], None] | None = None) -> int:
    """Write ``bank`` to ``path`` (MCAP); returns the number of entries written."""
    schema = next((s for s in mem.list_banks() if s.name == bank), None)
    if schema is None:
        mem.stats(bank)  # raises MemoryRejected(unknown_bank) with the server's message
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    n = 0
    with open(tmp, "wb") as f:
        w = Writer(f)
        w.start(profile=FORMAT, library="skillmemo")
        sid = w.register_schema("skillmemo.BankHeader", SchemaEncoding.JSONSchema, json.dumps(_BANK_JSONSCHEMA).encode())
        bank_ch = w.register_channel(BANK_TOPIC, MessageEncoding.JSON, sid)
        entry_ch = w.register_channel(ENTRY_TOPIC, MessageEncoding.MessagePack, 0, metadata={"codec": f"skillmemo.protocol.codec v{VERSION}"})
        entries = []
        for page in _pages(mem, bank):
            entries.extend(page)
        now_ns = time.time_ns()
        header = {"format": FORMAT, "version": VERSION, "schema": schema.to_wire(), "exported_at": now_ns / 1e9, "entries": len(entries)}
        w.add_message(bank_ch, log_time=now_ns, publish_time=now_ns, data=json.dumps(header).encode())
        for e in entries:
            t = int(e.provenance.created * 1e9)
            w.add_message(entry_ch, log_time=t, publish_time=t, data=codec.encode(e.to_wire()))
            n += 1
            if progress:
                progress(1)
        w.finish()
    tmp.replace(path)  # atomic: a half-written export never takes the real name
    return n


def read_bank_file(path: str | Path) -> tuple[BankSchema, list[EntryInfo]]:
    """Read an export; raises BankFileError if it is not one."""
    schema = None
    entries: list[EntryInfo] = []
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            for _, channel, message in reader.iter_messages(topics=[BANK_TOPIC, ENTRY_TOPIC], log_time_order=False):
                if channel.topic == BANK_TOPIC:
                    head = json.loads(message.data)
                    if head.get("format") != FORMAT or head.get("version") != VERSION:
                        raise BankFileError(f"{path}: not a {FORMAT} v{VERSION} file (header {head.get('format')!r} v{head.get('version')!r})")
                    schema = BankSchema.from_wire(head["schema"])
                else:
                    entries.append(EntryInfo.from_wire(codec.decode(message.data)))
    except (McapError, OSError, struct.error, json.JSONDecodeError, KeyError, TypeError, ValueError, MemoryRejected) as exc:  # struct.error: a file shorter than the MCAP magic
        if isinstance(exc, BankFileError):
            raise
        raise BankFileError(f"{path}: cannot read bank export: {type(exc).__name__}: {exc}") from None
    if schema is None:
        raise BankFileError(f"{path}: no {BANK_TOPIC} header; not a SkillMemo bank export")
    return schema, entries


def import_bank(mem: Memory, path: str | Path, rename: str | None = None, progress: Callable[[int], None] | None = None) -> tuple[BankSchema, list[int]]:
    """Create the bank from ``path`` (optionally under another name) and insert its entries."""
    schema, entries = read_bank_file(path)
    if rename:
        schema = BankSchema(**{**schema.to_wire(), "name": rename})
    mem.create_bank(schema, exist_ok=True)
    ids: list[int] = []
    for i in range(0, len(entries), PAGE):
        page = entries[i : i + PAGE]
        ids += mem.insert(
            schema.name,
            np.stack([e.key for e in page]),
            np.stack([e.value for e in page]),
            [e.provenance for e in page],
            schema.feature_space,
        )
        if progress:
            progress(len(page))
    return schema, ids
