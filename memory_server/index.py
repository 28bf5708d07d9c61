"""The search behind a bank: an exact scan or an inverted file (IVF-flat), both in numpy.

Both indexes hold each entry's key ONCE, as inserted (raw float32, so ``entry()`` and export
give the key back byte for byte), plus ``1 / ||key||``; the cosine similarity of a unit query
is ``(q_unit @ key) * inv_norm``.  They are addressed by the bank's *slot* (its dense row):
the bank appends slots at the end and, when it removes slots, moves its last rows into the
holes, and tells the index the same moves (:func:`compaction_moves`).

Interface the bank calls (lock held by the caller, except :meth:`search` inputs being read-only)::

    index.add(keys (B, d), inv (B,))          # slots n .. n+B-1
    index.remove(slots (R,), src (S,), dst (S,))   # R slots removed, then row src[i] moved to dst[i]
    index.keys(slots (R,)) -> (R, d)          # raw keys
    index.search(q_unit (Q, d), k, ids (n,)) -> slots (Q, k), sims (Q, k)
        sorted by similarity descending, ties by the lower ``ids[slot]``; k <= n
    index.snapshot() -> callable giving (keys (n, d), inv (n,)) in slot order, safe to call
        without the lock (a background rebuild reads it)
    index.info() -> dict   # kind, sizes, lists, tombstones

Working memory is bounded: every similarity block is at most ``BLOCK_ELEMS`` float32 values
(queries are chunked, and the exact scan also tiles the entries), whatever the request.

Example::

    import numpy as np
    from skillmemo.memory_server.index import ExactIndex, IVFIndex

    rng = np.random.default_rng(0)
    keys = rng.normal(size=(2000, 32)).astype(np.float32)  # (M, d)
    inv = 1.0 / np.linalg.norm(keys, axis=1)  # (M,)
    ex = ExactIndex(32); ex.add(keys, inv)
    ivf = IVFIndex.build(keys, inv, seed=0)
    q = keys[:4] / np.linalg.norm(keys[:4], axis=1, keepdims=True)  # (Q, d) unit
    ids = np.arange(1, 2001)
    assert (ex.search(q, 1, ids)[0][:, 0] == np.arange(4)).all()
    assert (ivf.search(q, 1, ids)[0][:, 0] == np.arange(4)).all()
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .index_file import STALE_KEEP, IndexFileError, key_fingerprints

BLOCK_ELEMS = 1 << 20  # float32 values in one similarity block: 4 MB
GATHER_ROWS = 64  # a single query whose probed lists hold at most this many rows each on average copies them
#                  into one block for one product (per-call overhead dominates small lists)
ARGMAX_PROBES = 8  # a single query picks up to this many lists by repeated argmax, more by a selection
NPROBE = 16  # lists probed per query (encoder keys need it: recall@8 0.99 at 1e5-1e6 in BENCHMARKS.md)
LIST_SLACK = 0.125  # spare room per inverted list at build, so appends rarely reallocate
COMPACT_DEAD = 0.25  # a list whose tombstones exceed this fraction is compacted on its next append
TRAIN_PER_LIST = 32  # k-means sample: this many keys per list (at most the bank)
KMEANS_ITERS = 8
SPLIT_FACTOR = 2.0  # a list is split in two (2-means on its rows) once its live rows exceed this many times
#                    both the mean list size a build would give the bank now and its own size at its build
SPLIT_MIN = 64  # ... and this many rows (smaller lists cost less to scan than a split saves)
REFINE_ITERS = 1  # flat Lloyd iterations over all nlist centroids after the two-level training (sample x nlist
#                  products each): children trained only on their top centroid's keys split natural clusters
ASSIGN_TOP = 0  # bulk assignment: 0 = exact (every key against every list, blocked products); T > 0 = each
#                key against the children of its T best top centroids only (cheaper, misplaces keys)


def nlist_for(m: int) -> int:
    """Inverted lists for ``m`` entries: about 4 * sqrt(m), at least 1 (2 * sqrt(m) halves the
    exact assignment and the pass over the centroids, but cost recall per probe on clustered
    keys, for faiss too: BENCHMARKS.md)."""
    return max(1, int(round(4.0 * math.sqrt(max(m, 1)))))


def compaction_moves(n: int, removed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep rows dense after removing ``removed`` (distinct slots < n): the last live rows fill
    the holes. Returns (src (S,), dst (S,)): row src[i] moves to dst[i]; the new size is n - R."""
    new_n = n - len(removed)
    dead = np.zeros(n, bool)
    dead[removed] = True
    holes = np.nonzero(dead[:new_n])[0]  # (S,) removed slots inside the kept range
    movers = np.nonzero(~dead[new_n:])[0] + new_n  # (S,) live slots beyond it
    return movers, holes


def kth_largest(x: np.ndarray, k: int):
    """The k-th largest value of a 1-D array x (n,), 1 <= k <= n: what
    ``np.partition(x, n - k)[n - k]`` gives, about 3x faster on a few thousand float32 values
    (numpy's introselect is slow there).  The k largest block maxima (blocks of 32) bound it
    from below, so only the values at or above their k-th take part in the final partition."""
    n = x.shape[0]
    nb = n // 32
    if n <= 512 or k * 4 > nb:
        return np.partition(x, n - k)[n - k]
    bm = x[: nb * 32].reshape(nb, 32).max(axis=1)  # (nb,) block maxima
    cand = x[x >= np.partition(bm, nb - k)[nb - k]]  # (C,) C >= k: holds the k largest of x
    return np.partition(cand, cand.shape[0] - k)[cand.shape[0] - k]


def topk_rows(s: np.ndarray, key: np.ndarray, k: int) -> np.ndarray:
    """Columns of the k best of each row of ``s`` (Q, n), best first: similarity descending,
    then ``key`` ascending (``key`` is (n,) or (Q, n) int64).  Every row needs k entries above
    -inf.  Vectorised: one partition for the threshold, one lexsort over the (few) survivors.
    Returns (Q, k) int64."""
    Q, n = s.shape
    if Q == 1 and k < n:  # the common single query: the same steps on one row
        row = s[0]
        c = np.nonzero(row >= kth_largest(row, k))[0]  # k, more on a tie at the cut
        kk = key[c] if key.ndim == 1 else key[0, c]
        return c[np.lexsort((kk, -row[c]))[:k]][None]  # (1, k)
    if k < n:
        thr = np.partition(s, n - k, axis=1)[:, n - k]  # (Q,) the k-th largest of each row
        r, c = np.nonzero(s >= thr[:, None])  # rows ascending; k per row, more on a tie at the cut
    else:
        r, c = np.divmod(np.arange(Q * n), n)
    kk = key[c] if key.ndim == 1 else key[r, c]
    o = np.lexsort((kk, -s[r, c], r))  # by row, then similarity desc, then key asc
    c = c[o]
    first = np.searchsorted(r[o], np.arange(Q))  # (Q,) where each row starts
    return c[first[:, None] + np.arange(k)]  # (Q, k)


def _q_chunk(width: int) -> int:
    return max(1, BLOCK_ELEMS // max(width, 1))


class ExactIndex:
    """Dense keys in slot order; search is one matrix product per block and a partial sort."""

    kind = "exact"

    def __init__(self, d: int, cap: int = 1024):
        self.d = d
        self.n = 0
        self._keys = np.zeros((max(cap, 1), d), np.float32)  # (cap, d) raw keys
        self._inv = np.zeros(max(cap, 1), np.float32)  # (cap,) 1 / ||key||

    def reserve(self, rows: int) -> None:
        """Room for ``rows`` slots (the start-up load reserves the whole bank at once)."""
        cap = self._keys.shape[0]
        if rows <= cap:
            return
        new = max(rows, 2 * cap)
        k = np.zeros((new, self.d), np.float32)
        k[: self.n] = self._keys[: self.n]
        i = np.zeros(new, np.float32)
        i[: self.n] = self._inv[: self.n]
        self._keys, self._inv = k, i

    def add(self, keys: np.ndarray, inv: np.ndarray) -> None:
        b = keys.shape[0]
        self.reserve(self.n + b)
        self._keys[self.n : self.n + b] = keys
        self._inv[self.n : self.n + b] = inv
        self.n += b

    def remove(self, slots: np.ndarray, src: np.ndarray, dst: np.ndarray) -> None:
        self._keys[dst] = self._keys[src]
        self._inv[dst] = self._inv[src]
        self.n -= len(slots)
        cap = self._keys.shape[0]
        if cap > 4096 and self.n < cap // 4:  # give memory back after a large prune
            self._keys = self._keys[: max(self.n * 2, 1024)].copy()
            self._inv = self._inv[: self._keys.shape[0]].copy()

    def keys(self, slots: np.ndarray) -> np.ndarray:
        return self._keys[slots]  # (R, d) copy

    def snapshot(self, copy: bool = True) -> Callable[[], tuple[np.ndarray, np.ndarray]]:
        # rows move in place on removal, so copy now (a background rebuild from exact happens
        # near the auto crossover, where this is a few MB); a synchronous build (start-up,
        # lock held throughout) reads the arrays as they are
        k, i = self._keys[: self.n], self._inv[: self.n]
        if copy:
            k, i = k.copy(), i.copy()
        return lambda: (k, i)

    def search(self, q: np.ndarray, k: int, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.n
        Q = q.shape[0]
        if Q == 1 and n <= BLOCK_ELEMS:  # one query, one block: the shortest path
            s = self._keys[:n] @ q[0]  # (n,)
            s *= self._inv[:n]
            c = topk_rows(s[None], ids[:n], k)[0]  # (k,)
            return c[None], s[c][None]
        out_slot = np.empty((Q, k), np.int64)
        out_sim = np.empty((Q, k), np.float32)
        tile = max(k, min(n, BLOCK_ELEMS))  # entries per block (a tile holds >= k)
        qc = _q_chunk(tile)
        for a in range(0, Q, qc):
            qq = q[a : a + qc]  # (Qc, d)
            rows = np.arange(qq.shape[0])[:, None]  # (Qc, 1)
            if tile >= n:  # one block
                s = qq @ self._keys[:n].T  # (Qc, n)
                s *= self._inv[:n]
                c = topk_rows(s, ids[:n], k)  # (Qc, k)
                out_slot[a : a + qc], out_sim[a : a + qc] = c, s[rows, c]
                continue
            cand_slot, cand_sim = [], []
            for t in range(0, n, tile):
                e = min(n, t + tile)
                s = qq @ self._keys[t:e].T  # (Qc, e - t)
                s *= self._inv[t:e]
                kk = min(k, e - t)
                c = topk_rows(s, ids[t:e], kk)  # (Qc, kk)
                cand_slot.append(c + t)
                cand_sim.append(s[rows, c])
            if len(cand_slot) == 1:
                sl, sm = cand_slot[0], cand_sim[0]
            else:  # merge the tiles' winners
                cs, cm = np.concatenate(cand_slot, 1), np.concatenate(cand_sim, 1)  # (Qc, k * tiles)
                c = topk_rows(cm, ids[cs], k)
                sl, sm = np.take_along_axis(cs, c, 1), np.take_along_axis(cm, c, 1)
            out_slot[a : a + qc], out_sim[a : a + qc] = sl, sm
        return out_slot, out_sim

    def info(self) -> dict:
        return {"kind": self.kind, "entries": self.n, "bytes": int(self._keys.nbytes + self._inv.nbytes)}


# ---------------------------------------------------------------------------- k-means
def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-30)


def _assign(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Nearest centroid (largest dot product) of each row of x (n, d); chunked. Returns (n,)."""
    out = np.empty(x.shape[0], np.int64)
    step = _q_chunk(c.shape[0])
    for a in range(0, x.shape[0], step):
        out[a : a + step] = np.argmax(x[a : a + step] @ c.T, axis=1)  # (chunk, k) -> (chunk,)
    return out


def cluster_sums(x: np.ndarray, a: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-cluster sums and counts of rows x (S, d) labelled a (S,) in [0, k): one sort and one
    ``add.reduceat`` (S * d additions; a one-hot product would cost S * k * d).
    Returns sums (k, d) float32, counts (k,) int64."""
    counts = np.bincount(a, minlength=k)  # (k,)
    sums = np.zeros((k, x.shape[1]), np.float32)  # (k, d)
    nz = np.nonzero(counts)[0]
    if nz.size:
        order = np.argsort(a, kind="stable")  # (S,) rows grouped by cluster
        starts = np.concatenate(([0], np.cumsum(counts[nz])[:-1]))  # (nz,) first row of each non-empty cluster
        sums[nz] = np.add.reduceat(x[order], starts, axis=0)
    return sums, counts


def spherical_kmeans(x: np.ndarray, k: int, rng: np.random.Generator, iters: int = KMEANS_ITERS,
                     init: np.ndarray | None = None) -> np.ndarray:
    """Lloyd's k-means on unit rows x (S, d) with cosine assignment, from random rows of x or
    from ``init`` (k, d) unit centroids; empty clusters are reseeded from random points.
    Returns unit centroids (k, d), k <= S."""
    S = x.shape[0]
    if init is not None:
        c = np.array(init, np.float32)  # (k, d)
        k = c.shape[0]
    else:
        k = min(k, S)
        c = x[rng.choice(S, k, replace=False)].copy()  # (k, d)
    for _ in range(iters):
        a = _assign(x, c)  # (S,)
        sums, counts = cluster_sums(x, a, k)  # (k, d), (k,)
        nz = np.nonzero(counts)[0]
        c[nz] = _unit(sums[nz])
        empty = np.nonzero(counts == 0)[0]
        if empty.size:
            c[empty] = x[rng.choice(S, min(empty.size, S), replace=empty.size > S)]
    return c.astype(np.float32)


class _Quantizer:
    """Two-level coarse quantizer: ``top`` (K1, d) centroids, each owning a range of the flat
    ``centroids`` (nlist, d); the two levels make training cheap (K1 k-means of about
    sqrt(nlist) clusters each).  Bulk assignment is exact by default (``ASSIGN_TOP`` 0: M * nlist
    products in blocks); ``ASSIGN_TOP`` T > 0 looks only under the T best top centroids'
    children (M * (K1 + T * nlist / K1) products), which misplaces keys and cost recall@8 at
    10^6 (BENCHMARKS.md).  Queries score every list."""

    def __init__(self, top: np.ndarray, centroids: np.ndarray, bounds: np.ndarray):
        self.top, self.centroids, self.bounds = top, centroids, bounds  # bounds (K1 + 1,)
        self._buf = centroids  # (cap, d): ``centroids`` is its first nlist rows (room for splits)

    def append(self, c: np.ndarray) -> int:
        """A new list's centroid c (d,) (a split); it joins the last top centroid's range, so
        ``bounds`` stays a partition (``ASSIGN_TOP`` T > 0 may then miss it: approximate, as
        that mode is).  Returns the new list's number.  Amortised O(d): the rows are kept in a
        buffer with spare room."""
        nl = self.centroids.shape[0]
        if self._buf.shape[0] <= nl:  # full (at first it is the trained array itself)
            buf = np.empty((max(16, 2 * nl), self.centroids.shape[1]), np.float32)
            buf[:nl] = self.centroids
            self._buf = buf
        self._buf[nl] = c
        self.centroids = self._buf[: nl + 1]  # a view: contiguous rows
        self.bounds = self.bounds.copy()
        self.bounds[-1] = nl + 1
        return nl

    def probes(self, qq: np.ndarray, P: int) -> np.ndarray:
        """The ``P`` best lists of each unit query qq (Qc, d), scored against every list: (Qc, P)
        int64, unordered; for one query with P == 1 an argmax (no partition)."""
        nl = self.centroids.shape[0]
        if P >= nl:
            return np.broadcast_to(np.arange(nl), (qq.shape[0], nl))
        s = qq @ self.centroids.T  # (Qc, nlist)
        if P == 1:
            return np.argmax(s, axis=1)[:, None]
        return np.argpartition(-s, P - 1, axis=1)[:, :P]  # (Qc, P)

    @classmethod
    def train(cls, sample: np.ndarray, nlist: int, rng: np.random.Generator) -> "_Quantizer":
        S = sample.shape[0]
        nlist = max(1, min(nlist, S))
        k1 = max(1, min(int(round(math.sqrt(nlist))), S))
        top = spherical_kmeans(sample, k1, rng)  # (K1, d)
        a = _assign(sample, top)  # (S,)
        subs, bounds = [], [0]
        for g in range(top.shape[0]):
            xs = sample[a == g]
            if xs.shape[0] == 0:
                subs.append(top[g : g + 1])
            else:
                kg = max(1, int(round(nlist * xs.shape[0] / S)))
                subs.append(spherical_kmeans(xs, kg, rng))
            bounds.append(bounds[-1] + subs[-1].shape[0])
        cen = np.concatenate(subs).astype(np.float32)  # (nlist, d)
        if REFINE_ITERS > 0 and cen.shape[0] > k1:  # flat Lloyd over all lists: fixes the two-level split's borders
            cen = spherical_kmeans(sample, cen.shape[0], rng, iters=REFINE_ITERS, init=cen)
        return cls(top, cen, np.asarray(bounds, np.int64))

    def assign_bulk(self, x: np.ndarray, top: int | None = None) -> np.ndarray:
        """Nearest list of unit rows x (n, d).  ``top`` (default ``ASSIGN_TOP``) 0: exact, one
        blocked product against every list (M x nlist x d multiply-adds, as faiss's add);
        T > 0: the best child of the T best top centroids only, approximate (exact when
        T >= K1).  Returns (n,) int64."""
        n = x.shape[0]
        K1 = self.top.shape[0]
        T = ASSIGN_TOP if top is None else int(top)
        if K1 == 1 or self.centroids.shape[0] <= 64 or T <= 0:
            return _assign(x, self.centroids)
        T = min(T, K1)
        tops = np.empty((n, T), np.int64)  # (n, T) the T best top centroids of each row
        step = _q_chunk(K1)
        for a in range(0, n, step):
            t = x[a : a + step] @ self.top.T  # (chunk, K1)
            tops[a : a + step] = np.argpartition(-t, T - 1, axis=1)[:, :T] if T < K1 else np.arange(K1)
        best = np.full(n, -np.inf, np.float32)
        out = np.zeros(n, np.int64)
        for r in range(T):  # then each row against the children of those T
            g_of = tops[:, r]
            order = np.argsort(g_of, kind="stable")
            gs, starts = np.unique(g_of[order], return_index=True)
            ends = np.append(starts[1:], n)
            for g, s0, s1 in zip(gs.tolist(), starts.tolist(), ends.tolist()):
                lo, hi = self.bounds[g], self.bounds[g + 1]
                blk = _q_chunk(hi - lo)
                for b0 in range(s0, s1, blk):
                    rows = order[b0 : min(s1, b0 + blk)]
                    sc = x[rows] @ self.centroids[lo:hi].T  # (rows, children)
                    j = np.argmax(sc, axis=1)
                    v = sc[np.arange(len(rows)), j]
                    better = v > best[rows]
                    best[rows[better]] = v[better]
                    out[rows[better]] = j[better] + lo
        return out


# ---------------------------------------------------------------------------- IVF
class IVFIndex:
    """IVF-flat: the keys split into inverted lists by their nearest coarse centroid, each list
    one contiguous block (rows ``[0, size)`` of its array, spare rows after).

    * search: score the query against every centroid, probe the ``nprobe`` best lists with one
      product per (list, queries probing it), take the top-k over the candidates;
    * add: append to the nearest list (reallocating that list alone when it is full); a list
      grown past ``SPLIT_FACTOR`` times the mean a build would give now is split (:meth:`_split`);
    * remove: a tombstone (slot -1) that search skips; a list is compacted (copied without its
      tombstones) on its next append once they exceed ``COMPACT_DEAD`` of it, and a rebuild
      drops them all;
    * rows < size of a list's arrays are never written in place (appends go beyond size, a
      compaction makes new arrays), so :meth:`snapshot` is a set of references.
    """

    kind = "ivf"

    def __init__(self, d: int, quantizer: _Quantizer, nprobe: int = NPROBE):
        self.d = d
        self.q = quantizer
        self.nlist = quantizer.centroids.shape[0]
        self.nprobe = int(nprobe)
        self.n = 0  # live slots
        self.dead = 0  # tombstones in the lists
        self.trained_on = 0  # entries at build (the rebuild policy compares against it)
        self.built_imbalance = 1.0  # imbalance() right after the build
        self.origin = "built"  # or "loaded": restored from a saved index (:meth:`restore`)
        self.loaded: dict | None = None  # what the restore kept, added, dropped
        self._vec: list[np.ndarray] = []  # per list (cap_j, d) raw keys
        self._inv: list[np.ndarray] = []  # per list (cap_j,) 1/||key||
        self._slot: list[np.ndarray] = []  # per list (cap_j,) bank slot, -1 = tombstone
        self._size = np.zeros(self.nlist, np.int64)  # (nlist,) rows used (live + tombstones)
        self._dead = np.zeros(self.nlist, np.int64)  # (nlist,) tombstones per list
        self._born = np.zeros(self.nlist, np.int64)  # (nlist,) live rows at the build (or its split)
        self.splits = 0  # lists split since the build
        self._where_list = np.zeros(0, np.int32)  # (cap,) list of each slot
        self._where_pos = np.zeros(0, np.int64)  # (cap,) row of each slot in its list

    # -------------------------------------------------------------- build
    @classmethod
    def build(cls, keys: np.ndarray, inv: np.ndarray, seed: int = 0, nlist: int | None = None,
              nprobe: int = NPROBE) -> "IVFIndex":
        """Train on the bank's own keys (a seeded sample of ``TRAIN_PER_LIST`` per list when the
        bank is large) and lay every key into its list. ``keys`` (M, d) raw, ``inv`` (M,)."""
        M, d = keys.shape
        rng = np.random.default_rng(seed)
        nlist = nlist_for(M) if nlist is None else max(1, int(nlist))
        S = min(M, max(TRAIN_PER_LIST * nlist, 1))
        pick = np.sort(rng.choice(M, S, replace=False)) if S < M else np.arange(M)
        sample = keys[pick] * inv[pick, None]  # (S, d) unit
        quant = _Quantizer.train(sample, nlist, rng) if M else _Quantizer(
            np.eye(1, d, dtype=np.float32), np.eye(1, d, dtype=np.float32), np.array([0, 1]))
        del sample
        idx = cls(d, quant, nprobe)
        lists = np.empty(M, np.int64)
        step = 131072
        for a in range(0, M, step):  # normalise in chunks of 128 MB: no (M, d) unit copy
            lists[a : a + step] = quant.assign_bulk(keys[a : a + step] * inv[a : a + step, None])
        idx._lay_out(keys, inv, lists)
        idx.trained_on = M
        idx.built_imbalance = idx.imbalance()
        return idx

    def _lay_out(self, keys: np.ndarray, inv: np.ndarray, lists: np.ndarray, order: np.ndarray | None = None) -> None:
        """Fill the lists with slots 0..M-1 (assigned to ``lists`` (M,)), with spare room.
        ``order`` (M,): the slots grouped by list, in the row order wanted inside each list
        (default: ascending)."""
        M = keys.shape[0]
        counts = np.bincount(lists, minlength=self.nlist)  # (nlist,)
        if order is None:
            order = np.argsort(lists, kind="stable")  # slots grouped by list, ascending within
        starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
        rank = np.empty(M, np.int64)
        rank[order] = np.arange(M) - np.repeat(starts, counts)
        caps = counts + np.ceil(counts * LIST_SLACK).astype(np.int64) + 4
        offs = np.concatenate(([0], np.cumsum(caps)[:-1]))
        base = np.empty((int(caps.sum()), self.d), np.float32)  # all lists in one block
        dest = offs[lists] + rank  # (M,)
        for j in np.nonzero(counts)[0].tolist():  # a gather per list into its rows: 4x faster than one scatter
            s0, c, o = starts[j], counts[j], offs[j]
            np.take(keys, order[s0 : s0 + c], axis=0, out=base[o : o + c])  # (c, d)
        binv = np.zeros(base.shape[0], np.float32)
        binv[dest] = inv
        bslot = np.full(base.shape[0], -1, np.int64)
        bslot[dest] = np.arange(M)
        self._vec, self._inv, self._slot = [], [], []
        for j in range(self.nlist):  # views: each list contiguous inside the block
            o, c = offs[j], caps[j]
            self._vec.append(base[o : o + c])
            self._inv.append(binv[o : o + c])
            self._slot.append(bslot[o : o + c])
        self._size = counts.astype(np.int64)
        self._dead = np.zeros(self.nlist, np.int64)
        self._born = self._size.copy()
        self._where_list = lists.astype(np.int32)
        self._where_pos = rank
        self.n, self.dead = M, 0

    # -------------------------------------------------------------- mutations
    def add(self, keys: np.ndarray, inv: np.ndarray) -> None:
        b = keys.shape[0]
        self._place(np.arange(self.n, self.n + b), keys, inv)
        self.n += b

    def _place(self, slots: np.ndarray, keys: np.ndarray, inv: np.ndarray) -> None:
        """Append the rows of ``slots`` (B,) to their nearest lists (exact assignment)."""
        b = keys.shape[0]
        if not b:
            return
        lists = _assign(keys * inv[:, None], self.q.centroids)  # (B,) nearest list, exact
        top = int(slots.max()) + 1
        if self._where_list.shape[0] < top:
            old = self._where_list.shape[0]
            new = max(top, 2 * old, 1024)
            wl, wp = np.zeros(new, np.int32), np.zeros(new, np.int64)
            wl[:old], wp[:old] = self._where_list, self._where_pos
            self._where_list, self._where_pos = wl, wp
        order = np.argsort(lists, kind="stable")  # (B,) batch rows grouped by list
        touched, first = np.unique(lists[order], return_index=True)
        for j, a, e in zip(touched.tolist(), first.tolist(), first[1:].tolist() + [b]):
            rows = order[a:e]  # (r,) of this batch, ascending
            self._make_room(j, len(rows))
            s = self._size[j]
            e = s + len(rows)
            self._vec[j][s:e] = keys[rows]
            self._inv[j][s:e] = inv[rows]
            self._slot[j][s:e] = slots[rows]
            self._where_list[slots[rows]] = j
            self._where_pos[slots[rows]] = np.arange(s, e)
            self._size[j] = e
        n_now = max(self.n, top)
        limit = max(SPLIT_MIN, SPLIT_FACTOR * n_now / nlist_for(n_now))  # rows
        for j in touched.tolist():
            if self._size[j] - self._dead[j] > max(limit, SPLIT_FACTOR * self._born[j]):
                self._split(j)

    def _split(self, j: int) -> None:
        """Split list j in two by a 2-means of its live rows (unit keys): list j keeps one half
        under one new centroid, a new list gets the other.  New arrays for both (rows below a
        list's size are never rewritten: :meth:`snapshot`); tombstones are dropped.  A bank
        grown by inserts far beyond its build keeps lists of about the size a build would give,
        between retrains.  No split if 2-means puts less than 1/8 of the rows on one side
        (duplicate keys, say): the list then waits for twice its size."""
        size = int(self._size[j])
        live = np.nonzero(self._slot[j][:size] >= 0)[0]  # (r,)
        v, i, sl = self._vec[j][live], self._inv[j][live], self._slot[j][live]  # (r, d), (r,), (r,)
        x = v * i[:, None]  # (r, d) unit
        rng = np.random.default_rng((int(sl[0]), size, self.nlist))
        c = x[rng.choice(len(live), 2, replace=False)]  # (2, d) 2-means from two of its rows
        for _ in range(4):
            side = x @ (c[1] - c[0]) > 0  # (r,) True: nearer c[1] (unit centroids), the new list
            if side.all() or not side.any():
                break
            c = _unit(np.stack([x[~side].sum(axis=0), x[side].sum(axis=0)]))
        nb = int(side.sum())
        if min(nb, len(live) - nb) * 8 < len(live):
            self._born[j] = len(live)
            return
        self.q.centroids[j] = c[0]
        new = self.q.append(c[1])
        self.nlist += 1
        self._size = np.append(self._size, 0)
        self._dead = np.append(self._dead, 0)
        self._born = np.append(self._born, 0)
        for lj, keep in ((j, ~side), (new, side)):
            r = int(keep.sum())
            cap = r + r // 2 + 4
            vv = np.empty((cap, self.d), np.float32)
            vv[:r] = v[keep]
            ii = np.zeros(cap, np.float32)
            ii[:r] = i[keep]
            ss = np.full(cap, -1, np.int64)
            ss[:r] = sl[keep]
            if lj == new:
                self._vec.append(vv), self._inv.append(ii), self._slot.append(ss)
            else:
                self._vec[lj], self._inv[lj], self._slot[lj] = vv, ii, ss
            self._where_list[ss[:r]] = lj
            self._where_pos[ss[:r]] = np.arange(r)
            self._size[lj] = self._born[lj] = r
        self.dead -= int(self._dead[j])
        self._dead[j] = 0
        self.splits += 1

    def _make_room(self, j: int, extra: int) -> None:
        """Ensure list j has ``extra`` free rows: compact it if it carries many tombstones, grow
        it (new arrays) if it is full."""
        size, cap = int(self._size[j]), self._vec[j].shape[0]
        dead = int(self._dead[j])
        if size + extra <= cap and dead <= COMPACT_DEAD * max(size, 1):
            return
        live = np.nonzero(self._slot[j][:size] >= 0)[0]  # (live,)
        need = len(live) + extra
        new_cap = cap if need <= cap else need + need // 2 + 4  # compact in place of size, or grow 1.5x
        v = np.empty((new_cap, self.d), np.float32)
        v[: len(live)] = self._vec[j][live]
        i = np.zeros(new_cap, np.float32)
        i[: len(live)] = self._inv[j][live]
        s = np.full(new_cap, -1, np.int64)
        s[: len(live)] = self._slot[j][live]
        self._vec[j], self._inv[j], self._slot[j] = v, i, s
        self._where_pos[s[: len(live)]] = np.arange(len(live))
        self._size[j] = len(live)
        self.dead -= dead
        self._dead[j] = 0

    def remove(self, slots: np.ndarray, src: np.ndarray, dst: np.ndarray) -> None:
        if len(slots):
            wl, wp = self._where_list[slots], self._where_pos[slots]
            for j, p in zip(wl.tolist(), wp.tolist()):  # tombstones (one write each, no copy)
                self._slot[j][p] = -1
            np.add.at(self._dead, wl, 1)
            self.dead += len(slots)
        if len(src):
            wl, wp = self._where_list[src], self._where_pos[src]
            for j, p, d_ in zip(wl.tolist(), wp.tolist(), dst.tolist()):
                self._slot[j][p] = d_
            self._where_list[dst], self._where_pos[dst] = wl, wp
        self.n -= len(slots)

    def keys(self, slots: np.ndarray) -> np.ndarray:
        out = np.empty((len(slots), self.d), np.float32)
        for r, (j, p) in enumerate(zip(self._where_list[slots].tolist(), self._where_pos[slots].tolist())):
            out[r] = self._vec[j][p]
        return out

    def reserve(self, rows: int) -> None:
        """Nothing to do: lists grow one at a time."""

    def snapshot(self, copy: bool = True) -> Callable[[], tuple[np.ndarray, np.ndarray]]:
        n = self.n  # list rows below their size are never rewritten: references suffice
        parts = [(self._vec[j], self._inv[j], self._slot[j][: self._size[j]].copy()) for j in range(self.nlist)]

        def gather():
            keys = np.empty((n, self.d), np.float32)  # (n, d) in slot order
            inv = np.empty(n, np.float32)
            for v, i, s in parts:
                live = np.nonzero(s >= 0)[0]
                keys[s[live]] = v[live]
                inv[s[live]] = i[live]
            return keys, inv

        return gather

    # -------------------------------------------------------------- persistence
    def capture(self, ids: np.ndarray) -> Callable[[], tuple[dict, dict]]:
        """What :func:`.index_file.write_index_file` saves, taken with the bank's lock held and cheap: the
        entry ids of each list's live rows in row order (``ids`` (n,) is the entry id of each
        slot).  The rows themselves are read by the returned callable, which needs no lock
        (rows below a list's size are never rewritten, as for :meth:`snapshot`); it gives
        ``(arrays, meta)``."""
        parts = []
        for j in range(self.nlist):
            s = self._slot[j][: self._size[j]]
            live = np.nonzero(s >= 0)[0]  # (live_j,) rows
            parts.append((self._vec[j], live, ids[s[live]]))
        q = _Quantizer(self.q.top, self.q.centroids.copy(), self.q.bounds.copy())  # a split rewrites rows in place
        meta = {"d": self.d, "nlist": self.nlist, "nprobe": self.nprobe, "trained_on": int(self.trained_on),
                "built_imbalance": float(self.built_imbalance)}

        def gather() -> tuple[dict, dict]:
            eids = np.concatenate([e for _, _, e in parts]).astype(np.int64)  # (n,) list by list
            fps = np.concatenate([key_fingerprints(v[live]) for v, live, _ in parts])  # (n,)
            arrays = {"top": q.top, "centroids": q.centroids, "bounds": q.bounds, "ids": eids,
                      "counts": np.array([len(e) for _, _, e in parts], np.int64), "fingerprints": fps}
            return arrays, {**meta, "entries": int(eids.size), "min_id": int(eids.min()) if eids.size else 0,
                            "max_id": int(eids.max()) if eids.size else 0}

        return gather

    @classmethod
    def restore(cls, arrays: dict, meta: dict, keys: np.ndarray, inv: np.ndarray,
                ids: np.ndarray) -> "IVFIndex":
        """An index from a saved one (:func:`.index_file.read_index_file`) over the bank's entries as they
        are now: ``keys`` (n, d) raw, ``inv`` (n,), ``ids`` (n,) the entry id of each slot
        (what :class:`RestoringIndex` does while a bank loads, in one step).  Raises
        :class:`IndexFileError` when it covers fewer than ``STALE_KEEP`` of the entries."""
        r = RestoringIndex(arrays, meta, lambda a, b: ids[a:b])
        r.reserve(keys.shape[0])
        r.add(keys, inv)
        idx = r.finish()
        if idx.n and idx.loaded["kept"] < STALE_KEEP * idx.n:
            raise IndexFileError(f"covers only {idx.loaded['kept']} of the {idx.n} stored entries ({idx.loaded}): stale")
        return idx

    # -------------------------------------------------------------- search
    def search(self, q: np.ndarray, k: int, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        Q = q.shape[0]
        P = min(self.nprobe, self.nlist)
        if Q == 1 and P < self.nlist:  # one query (the common case): the fewest numpy calls
            s = self.q.centroids @ q[0]  # (nlist,)
            if P <= ARGMAX_PROBES:  # a few argmax passes beat a selection's dozen numpy calls
                probes = []
                for _ in range(P):
                    j = int(s.argmax())
                    probes.append(j)
                    s[j] = -np.inf
            else:
                probes = np.nonzero(s >= kth_largest(s, P))[0][:P].tolist()
            one = self._probe_one(q[0], probes, k, ids)
            if one is not None:
                return one[0][None], one[1][None]
        out_slot = np.empty((Q, k), np.int64)
        out_sim = np.empty((Q, k), np.float32)
        width_est = int(np.sort(self._size)[-P:].sum()) if P < self.nlist else int(self._size.sum())
        qc = _q_chunk(max(self.nlist, width_est))
        for a in range(0, Q, qc):
            qq = q[a : a + qc]  # (Qc, d)
            probes = self.q.probes(qq, P)  # (Qc, P)
            if qq.shape[0] == 1:  # one query: its lists' similarities side by side, one top-k
                one = self._probe_one(qq[0], probes[0], k, ids)
                if one is not None:
                    out_slot[a], out_sim[a] = one
                    continue
            sl, sm, short = self._probe(qq, probes, k, ids)
            if short.size:  # fewer than k live entries in the probed lists: scan them all
                everything = np.broadcast_to(np.arange(self.nlist), (short.size, self.nlist))
                sl[short], sm[short], _ = self._probe(qq[short], everything, k, ids)
            out_slot[a : a + qc], out_sim[a : a + qc] = sl, sm
        return out_slot, out_sim

    def _probe_one(self, q0: np.ndarray, lists, k: int, ids: np.ndarray):
        """Top-k of one unit query (d,) over ``lists`` (P,); None if they hold fewer than k live.
        One product per list written straight into one candidate buffer, scaled in place, each
        candidate's slot beside it (one list: its own slot array, no copy); then one threshold,
        and a lexsort of the few at or above it."""
        lists = lists if isinstance(lists, list) else lists.tolist()
        sizes = self._size[lists].tolist()
        C = sum(sizes)
        if C < k:
            return None
        one = len(lists) == 1
        if not one and C <= GATHER_ROWS * len(lists):  # small lists: three copies and one product beat 3 calls a list
            v = np.concatenate([self._vec[j][:nj] for j, nj in zip(lists, sizes)])  # (C, d)
            s = v @ q0  # (C,)
            s *= np.concatenate([self._inv[j][:nj] for j, nj in zip(lists, sizes)])
            sl = np.concatenate([self._slot[j][:nj] for j, nj in zip(lists, sizes)])  # (C,)
        else:
            s = np.empty(C, np.float32)  # (C,) similarities, list after list
            sl = None if one else np.empty(C, np.int64)  # (C,) the slot of each candidate (one list: its own array)
            o = 0
            for j, nj in zip(lists, sizes):
                if nj:
                    e = o + nj
                    np.dot(self._vec[j][:nj], q0, out=s[o:e])
                    np.multiply(s[o:e], self._inv[j][:nj], out=s[o:e])
                    if sl is not None:
                        sl[o:e] = self._slot[j][:nj]
                    o = e
            if one:
                sl = self._slot[lists[0]][:C]
        if self.dead:  # tombstones (slot -1) out
            live = sl >= 0
            if int(live.sum()) < k:
                return None
            s, sl = s[live], sl[live]
            c = topk_rows(s[None], ids[sl], k)[0]  # (k,)
            return sl[c], s[c]
        c = np.nonzero(s >= kth_largest(s, k))[0]  # (>= k,) k, more on a tie at the cut
        sl, sc = sl[c], s[c]
        o = np.lexsort((ids[sl], -sc))[:k]  # similarity descending, then entry id
        return sl[o], sc[o]

    def _probe(self, qq: np.ndarray, probes: np.ndarray, k: int, ids: np.ndarray):
        """Top-k of queries qq (Qc, d) over their probed lists (Qc, P). Returns slots (Qc, k),
        sims (Qc, k), and the rows that had fewer than k live candidates."""
        Qc, P = probes.shape
        sizes = self._size[probes]  # (Qc, P)
        offs = np.cumsum(sizes, axis=1) - sizes  # (Qc, P) first candidate column of each probe
        width = max(int(sizes.sum(axis=1).max()), k)
        cand_sim = np.full((Qc, width), -np.inf, np.float32)
        cand_slot = np.full((Qc, width), -1, np.int64)
        flat = probes.ravel()  # (Qc * P,)
        order = np.argsort(flat, kind="stable")
        lists, starts = np.unique(flat[order], return_index=True)
        ends = np.append(starts[1:], len(order))
        for j, s0, s1 in zip(lists.tolist(), starts.tolist(), ends.tolist()):
            nj = int(self._size[j])
            if nj == 0:
                continue
            pairs = order[s0:s1]
            qi, pr = np.divmod(pairs, P)  # queries probing list j, and at which probe rank
            s = qq[qi] @ self._vec[j][:nj].T  # (m, nj)
            s *= self._inv[j][:nj]
            if len(qi) == 1:
                o = int(offs[qi[0], pr[0]])
                cand_sim[qi[0], o : o + nj] = s[0]
                cand_slot[qi[0], o : o + nj] = self._slot[j][:nj]
            else:
                cols = offs[qi, pr][:, None] + np.arange(nj)  # (m, nj)
                cand_sim[qi[:, None], cols] = s
                cand_slot[qi[:, None], cols] = self._slot[j][:nj]
        tomb = cand_slot < 0
        cand_sim[tomb] = -np.inf
        live = width - tomb.sum(axis=1)  # (Qc,)
        short = np.nonzero(live < k)[0]
        key = ids[np.maximum(cand_slot, 0)]  # (Qc, width) tie-breaker
        if short.size:  # keep the shape; those rows are answered by the caller's full scan
            cand_sim[short, :k] = 0.0
        c = topk_rows(cand_sim, key, k)  # (Qc, k)
        return np.take_along_axis(cand_slot, c, 1), np.take_along_axis(cand_sim, c, 1), short

    def imbalance(self) -> float:
        """nlist * sum(size^2) / n^2 over live rows: 1 when every list is equal."""
        live = (self._size - self._dead).astype(np.float64)
        tot = live.sum()
        return float(self.nlist * (live**2).sum() / tot**2) if tot else 1.0

    def info(self) -> dict:
        blocks = {id(v.base if v.base is not None else v): (v.base if v.base is not None else v) for v in self._vec}
        nbytes = sum(b.nbytes for b in blocks.values())  # the build's block plus lists grown since
        return {"kind": self.kind, "entries": self.n, "nlist": self.nlist, "nprobe": self.nprobe, "tombstones": int(self.dead), "trained_on": int(self.trained_on),
                "imbalance": round(self.imbalance(), 3), "key_bytes": int(nbytes), "origin": self.origin, "splits": self.splits,
                **({"loaded": dict(self.loaded)} if self.loaded is not None else {})}


class RestoringIndex:
    """A saved IVF being restored while its bank loads (``Bank.begin_load`` .. ``finish_load``).

    The bank's load adds its entries in slots 0, 1, ...; each key whose entry id the file has,
    with the same fingerprint, is written straight into its saved list and row (no exact copy
    of the keys first); the others (inserted after the save, or changed) are kept aside.
    :meth:`finish` gives the :class:`IVFIndex`: saved entries that were not loaded (removed
    since the save) are tombstones, the kept-aside ones are appended to their nearest lists.
    So it holds exactly the loaded entries, whatever file it came from, and ``loaded`` counts
    what was kept, added, changed and dropped.  ``ids_of(a, b)`` gives the entry ids of slots
    a..b-1 (the bank writes them before it adds the keys)."""

    kind = "restoring"

    def __init__(self, arrays: dict, meta: dict, ids_of: Callable[[int, int], np.ndarray]):
        counts = arrays["counts"]  # (nlist,)
        self.idx = idx = IVFIndex(int(meta["d"]), _Quantizer(arrays["top"], arrays["centroids"], arrays["bounds"]),
                                  int(meta["nprobe"]))
        idx.trained_on, idx.built_imbalance = int(meta["trained_on"]), float(meta["built_imbalance"])
        self.ids_of = ids_of
        self.n = 0
        nl = idx.nlist
        caps = counts + np.ceil(counts * LIST_SLACK).astype(np.int64) + 4  # (nlist,) as a build lays out
        offs = np.concatenate(([0], np.cumsum(caps)[:-1]))
        starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
        self.base = np.empty((int(caps.sum()), idx.d), np.float32)  # all lists in one block
        self.base.fill(0.0)  # touched in order now, so the scattered writes below do not fault pages at random
        self.binv = np.zeros(self.base.shape[0], np.float32)
        self.bslot = np.full(self.base.shape[0], -1, np.int64)  # -1: a saved entry not (yet) loaded
        sids = arrays["ids"]  # (S,) list by list, in row order
        self.list_of = np.repeat(np.arange(nl), counts)  # (S,) saved list of each saved entry
        self.row_of = np.arange(sids.size) - np.repeat(starts, counts)  # (S,) its row in that list
        self.dest = offs[self.list_of] + self.row_of  # (S,) its row in the block
        self.sorter = np.argsort(sids, kind="stable")
        self.sorted_ids = sids[self.sorter]
        self.fps = arrays["fingerprints"]  # (S,)
        self.found = np.zeros(sids.size, bool)
        self.changed = 0
        self.aside: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (slots, keys, inv) to assign at finish
        self.caps, self.offs, self.counts = caps, offs, counts
        self.where_list = np.zeros(0, np.int32)
        self.where_pos = np.zeros(0, np.int64)

    def reserve(self, rows: int) -> None:
        if self.where_list.shape[0] < rows:
            wl, wp = np.zeros(rows, np.int32), np.zeros(rows, np.int64)
            wl[: self.n], wp[: self.n] = self.where_list[: self.n], self.where_pos[: self.n]
            self.where_list, self.where_pos = wl, wp

    def add(self, keys: np.ndarray, inv: np.ndarray) -> None:
        b = keys.shape[0]
        a0 = self.n
        self.reserve(a0 + b)
        ids = self.ids_of(a0, a0 + b)  # (B,)
        S = self.sorted_ids.size
        if S:
            pos = np.minimum(np.searchsorted(self.sorted_ids, ids), S - 1)  # (B,)
            k = self.sorter[pos]  # (B,) index into the saved arrays, where found
            hit = self.sorted_ids[pos] == ids
            same = hit & (key_fingerprints(keys) == self.fps[k])  # (B,)
            self.changed += int((hit & ~same).sum())
        else:
            k, same = np.zeros(b, np.int64), np.zeros(b, bool)
        r = np.nonzero(same)[0]  # (K,) rows of this batch going to their saved place
        kk = k[r]
        dest = self.dest[kk]
        self.base[dest] = keys[r]
        self.binv[dest] = inv[r]
        self.bslot[dest] = a0 + r
        self.found[kk] = True
        self.where_list[a0 + r] = self.list_of[kk]
        self.where_pos[a0 + r] = self.row_of[kk]
        miss = np.nonzero(~same)[0]
        if miss.size:
            self.aside.append((a0 + miss, keys[miss].copy(), inv[miss].copy()))
        self.n += b

    def finish(self) -> IVFIndex:
        idx = self.idx
        idx._vec, idx._inv, idx._slot = [], [], []
        for j in range(idx.nlist):  # views: each list contiguous inside the block
            o, c = self.offs[j], self.caps[j]
            idx._vec.append(self.base[o : o + c])
            idx._inv.append(self.binv[o : o + c])
            idx._slot.append(self.bslot[o : o + c])
        idx._size = self.counts.astype(np.int64).copy()
        idx._born = idx._size.copy()
        idx._dead = np.bincount(self.list_of[~self.found], minlength=idx.nlist).astype(np.int64)  # removed since the save
        idx.dead = int(idx._dead.sum())
        idx._where_list, idx._where_pos = self.where_list, self.where_pos
        kept = int(self.found.sum())
        idx.n = self.n  # the aside rows are placed next (their slots are below n)
        added = 0
        for slots, keys, inv in self.aside:
            idx._place(slots, keys, inv)
            added += len(slots)
        idx.origin = "loaded"
        idx.loaded = {"kept": kept, "added": added - self.changed, "changed": self.changed,
                      "dropped": int(self.found.size - kept - self.changed)}
        self.base = self.binv = self.bslot = None
        self.aside = []
        return idx
