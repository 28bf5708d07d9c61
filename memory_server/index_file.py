"""The saved-index file, ``<data>/index/<bank>.npz``: what an IVF index needs to come back without
retraining (its centroids, the entry ids of each list in row order, a 64-bit fingerprint of each
key, not the keys), written atomically with a checksum and checked field by field on reading.

The index writes nothing itself: :meth:`.index.IVFIndex.capture` gives ``(arrays, meta)``,
:func:`write_index_file` saves them (the store calls it after a retrain and at shutdown),
:func:`read_index_file` reads and checks them, and :class:`.index.RestoringIndex` lays a bank's
keys back into the saved lists while the bank loads.  A file that cannot be used raises
:class:`IndexFileError`, and the bank builds a new index instead.

Example::

    import tempfile, numpy as np
    from skillmemo.memory_server.index import IVFIndex
    from skillmemo.memory_server.index_file import read_index_file, write_index_file

    keys = np.random.default_rng(0).normal(size=(500, 8)).astype(np.float32)
    idx = IVFIndex.build(keys, 1.0 / np.linalg.norm(keys, axis=1))
    arrays, meta = idx.capture(np.arange(1, 501))()
    path = tempfile.mkdtemp() + "/b.npz"
    write_index_file(path, arrays, meta)
    assert read_index_file(path, {"d": 8})[1]["entries"] == 500
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from pathlib import Path

import numpy as np

INDEX_FILE_VERSION = 1
STALE_KEEP = 0.5  # a saved index is used only if it covers at least this fraction of the stored entries
_SAVED_ARRAYS = ("top", "centroids", "bounds", "ids", "counts", "fingerprints")


class IndexFileError(Exception):
    """A saved index that cannot be used (missing, truncated, corrupt, for another schema, or
    stale); the message says why.  The bank builds a new index instead."""


def key_fingerprints(keys: np.ndarray) -> np.ndarray:
    """A 64-bit hash of each key's bytes: keys (n, d) float32 -> (n,) uint64.

    Integer arithmetic (wrapping mod 2^64, so the same bytes give the same value wherever the
    row sits); a change of any one 64-bit word of a key always changes it."""
    k = np.ascontiguousarray(keys, np.float32)  # (n, d)
    n, d = k.shape
    w = d // 2 if d % 2 == 0 else d
    mult = (np.arange(1, w + 1, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15)) | np.uint64(1)  # (w,) odd
    out = np.empty(n, np.uint64)
    step = 4096
    for a in range(0, n, step):
        blk = k[a : a + step]
        words = blk.view(np.uint64) if d % 2 == 0 else blk.view(np.uint32).astype(np.uint64)  # (chunk, w)
        out[a : a + step] = np.einsum("ij,j->i", words, mult)
    return out


def _checksum(arrays: dict, meta: dict) -> str:
    h = hashlib.blake2b(digest_size=16)
    h.update(json.dumps({k: v for k, v in meta.items() if k != "checksum"}, sort_keys=True).encode())
    for name in _SAVED_ARRAYS:
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_index_file(path: str | os.PathLike, arrays: dict, meta: dict) -> int:
    """Write a saved index atomically: a temporary file, fsync, ``os.replace``, fsync of the
    directory; a crash leaves the old file or the new one.  ``meta`` gets the format version and
    a checksum of everything.  Returns the bytes written."""
    path = Path(path)
    meta = {**meta, "version": INDEX_FILE_VERSION}
    meta["checksum"] = _checksum(arrays, meta)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **{n: arrays[n] for n in _SAVED_ARRAYS})
        f.flush()
        os.fsync(f.fileno())
        size = f.tell()
    replace_durably(tmp, path)
    return size


def replace_durably(tmp: Path, path: Path) -> None:
    """``os.replace(tmp, path)`` and fsync the directory, so the rename survives a crash
    (``tmp`` must already be fsync'd).  The store's own atomic file writes use it too."""
    os.replace(tmp, path)
    dfd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def read_index_file(path: str | os.PathLike, expect: dict) -> tuple[dict, dict]:
    """Read and check a saved index: ``(arrays, meta)``.  ``expect`` are meta fields that must
    match (the bank's name and schema, for example).  Raises :class:`IndexFileError` saying
    why the file cannot be used: missing, unreadable or truncated, a checksum that does not
    match, another version or schema, or arrays that do not fit together."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {n: z[n] for n in _SAVED_ARRAYS}
            meta = json.loads(bytes(z["meta"]).decode())
    except FileNotFoundError:
        raise IndexFileError(f"{path} does not exist") from None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, UnicodeDecodeError) as exc:
        raise IndexFileError(f"{path} is unreadable (truncated or overwritten?): {type(exc).__name__}: {exc}") from None
    if not isinstance(meta, dict):
        raise IndexFileError(f"{path}: its metadata is not a JSON object")
    if meta.get("version") != INDEX_FILE_VERSION:
        raise IndexFileError(f"{path}: format version {meta.get('version')!r}, this build reads {INDEX_FILE_VERSION}")
    if meta.get("checksum") != _checksum(arrays, meta):
        raise IndexFileError(f"{path}: checksum mismatch (corrupt)")
    for k, v in expect.items():
        if meta.get(k) != v:
            raise IndexFileError(f"{path} was saved for {k}={meta.get(k)!r}, the bank has {k}={v!r}")
    top, cen, bounds, ids, counts, fps = (arrays[n] for n in _SAVED_ARRAYS)
    d, nlist = meta.get("d"), meta.get("nlist")
    ok = (
        cen.dtype == np.float32 and top.dtype == np.float32 and cen.ndim == 2 and top.ndim == 2
        and cen.shape == (nlist, d) and top.shape[1:] == (d,) and top.shape[0] >= 1
        and bounds.dtype == np.int64 and bounds.shape == (top.shape[0] + 1,) and bounds[0] == 0
        and bounds[-1] == nlist and (np.diff(bounds) >= 0).all()
        and counts.dtype == np.int64 and counts.shape == (nlist,) and (counts >= 0).all()
        and ids.dtype == np.int64 and ids.shape == (int(counts.sum()),) == (meta.get("entries"),)
        and fps.dtype == np.uint64 and fps.shape == ids.shape
        and isinstance(meta.get("nprobe"), int) and meta["nprobe"] >= 1
        and isinstance(meta.get("trained_on"), int) and isinstance(meta.get("built_imbalance"), float)
    )
    if not ok:
        raise IndexFileError(f"{path}: arrays do not fit together (nlist={nlist!r}, d={d!r})")
    srt = np.sort(ids)  # (S,)
    if srt.size > 1 and not (srt[1:] > srt[:-1]).all():
        raise IndexFileError(f"{path}: an entry id appears twice")
    return arrays, meta
