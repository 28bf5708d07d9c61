"""The IVF's bulk assignment: exact by default (``ASSIGN_TOP`` 0, every key against every list),
and the two-level shortcut (``top`` > 0) that it replaced, against the exact nearest list.

Keys with more natural clusters than lists (2,000 Gaussian centres, 566 lists), the regime of
the 1e6 benchmark where the 2- and 4-top-centroid assignments misplaced keys and cost recall."""

import numpy as np
import pytest

from skillmemo.memory_server import index as ix

from float_tol import cosine_tol  # noqa: E402


@pytest.fixture(scope="module")
def built():
    rng = np.random.default_rng(1)
    m, d = 20_000, 64
    centres = rng.standard_normal((2_000, d), dtype=np.float32)
    keys = centres[rng.integers(0, 2_000, m)] + 0.5 * rng.standard_normal((m, d), dtype=np.float32)  # (m, d)
    inv = (1.0 / np.linalg.norm(keys, axis=1)).astype(np.float32)  # (m,)
    idx = ix.IVFIndex.build(keys, inv, seed=0)
    unit = keys * inv[:, None]  # (m, d)
    return idx, unit, ix._assign(unit, idx.q.centroids)  # exact nearest list (m,)


def test_all_top_centroids_is_the_exact_assignment(built):
    idx, unit, exact = built
    k1 = idx.q.top.shape[0]
    assert k1 > 8 and idx.nlist > 64  # the two-level path, not the small-bank exact one
    for top in (k1, k1 + 5):  # k1 + 5: clipped to K1
        got = idx.q.assign_bulk(unit, top=top)
        # The two-level route scores a key against the centroids in other matrix products than the
        # exact one, so BLAS may sum in another order: a key between two lists whose scores are
        # within float32 rounding (cosine_tol) may go to either.  Any other difference is a bug.
        diff = np.flatnonzero(got != exact)
        c = idx.q.centroids.astype(np.float64)
        gap = np.abs(np.einsum("id,id->i", unit[diff], c[got[diff]] - c[exact[diff]]))  # (n_diff,) in float64
        assert (gap <= cosine_tol(unit.shape[1])).all(), (len(diff), gap.max(initial=0))


def test_more_top_centroids_agree_more_with_exact(built):
    idx, unit, exact = built
    agree = [float((idx.q.assign_bulk(unit, top=t) == exact).mean()) for t in (1, 2, 4, 8)]
    assert agree == sorted(agree) and agree[0] < agree[-1] < 1.0, agree  # the shortcut misplaces some keys
    np.testing.assert_array_equal(idx.q.assign_bulk(unit, top=0), exact)  # 0: exact


def test_build_places_keys_in_their_exact_nearest_list(built):
    idx, _, exact = built
    assert ix.ASSIGN_TOP == 0  # exact, the default
    placed = idx._where_list[: idx.n]  # (m,) the list each slot was laid into
    np.testing.assert_array_equal(placed, exact)  # the same blocked products: the same argmax
    # every key is in exactly one list, and the lists hold all of them
    assert int(idx._size.sum()) == idx.n == len(exact)


def test_flat_refinement_raises_recall_per_probe(monkeypatch):
    """The two-level training fits each child only to its top centroid's keys, so a natural
    cluster on a border is split between lists; the flat Lloyd pass over all lists
    (``REFINE_ITERS``) moves the borders.  400 queries, 3,200 neighbour slots: measured 0.793 ->
    0.857 at nprobe 1 and 0.868 -> 0.916 at nprobe 2 (seeded, 566 lists); a per-query paired
    difference has a standard error of about 0.01, so 0.03 is three of them."""
    assert ix.REFINE_ITERS == 1
    rng = np.random.default_rng(1)
    m, d = 20_000, 64
    centres = rng.standard_normal((2_000, d), dtype=np.float32)
    keys = centres[rng.integers(0, 2_000, m)] + 0.5 * rng.standard_normal((m, d), dtype=np.float32)  # (m, d)
    inv = (1.0 / np.linalg.norm(keys, axis=1)).astype(np.float32)
    q = keys[rng.integers(0, m, 400)] + 0.5 * rng.standard_normal((400, d), dtype=np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)  # (400, d) unit
    ids = np.arange(1, m + 1)
    ex = ix.ExactIndex(d, m)
    ex.add(keys, inv)
    ref = ex.search(q, 8, ids)[0]  # (400, 8) exact

    def recall(idx, p):
        idx.nprobe = p
        got = idx.search(q, 8, ids)[0]
        return float(np.mean([len(set(a) & set(b)) / 8 for a, b in zip(ref.tolist(), got.tolist())]))

    refined = ix.IVFIndex.build(keys, inv, seed=0)
    monkeypatch.setattr(ix, "REFINE_ITERS", 0)
    plain = ix.IVFIndex.build(keys, inv, seed=0)
    assert refined.nlist == plain.nlist  # the same lists, other borders
    assert not np.array_equal(refined.q.centroids, plain.q.centroids)
    for p in (1, 2):
        assert recall(refined, p) >= recall(plain, p) + 0.03, p
    # a refined build still places every key in its exact nearest list
    np.testing.assert_array_equal(refined._where_list[:m], ix._assign(keys * inv[:, None], refined.q.centroids))
