"""models/upsample.py: the 2-tap gather form of the align-corners x2 upsampling gives the dense
interpolation matrices' values (backbone.upsample2x_align_corners), with and without valid extents."""

import jax.numpy as jnp
import numpy as np
import pytest

from topicfm_jax.models import backbone, upsample


@pytest.mark.parametrize("h,w", [(1, 1), (1, 5), (2, 3), (15, 20), (30, 40)])
def test_gather_equals_dense_matrices(h, w):
    rng = np.random.default_rng(h * 100 + w)
    x = jnp.asarray(rng.normal(size=(3, h, w, 7)).astype(np.float32))
    want = np.asarray(backbone.upsample2x_align_corners(x))
    got = np.asarray(upsample.upsample2x_align_corners(x))
    assert got.shape == (3, 2 * h, 2 * w, 7)
    np.testing.assert_allclose(got, want, rtol=0, atol=4 * np.finfo(np.float32).eps * np.abs(want).max())
    # with real extents (rows, cols) inside the map: full, smaller, a single cell
    vhw = jnp.asarray([[h, w], [max(1, h - 1), max(1, w // 2)], [1, 1]], jnp.int32)
    want = np.asarray(backbone.upsample2x_align_corners(x, vhw))
    got = np.asarray(upsample.upsample2x_align_corners(x, vhw))
    np.testing.assert_allclose(got, want, rtol=0, atol=4 * np.finfo(np.float32).eps * np.abs(want).max())
    assert np.all(got[1, 2 * max(1, h - 1):] == 0) and np.all(got[2, 2:] == 0) and np.all(got[2, :, 2:] == 0)


def test_bfloat16_keeps_its_dtype():
    x = jnp.asarray(np.random.default_rng(0).normal(size=(1, 6, 8, 4)), jnp.bfloat16)
    got = upsample.upsample2x_align_corners(x, jnp.asarray([[6, 8]], jnp.int32))
    want = backbone.upsample2x_align_corners(x, jnp.asarray([[6, 8]], jnp.int32))
    assert got.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(got, np.float32), np.asarray(want, np.float32), atol=0.05)
