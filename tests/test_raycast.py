"""sims/raycast.cast_rays against a NumPy slab test on random boxes and rays."""
import numpy as np
import jax.numpy as jnp

from sims.raycast import cast_rays


def _numpy_cast(lo, hi, valid, origins, dirs, max_dist):
    """Per ray: nearest entry distance among valid boxes (float32 slabs), the first box holding
    it; (inf, -1) on a miss or beyond max_dist."""
    f = np.float32
    d = np.where(np.abs(dirs) < 1e-9, f(1e-9), dirs).astype(f)
    inv = (f(1.0) / d)[:, None, :]
    t0 = (lo[None] - origins[:, None]) * inv
    t1 = (hi[None] - origins[:, None]) * inv
    near = np.minimum(t0, t1).max(-1)
    far = np.maximum(t0, t1).min(-1)
    t = np.where((far >= near) & (near > 0) & valid[None], near, np.inf).astype(f)
    best = t.min(-1)
    box = np.argmin(t, axis=-1)
    hit = np.isfinite(best) & (best <= max_dist)
    return np.where(hit, best, np.inf), np.where(hit, box, -1)


def test_cast_rays_matches_numpy_with_misses_and_ties():
    rng = np.random.default_rng(0)
    g, n = 40, 3000
    centre = rng.uniform(-4, 4, (g, 3)).astype(np.float32)
    half = rng.uniform(0.1, 1.0, (g, 3)).astype(np.float32)
    lo, hi = centre - half, centre + half
    lo[7], hi[7] = lo[3], hi[3]  # a duplicate box: a tie the first index must win
    valid = rng.random(g) < 0.8
    valid[3] = valid[7] = True
    origins = rng.uniform(-6, 6, (n, 3)).astype(np.float32)
    dirs = rng.normal(size=(n, 3)).astype(np.float32)
    dirs[:100] = centre[3] - origins[:100]  # some rays aimed at the duplicated box
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    for max_dist in (np.inf, 3.0):
        t, box = cast_rays(jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(valid),
                           jnp.asarray(origins), jnp.asarray(dirs), max_dist)
        t_ref, box_ref = _numpy_cast(lo, hi, valid, origins, dirs, np.float32(max_dist))
        box = np.asarray(box)
        assert (box == -1).any() and (box >= 0).any()
        assert max_dist < np.inf or (box == 3).any()
        assert not (box == 7).any()
        np.testing.assert_array_equal(box, box_ref)
        np.testing.assert_allclose(np.asarray(t), t_ref, rtol=1e-6)
