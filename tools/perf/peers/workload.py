"""The work every peer gets: the same seeded keys, gating sequences and queries, and the exact
answer they are scored against.

* keys: ``clusters`` random unit centres in R^d, each key a centre plus Gaussian noise of norm
  about ``spread``, normalised (skills of one task lie near each other: cosine ~0.8 to their
  centre, ~0.65 between two keys of one cluster with the defaults);
* values: one L x N gating sequence per key, each step a Dirichlet(1) draw over the N experts;
* queries: a random key plus noise of norm about ``query_noise``, normalised (a new observation
  near a stored skill, with its cluster's other keys competing for the top 8).
"""

from __future__ import annotations

import numpy as np


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def make_bank(m: int, d: int, n_experts: int, seg_len: int, *, clusters: int = 64, spread: float = 0.75,
              seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``m`` entries: keys (m, d) float32 unit vectors, values (m, L, N) float32."""
    rng = np.random.default_rng(seed)
    centres = _unit(rng.normal(size=(clusters, d)))
    which = rng.integers(0, clusters, size=m)
    keys = _unit(centres[which] + rng.normal(scale=spread / np.sqrt(d), size=(m, d)))
    values = rng.dirichlet(np.ones(n_experts), size=(m, seg_len)).astype(np.float32)
    return keys, values


def make_queries(keys: np.ndarray, n: int, *, query_noise: float = 0.5, seed: int = 1) -> np.ndarray:
    """``n`` queries (n, d) float32 unit vectors, each near one of ``keys``."""
    rng = np.random.default_rng(seed)
    m, d = keys.shape
    base = keys[rng.integers(0, m, size=n)]
    return _unit(base + rng.normal(scale=query_noise / np.sqrt(d), size=(n, d)))


def exact_top(keys: np.ndarray, queries: np.ndarray, k: int, chunk: int = 64) -> np.ndarray:
    """The exact top-``k`` rows of ``keys`` by cosine similarity for each query: (Q, k) int64,
    most similar first (keys and queries are unit vectors: cosine is the dot product; float32,
    ``chunk`` queries at a time so that M = 1e5 stays small)."""
    out = np.empty((len(queries), k), dtype=np.int64)
    for s in range(0, len(queries), chunk):
        sims = queries[s:s + chunk] @ keys.T  # (c, M) float32
        top = np.argpartition(-sims, k - 1, axis=1)[:, :k]
        order = np.argsort(-np.take_along_axis(sims, top, axis=1), axis=1, kind="stable")
        out[s:s + chunk] = np.take_along_axis(top, order, axis=1)
    return out


def recall_at_k(exact: np.ndarray, found: np.ndarray) -> float:
    """Mean over queries of |found ∩ exact| / k, for (Q, k) row numbers."""
    k = exact.shape[1]
    return float(np.mean([len(set(a) & set(b)) / k for a, b in zip(exact.tolist(), found.tolist())]))
