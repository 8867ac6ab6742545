"""Float segment sums that give the same bits on every run, on any backend.

``jax.ops.segment_sum`` is a scatter-add; on a GPU its float additions are atomics that land in
a different order on each run, so a frontier's summed bearings or a mask's summed points can
differ in the last bit between two runs of one seed, and a threshold that bit crosses sends an
episode another way (seen once in 2,000 episodes on an H200). Integer sums are
exact in any order and can stay scatters.
"""
from __future__ import annotations

import jax.numpy as jnp


def segment_sum(data, segment_ids, num_segments: int):
    """``jax.ops.segment_sum(data, segment_ids, num_segments)``, ids outside [0, K) dropped, as
    a masked reduction over the rows (a fixed summation order; the (N, K, ...) mask is fused
    into the reduction, not stored).

    Args:
      data: (N, ...) float.  segment_ids: (N,) int.  num_segments: K (static).
    Returns:
      (K, ...) sums.
    """
    data = jnp.asarray(data)
    mine = segment_ids[:, None] == jnp.arange(num_segments, dtype=segment_ids.dtype)
    mine = mine.reshape(mine.shape + (1,) * (data.ndim - 1))
    return jnp.sum(jnp.where(mine, data[:, None], jnp.zeros((), data.dtype)), axis=0)
