"""Ray / axis-aligned-box intersection in plain XLA: the primitive every sensor builds on.

Reference semantics (the renderer's fast paths must match them): a ray hits the nearest box whose
slab interval [t_near, t_far] has t_near in (0, max_dist]. A ray that starts inside a box does not
hit that box (cameras never start inside geometry).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

_EPS = 1e-9


def ray_box_t(origin, direction, lo, hi):
    """Entry distance of one ray into boxes, inf where missed.

    Args:
      origin: (3,) ray origin, m.  direction: (3,) unit direction.
      lo, hi: (G, 3) box corners.
    Returns:
      (G,) float32 distance along the ray to the box surface; inf on a miss or when the ray
      starts inside the box (a camera never starts inside geometry).
    """
    inv = 1.0 / jnp.where(jnp.abs(direction) < _EPS, _EPS, direction)
    t0 = (lo - origin) * inv
    t1 = (hi - origin) * inv
    t_near = jnp.max(jnp.minimum(t0, t1), axis=-1)
    t_far = jnp.min(jnp.maximum(t0, t1), axis=-1)
    hit = (t_far >= t_near) & (t_near > 0.0)
    return jnp.where(hit, t_near, jnp.inf)


def cast_rays(lo, hi, valid, origins, directions, max_dist=jnp.inf):
    """Nearest hit of each ray against every valid box (the plain reference path).

    Args:
      lo, hi: (G, 3) box corners; valid: (G,) bool.
      origins: (N, 3); directions: (N, 3) unit vectors.
      max_dist: hits farther than this count as misses.
    Returns:
      t: (N,) float32 hit distance (inf on a miss); box: (N,) int32 box index (-1 on a miss).
    """
    def one(o, d):
        t = jnp.where(valid, ray_box_t(o, d, lo, hi), jnp.inf)
        # argmin's first index of the minimum as two plain reductions: the nearest distance,
        # then the least index holding it. XLA's GPU compiler is slower on a variadic (value,
        # index) reduction fused with the slab test (view-point visibility: 2.5 s against 2.1 s
        # on an H100, the same view points).
        ti = jnp.min(t)
        i = jnp.min(jnp.where(t == ti, jnp.arange(t.shape[0], dtype=jnp.int32), t.shape[0]))
        ok = (ti < jnp.inf) & (ti <= max_dist)
        return jnp.where(ok, ti, jnp.inf), jnp.where(ok, i, -1).astype(jnp.int32)

    return jax.vmap(one)(origins, directions)
