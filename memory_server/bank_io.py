"""Move a bank between machines as one MCAP file: schema, entries, provenance and usage.

Layout of the file (profile ``skillmemo.bank``)::

    /skillmemo/bank      json     one message: {"format", "version", "schema", "exported_at", "entries"}
    /skillmemo/entries   msgpack  one message per entry: a wire.EntryRecord (the EntryInfo map, with v)
                                  (key (d,) and value (L, N) as dtype/shape/bytes arrays)

Log times are the entries' creation times (clamped to MCAP's uint64 nanoseconds).  Import
creates the bank (or reuses one with the identical schema) and inserts the entries with their
provenance, in batches; ids are assigned anew by the receiving bank, and usage starts from zero
there (it described the old bank's robots).  Works with any
:class:`~skillmemo.protocol.interface.Memory`, local or remote.

Import is idempotent: an entry is identified by its content and provenance
(:func:`entry_identity`: key, value, robot id, task, episode and creation time, which an
export keeps and an import restores), and an entry of the file that the bank already holds is
not inserted again.  Importing a file twice, or again after an import that stopped half-way,
leaves the bank as one import does (a file that holds the same entry k times is imported as k
copies, once).  Into an existing bank this reads the bank's entries first (one export's worth of
traffic).  Each insert carries a request id derived from the bank and its entries' identities,
so two imports of one file racing each other do not store a page twice either (exactly-once
inserts, within the bank's request-id window).

Pages are sized in bytes, not entries: one page of entries (export) or one insert (import) must
fit in one message, ``limits.MAX_PAYLOAD_BYTES`` (8 MB) by default, and an entry of a bank with
d=256, L=1024, N=256 alone is 1 MB.  :func:`page_size` takes the entry size from the bank's
schema and keeps each page under half the limit; ``max_message_bytes`` lowers it per call.
"""

from __future__ import annotations

import hashlib
import dataclasses
import json
import math
import struct
import time
from pathlib import Path
from collections import Counter
from typing import Callable, Iterator

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

try:  # the codec of the chunks mcap writes by default; a damaged chunk fails to decompress
    from zstandard import ZstdError
except ImportError:  # pragma: no cover - mcap then reads no zstd chunk at all (UnsupportedCompressionError)
    ZstdError = McapError

from skillmemo.protocol import limits, wire
from skillmemo.protocol.errors import MemoryRejected, reject
from skillmemo.protocol.interface import Memory
from skillmemo.protocol.schema import BankSchema, EntryInfo, Provenance

FORMAT = "skillmemo.bank"
VERSION = 1
BANK_TOPIC = "/skillmemo/bank"
ENTRY_TOPIC = "/skillmemo/entries"
PAGE = 1000  # most entries per page, whatever their size
PAGE_MARGIN = 0.5  # a page's estimated size stays under this fraction of the message limit
# msgpack framing of one EntryInfo beyond its arrays: field names, ints, floats, array headers,
# and the three provenance tags at their longest (MAX_TAG_LEN chars, up to 4 UTF-8 bytes each)
ENTRY_OVERHEAD_BYTES = 512 + 3 * 4 * limits.MAX_TAG_LEN
_MAX_LOG_TIME = 2**64 - 1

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


def entry_bytes(schema: BankSchema) -> int:
    """Upper estimate of one entry on the wire: key (d,) and value (L, N) float32, plus framing."""
    return 4 * (schema.key_dim + schema.segment_len * schema.n_experts) + ENTRY_OVERHEAD_BYTES


def page_size(schema: BankSchema, max_message_bytes: int | None = None) -> int:
    """Entries per page so that a page stays under ``PAGE_MARGIN`` of the message limit (>= 1)."""
    limit = limits.MAX_PAYLOAD_BYTES if max_message_bytes is None else int(max_message_bytes)
    if limit <= 0:
        raise ValueError(f"max_message_bytes={max_message_bytes!r} must be a positive number of bytes")
    return max(1, min(PAGE, int(limit * PAGE_MARGIN) // entry_bytes(schema)))


def _log_time(created: float) -> int:
    """An entry's creation time as MCAP log time (uint64 ns); out-of-range values are clamped."""
    if not math.isfinite(created) or created <= 0:
        return 0
    ns = created * 1e9
    return _MAX_LOG_TIME if ns >= _MAX_LOG_TIME else int(ns)


def _pages(mem: Memory, bank: str, page: int) -> Iterator[list[EntryInfo]]:
    offset = 0
    while True:
        page_entries = mem.entries(bank, offset=offset, limit=page, with_arrays=True)
        if not page_entries:
            return
        yield page_entries
        offset += len(page_entries)


def export_bank(mem: Memory, bank: str, path: str | Path, progress: Callable[[int], None] | None = None,
                max_message_bytes: int | None = None) -> int:
    """Write ``bank`` to ``path`` (MCAP); returns the number of entries written.

    Entries are fetched in pages of :func:`page_size` (``max_message_bytes`` defaults to
    the memory's own ``max_message_bytes`` when it has one, such as a low-latency
    MemoryClient's, else ``limits.MAX_PAYLOAD_BYTES``, the largest reply a client decodes)."""
    if max_message_bytes is None:
        max_message_bytes = getattr(mem, "max_message_bytes", None)
    schema = next((s for s in mem.list_banks() if s.name == bank), None)
    if schema is None:
        mem.stats(bank)  # raises MemoryRejected(unknown_bank) with the server's message
    path = Path(path)
    if path.exists() and not path.is_file():  # the atomic rename below would replace a directory entry, a device ...
        raise BankFileError(f"{path} exists and is not a regular file: not replaced; give the export a file name")
    tmp = path.with_name(path.name + ".partial")
    try:
        n = _write_export(mem, bank, schema, tmp, max_message_bytes, progress)
        tmp.replace(path)  # atomic: a half-written export never takes the real name
    except BaseException:
        tmp.unlink(missing_ok=True)  # nothing left beside the target when the export fails or is interrupted
        raise
    return n


def _write_export(mem: Memory, bank: str, schema: BankSchema, tmp: Path, max_message_bytes: int | None,
                  progress: Callable[[int], None] | None) -> int:
    n = 0
    with open(tmp, "wb") as f:
        w = Writer(f)
        w.start(profile=FORMAT, library="skillmemo")
        sid = w.register_schema("skillmemo.BankHeader", SchemaEncoding.JSONSchema, json.dumps(_BANK_JSONSCHEMA).encode())
        bank_ch = w.register_channel(BANK_TOPIC, MessageEncoding.JSON, sid)
        entry_ch = w.register_channel(ENTRY_TOPIC, MessageEncoding.MessagePack, 0, metadata={"codec": f"skillmemo.protocol.codec v{VERSION}"})
        entries = []
        for page in _pages(mem, bank, page_size(schema, max_message_bytes)):
            entries.extend(page)
        now_ns = time.time_ns()
        header = {"format": FORMAT, "version": VERSION, "schema": schema.to_wire(), "exported_at": now_ns / 1e9, "entries": len(entries)}
        w.add_message(bank_ch, log_time=now_ns, publish_time=now_ns, data=json.dumps(header).encode())
        for e in entries:
            t = _log_time(e.provenance.created)
            w.add_message(entry_ch, log_time=t, publish_time=t, data=wire.encode_entry_record(e))
            n += 1
            if progress:
                progress(1)
        w.finish()
    return n


def entry_identity(key: np.ndarray, value: np.ndarray, prov: Provenance) -> bytes:
    """What identifies an entry across export and import: key (d,) and value (L, N) as <f4
    bytes, robot id, task, episode and creation time (ids and usage are not kept by an import)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(key, "<f4").tobytes())
    h.update(np.ascontiguousarray(value, "<f4").tobytes())
    h.update(json.dumps([prov.robot_id, prov.task, prov.episode, float(prov.created)]).encode())
    return h.digest()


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
                    entries.append(wire.decode_entry_record(message.data))
    except (McapError, ZstdError, OSError, struct.error, json.JSONDecodeError, KeyError, TypeError, ValueError, MemoryRejected) as exc:  # struct.error: a file shorter than the MCAP magic
        if isinstance(exc, BankFileError):
            raise
        raise BankFileError(f"{path}: cannot read bank export: {type(exc).__name__}: {exc}") from None
    if schema is None:
        raise BankFileError(f"{path}: no {BANK_TOPIC} header; not a SkillMemo bank export")
    return schema, entries


def import_bank(mem: Memory, path: str | Path, rename: str | None = None, progress: Callable[[int], None] | None = None,
                max_message_bytes: int | None = None) -> tuple[BankSchema, list[int]]:
    """Create the bank from ``path`` (optionally under another name) and insert its entries,
    in inserts of :func:`page_size` entries.  Every provenance is checked as a new record
    (timestamps in range) before anything is created.

    Idempotent (see the module docstring): entries the bank already holds are skipped.  Returns
    the schema and the ids of the entries inserted now (none when the file was imported before)."""
    schema, entries = read_bank_file(path)
    if rename:
        schema = BankSchema(**{**schema.to_wire(), "name": rename})
    provs = []
    for e in entries:
        try:
            provs.append(dataclasses.replace(e.provenance))  # checked as a new record
        except MemoryRejected as exc:
            raise reject(exc.code, f"{path}: entry {e.id}: {exc.message}") from None
    existed = any(s.name == schema.name for s in mem.list_banks())
    mem.create_bank(schema, exist_ok=True)
    if max_message_bytes is None:  # a low-latency MemoryClient carries smaller messages
        max_message_bytes = getattr(mem, "max_message_bytes", None)
    step = page_size(schema, max_message_bytes)
    idents = [entry_identity(e.key, e.value, p) for e, p in zip(entries, provs)]
    todo = list(range(len(entries)))
    if existed:  # skip what the bank holds already (an earlier import of this file, whole or in part)
        stored = Counter(entry_identity(e.key, e.value, e.provenance) for page in _pages(mem, schema.name, step) for e in page)
        todo = []
        for i, ident in enumerate(idents):
            if stored[ident] > 0:
                stored[ident] -= 1
            else:
                todo.append(i)
        if progress and len(todo) < len(entries):
            progress(len(entries) - len(todo))
    ids: list[int] = []
    for a in range(0, len(todo), step):
        rows = todo[a : a + step]
        rid = hashlib.blake2b(schema.name.encode() + b"".join(idents[i] for i in rows), digest_size=16).hexdigest()
        ids += mem.insert(
            schema.name,
            np.stack([entries[i].key for i in rows]),  # (B, d)
            np.stack([entries[i].value for i in rows]),  # (B, L, N)
            [provs[i] for i in rows],
            schema.feature_space,
            request_id=f"import:{rid}",
        )
        if progress:
            progress(len(rows))
    return schema, ids
