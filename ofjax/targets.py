"""Target masks -> 3D object centroids (MaskDepth, ProjectToWorld, AddCentroid of the paper).

A segmenter answers with a label image (0 = background, m = mask m) instead of M boolean masks:
the same information for non-overlapping masks, at 1/M of the memory when thousands of episodes
run at once.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ofjax.camera import backproject, to_world
from ofjax.segments import segment_sum


def mask_centroids(labels, depth, T_wc, K, max_masks: int, min_pixels: int, max_depth=5.0):
    """World centroid of each mask's depth points.

    Args:
      labels: (H, W) int32 mask index per pixel, 0 = none, 1..M.
      depth: (H, W) float32 z-depth, m (0 = no return).
      T_wc: (4, 4) camera-to-world.  K: (3, 3) intrinsics.
      max_masks: M (static).  min_pixels: masks with fewer valid-depth pixels are ignored.
    Returns:
      pos (M, 3) float32 world centroids, m; valid (M,) bool.
    """
    ok = (labels > 0) & (depth > 0.0) & (depth <= max_depth)
    seg = jnp.where(ok, labels - 1, max_masks).reshape(-1)  # bucket M collects the rest
    pts = to_world(backproject(depth, K), T_wc).reshape(-1, 3)
    total = segment_sum(pts, seg, max_masks + 1)[:max_masks]
    count = jax.ops.segment_sum(jnp.ones_like(seg, jnp.float32), seg,
                                num_segments=max_masks + 1)[:max_masks]
    valid = count >= min_pixels
    return jnp.where(valid[:, None], total / jnp.maximum(count, 1.0)[:, None], 0.0), valid
