"""Memory fusion math: align retrieved gating profiles to the chunk and mix them with the gate.

    g'_j = lambda * g_j + (1 - lambda) * (1/n) * sum_n v_n[t'(j)]          j = 0 .. H-1

Time alignment (chunk-wise query at the start of each action chunk)::

    control step      t0     t0+1    t0+2   ...  t0+Ta-1 | t0+Ta  ...        t0+H-1
    chunk step j      0      1       2      ...  Ta-1    | Ta     ...        H-1
                      ^ query q = h(o_{t0-To+1..t0}) sent here, once per chunk
                      |                          executed | predicted, not executed
    retrieved v_n     v_n[0] v_n[1]  v_n[2] ...                         v_n[L-1]
                      (segment step t' = 0 is the segment's first step)

    align="resample" (default):  t'(j) = j * (L-1)/(H-1), linear interpolation between the two
                                 neighbouring segment steps; L == H gives t'(j) = j exactly, i.e.
                                 step j of the chunk fuses with v_n[j].
    align="index":               t'(j) = min(j, L-1); keeps the time scale of the segment and
                                 holds its last gate when the chunk is longer than L.

    align_offset o (FusionConfig; 0 by default): chunk step 0 fuses with segment step o instead,
                                 t'(j) = o + j*(L-1-o)/(H-1) ('resample') or min(o + j, L-1)
                                 ('index').  A centroid key (MemoryBuildConfig.key="mean") is
                                 matched best by the observation in the MIDDLE of its segment,
                                 so the step about to execute is segment step ~L/2: o = L//2.

    next chunk: t1 = t0 + Ta, a new query, a new alignment starting again at t'(0).

Aligned memory (MemoryBuildConfig key="start", value="chunk", stride < L; align="index" or L == H)::

    demo step         s      s+1     ...     s+L-1          (a segment starts at every stride)
    key               h_s                                    the step a chunk planned at s executes first
    value row i       gate(h_s)[i]   i = 0 .. L-1            the router's gate for chunk step i, planned at s
    query at t0       q = h_t0 ~ h_s  ->  v_n[j] is the gate the demo's router gave chunk step j
                                         when it planned from the matching state: chunk step j of
                                         the query fuses with exactly that, no lag.

Each value row is a gate distribution; interpolation and the convex mix keep rows on the
simplex, so ``g'`` is still a distribution.  Top-k and renormalisation follow (moe.py).
"""

from __future__ import annotations

import numpy as np


def align_values(values: np.ndarray, horizon: int, align: str = "resample", offset: int = 0) -> np.ndarray:
    """values (n, L, N) -> (n, H, N) aligned to the chunk steps j = 0..H-1 (chunk step 0 at segment step ``offset``)."""
    v = np.asarray(values, dtype=np.float32)
    if v.ndim != 3:
        raise ValueError(f"values must be (n, L, N), got {v.shape}")
    n, L, N = v.shape
    if not 0 <= offset < L:
        raise ValueError(f"align_offset={offset!r} must be in [0, L={L})")
    if align == "index":
        return v[:, np.minimum(offset + np.arange(horizon), L - 1)]  # (n, H, N)
    if align != "resample":
        raise ValueError(f"align={align!r} must be 'resample' or 'index'")
    if L == horizon and offset == 0:
        return v
    if horizon == 1 or L - offset == 1:
        return np.repeat(v[:, offset : offset + 1], horizon, axis=1)
    tp = offset + np.arange(horizon) * (L - 1 - offset) / (horizon - 1)  # (H,) segment positions t'(j)
    lo = np.floor(tp).astype(np.int64)
    hi = np.minimum(lo + 1, L - 1)
    frac = (tp - lo).astype(np.float32)[None, :, None]  # (1, H, 1)
    return (1 - frac) * v[:, lo] + frac * v[:, hi]  # (n, H, N)


def later_offset(offset: int, L: int, horizon: int, steps: int, align: str = "resample") -> int:
    """The ``align_offset`` of chunk step ``steps`` (an answer one chunk old: its chunk step Ta is
    this chunk's step 0), in segment steps and at most L - 1: ``offset + steps`` for 'index', the
    same stretch as :func:`align_values` for 'resample'."""
    if align == "index" or horizon == 1:
        return min(offset + steps, L - 1)
    return min(offset + int(round(steps * (L - 1 - offset) / (horizon - 1))), L - 1)


def memory_prior(values: np.ndarray, horizon: int, align: str = "resample", offset: int = 0) -> np.ndarray:
    """mean_n v_n[t'(j)]: (n, L, N) -> (H, N)."""
    return align_values(values, horizon, align, offset).mean(axis=0)


def fuse(gate, prior, lam: float):
    """g' = lam * gate + (1 - lam) * prior.  Works on numpy arrays and torch tensors alike.

    gate (B, H, N) or (H, N); prior (H, N) broadcast over the batch.
    """
    if not 0.0 <= lam <= 1.0:
        raise ValueError(f"lam={lam!r} must be in [0, 1]")
    if tuple(gate.shape[-2:]) != tuple(prior.shape[-2:]):
        raise ValueError(f"prior shape {tuple(prior.shape)} does not match gate steps x experts {tuple(gate.shape[-2:])}")
    return lam * gate + (1.0 - lam) * prior
