"""Float comparisons whose tolerance follows from the arithmetic, for tests that must hold on any
x86-64 machine, BLAS build and thread count.

A float32 dot product of d terms is summed in an order the BLAS kernel chooses (by CPU, build,
matrix shape and threads).  Its error is at most ``gamma_d * sum|x_i y_i| <= d * u * |x| |y|``
(u = eps / 2, Higham, Accuracy and Stability of Numerical Algorithms, 3.1), so two ways of
computing the cosine similarity of unit vectors differ by at most about ``d * eps``; the scaling
by 1 / ||k|| (itself correctly rounded) adds a few more roundings.  ``cosine_tol(d)`` is that
bound.  Rankings by such similarities may swap two entries whose values are closer than the
bound, and only those: ``assert_same_ranking`` checks ids only where the gaps are wider.
"""

from __future__ import annotations

import numpy as np

EPS32 = float(np.finfo(np.float32).eps)  # 1.19e-07


def cosine_tol(d: int) -> float:
    """Bound on the difference of two float32 evaluations of a cosine similarity of dim ``d``:
    d roundings in the dot product, about 4 in the normalisations, each at most eps / 2; doubled
    for the two evaluations compared."""
    return (d + 4) * EPS32


def assert_same_ranking(ids_a, sims_a, ids_b, sims_b, tol: float) -> None:
    """Two top-k answers (ids and similarities, best first) agree up to float rounding.

    The similarities, rank by rank, within ``tol``.  The ids rank by rank, except inside a run of
    ranks whose similarities are within ``2 * tol`` of each other (a near tie whose order the
    summation order may flip): there the sets of ids must match.  The last run may reach past
    rank k (an entry just outside the top k may tie with the last one), so its ids are not
    compared; its similarities are.
    """
    ids_a, ids_b = np.asarray(ids_a), np.asarray(ids_b)
    sa, sb = np.asarray(sims_a, np.float64), np.asarray(sims_b, np.float64)
    assert ids_a.shape == ids_b.shape and sa.shape == sb.shape == ids_a.shape, (ids_a.shape, ids_b.shape)
    np.testing.assert_allclose(sa, sb, rtol=0, atol=tol)
    k = len(sa)
    start = 0
    for i in range(1, k + 1):
        if i == k or abs(sa[i - 1] - sa[i]) > 2 * tol:  # a gap: ranks start..i-1 form one run
            if i < k:  # the last run may continue past rank k: not compared by id
                assert sorted(ids_a[start:i].tolist()) == sorted(ids_b[start:i].tolist()), (
                    f"ranks {start}..{i - 1} differ: {ids_a.tolist()} vs {ids_b.tolist()} (sims {sa.tolist()})")
            start = i


def assert_same_answers(a, b, tol: float) -> None:
    """Batches of answers (ids (Q, k), sims (Q, k)) [+ one answer (ids (k,), sims (k,))]: the
    same ranking row by row, up to ``tol`` (``assert_same_ranking``)."""
    pairs = list(zip(a, b))
    for (ia, ib), (sa, sb) in zip(pairs[0::2], pairs[1::2]):
        ia, ib, sa, sb = np.atleast_2d(ia), np.atleast_2d(ib), np.atleast_2d(sa), np.atleast_2d(sb)
        for row in range(ia.shape[0]):
            assert_same_ranking(ia[row], sa[row], ib[row], sb[row], tol)
