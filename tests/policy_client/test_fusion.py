"""Fusion math, exact against hand computation (numpy; the torch check skips without torch)."""

import numpy as np
import pytest

from skillmemo.policy_client.fusion import align_values, fuse, memory_prior  # numpy only


def test_fuse_equal_lengths_by_hand():
    g = np.array([[0.6, 0.3, 0.1], [0.2, 0.2, 0.6]], np.float32)  # (H=2, N=3)
    v = np.array(
        [[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
         [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]], np.float32)  # (n=2, L=2, N=3)
    prior = memory_prior(v, 2)
    assert np.array_equal(prior, np.array([[0.5, 0.0, 0.5], [0.0, 1.0, 0.0]], np.float32))
    out = fuse(g, prior, 0.25)
    # 0.25*g + 0.75*prior, written out
    want = np.array([[0.25 * 0.6 + 0.375, 0.25 * 0.3, 0.25 * 0.1 + 0.375],
                     [0.25 * 0.2, 0.25 * 0.2 + 0.75, 0.25 * 0.6]], np.float32)
    np.testing.assert_allclose(out, want, rtol=0, atol=1e-7)
    np.testing.assert_allclose(out.sum(-1), 1.0, atol=1e-6)
    # torch, batched, same numbers
    torch = pytest.importorskip("torch")
    tout = fuse(torch.from_numpy(g)[None].repeat(3, 1, 1), torch.from_numpy(prior), 0.25)
    np.testing.assert_allclose(tout.numpy(), np.broadcast_to(want, (3, 2, 3)), atol=1e-7)
    assert np.array_equal(fuse(g, prior, 1.0), g)
    assert np.array_equal(fuse(g, prior, 0.0), prior)


def test_resample_by_hand():
    v = np.array([[[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]]], np.float32)  # (1, L=3, N=2)
    a = align_values(v, 5)  # t' = 0, 0.5, 1, 1.5, 2
    want = np.array([[1.0, 0.0], [0.5, 0.5], [0.0, 1.0], [0.25, 0.75], [0.5, 0.5]], np.float32)
    np.testing.assert_allclose(a[0], want, atol=1e-7)
    # downsample L=5 -> H=3: t' = 0, 2, 4
    v5 = np.arange(10, dtype=np.float32).reshape(1, 5, 2)
    np.testing.assert_array_equal(align_values(v5, 3)[0], v5[0, [0, 2, 4]])
    # index alignment holds the last gate
    np.testing.assert_array_equal(align_values(v, 5, "index")[0], v[0, [0, 1, 2, 2, 2]])
    np.testing.assert_array_equal(align_values(v5, 3, "index")[0], v5[0, :3])


def test_bad_inputs():
    with pytest.raises(ValueError, match="lam"):
        fuse(np.ones((2, 2)), np.ones((2, 2)), 1.5)
    with pytest.raises(ValueError, match="prior shape"):
        fuse(np.ones((2, 3)), np.ones((2, 2)), 0.5)
    with pytest.raises(ValueError, match="align"):
        align_values(np.ones((1, 2, 2)), 2, "nearest")


def test_align_offset_starts_the_chunk_inside_the_segment():
    v = np.arange(8, dtype=np.float32)[None, :, None].repeat(2, -1)  # (1, L=8, N=2): row t' holds t'
    got = align_values(v, 4, "index", offset=4)[0, :, 0]
    assert got.tolist() == [4, 5, 6, 7]
    assert align_values(v, 6, "index", offset=4)[0, :, 0].tolist() == [4, 5, 6, 7, 7, 7]  # holds the last
    res = align_values(v, 4, "resample", offset=4)[0, :, 0]
    np.testing.assert_allclose(res, [4, 5, 6, 7])  # t'(j) = 4 + j * (7 - 4) / 3
    np.testing.assert_array_equal(align_values(v, 8, "resample", offset=0), v)  # offset 0: unchanged
    np.testing.assert_allclose(memory_prior(v, 4, "index", 4), got[:, None].repeat(2, -1))
    with pytest.raises(ValueError, match="align_offset=8"):
        align_values(v, 4, "index", offset=8)
