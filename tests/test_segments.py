"""ofjax.segments.segment_sum against jax.ops.segment_sum (ids outside [0, K) dropped)."""
from __future__ import annotations

import jax
import numpy as np
import pytest

from ofjax.segments import segment_sum


@pytest.mark.parametrize("shape", [(50,), (50, 3), (7, 2, 2)])
def test_matches_jax_segment_sum(shape):
    rng = np.random.default_rng(len(shape))
    data = rng.normal(size=shape).astype(np.float32)
    ids = rng.integers(-2, 7, shape[0]).astype(np.int32)  # some outside [0, 5)
    got = np.asarray(jax.jit(segment_sum, static_argnums=2)(data, ids, 5))
    want = np.asarray(jax.ops.segment_sum(data, ids, num_segments=5))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # the float64 sum by hand
    ref = np.zeros((5,) + shape[1:])
    for d, i in zip(data.astype(np.float64), ids):
        if 0 <= i < 5:
            ref[i] += d
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
