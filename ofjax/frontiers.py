"""Geometric visual frontiers of one RGB-D keyframe, found in the image (no map).

This stands in for FrontierNet's learned distance field and gain head (``ofjax.learned_frontiers``
runs the network; ``AgentConfig.frontiers`` picks one of the two); the post-processing after it
(near-side / jump filters, clustering on weighted [u/W, v/H, cos, sin, depth], centre pixel,
direction, gain, back-projection) follows FrontierNet.

Definition (the NumPy oracle ``ofjax.reference.frontiers`` implements the same, with loops):
  * Work grid: the depth image subsampled with stride s = ceil(W / max_width), taking pixel
    (s * i + s // 2, s * j + s // 2); so 640x480 is processed at 160x120.
  * Observed free space: valid-depth pixels (0 < depth <= max_depth) whose world point lies on the
    floor (world z < floor_tol; the floor is z = 0).
  * A floor pixel p is a frontier pixel if some neighbour q in its (2 window + 1)^2 work-grid
    window (edge-replicated at the image border, so the field of view's edge is never a frontier)
    borders unobserved space:
      - q has no return (beyond range): the space past the floor's visible end is unseen; kept if
        p's depth (the near side) >= near_min; unseen depth extent e = beyond_extent.
      - q is a valid non-floor pixel (wall, object) across an occlusion boundary: jump |d_q - d_p|
        in (thr, jump_max) with near side min(d_p, d_q) >= near_min; e = min(jump, beyond_extent).
        Both signs count: p on the far side (floor seen past a door jamb or beside a box) borders
        the shadow behind the occluder. thr = jump_min + jump_rel * near + jump_slope_rows *
        near^2 s / (h fy) grows with the depth step between adjacent floor rows (h = camera
        height), so a wall meeting the floor never counts as a jump. Floor-to-floor neighbours
        never count: a flat floor is continuous in depth.
  * Per-pixel gain (m^3): the pixel's lateral footprint d s / fx times e times unseen_height, a
    geometric estimate of the unseen volume behind it; cluster gain = sum over its members.
  * Image direction of a frontier pixel: the sum of the window offsets (dx, dy) towards its
    unobserved neighbours (straight up, (0, -1), when they cancel), normalised.
  * Clustering runs on the first max_pixels frontier pixels in raster order (a fixed-size buffer,
    so its cost does not grow with the image). Features [w_pix u/W, w_pix v/H, w_dir cos,
    w_dir sin, w_depth d/max_depth], quantised to integers (1/1000) so that the whole clustering
    is exact integer arithmetic and bit-identical to the oracle. Seeds: deterministic
    farthest-point sampling from the first
    frontier pixel in raster order, stopping when the farthest pixel lies within cluster_radius
    of a seed (so one doorway is not split into K pieces); then kmeans_iters Lloyd steps with
    integer (floor) means. At most K = max_clusters clusters.
  * Per cluster: centre = member pixel nearest the mean (u, v), ties to the lowest index; pos =
    its back-projected world point (on the floor); heading = yaw of the summed unit bearings
    camera -> member in the world xy plane (away from the camera, into the unseen space);
    valid iff it has >= min_pixels members and gain >= g_min. Slots sorted by gain descending
    (stable), invalid slots zeroed.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from flax import struct

from ofjax.camera import pixel_rays, to_world
from ofjax.segments import segment_sum

FEATURE_SCALE = 1000  # integer units per unit of a clustering feature
_FAR = 2**30  # squared feature distance standing in for "no seed here" (fits int32)


@dataclasses.dataclass(frozen=True)
class FrontierConfig:
    """Static detector settings (they decide shapes, loop lengths and compile-time constants).

    Attributes:
      max_clusters: K, frontier slots per frame (paper: 11).
      kmeans_iters: Lloyd iterations after seeding.
      cluster_radius: feature-space distance below which no further seed is placed.
      w_pix, w_dir, w_depth: clustering feature weights (position, direction, depth).
      floor_tol: world z (m) below which a point counts as floor.
      jump_min, jump_rel, jump_slope_rows: occlusion threshold terms (m, 1/m-free, rows).
      jump_max: jumps at or above this (m) are dropped (FACTS: (0.05, 10)).
      near_min: near side closer than this (m) is dropped (FACTS: 0.3 m).
      max_depth: sensor range (m); larger depths count as no return.
      beyond_extent: unseen depth (m) assumed behind a no-return pixel; caps jump extents too.
      unseen_height: height (m) of the unseen volume (the houses' wall height).
      min_pixels: clusters with fewer work-grid members are dropped.
      window: neighbourhood half-size on the work grid.
      max_width: work-grid width cap that sets the stride.
      max_pixels: capacity of the compacted frontier-pixel buffer that is clustered; beyond it,
        the later pixels in raster order (nearer floor, lower in the image) are left out.
    """

    max_clusters: int = 11
    kmeans_iters: int = 8
    cluster_radius: float = 0.2
    w_pix: float = 1.0
    w_dir: float = 0.3
    w_depth: float = 0.5
    floor_tol: float = 0.1
    jump_min: float = 0.05
    jump_rel: float = 0.1
    jump_slope_rows: float = 1.5
    jump_max: float = 10.0
    near_min: float = 0.3
    max_depth: float = 5.0
    beyond_extent: float = 2.0
    unseen_height: float = 2.5
    min_pixels: int = 3
    window: int = 1
    max_width: int = 160
    max_pixels: int = 1024


def stride_for(width: int, cfg: FrontierConfig) -> int:
    """Work-grid stride for an image of ``width`` pixels."""
    return max(1, -(-width // cfg.max_width))


@struct.dataclass
class PixelFrontiers:
    """Per-pixel frontier evidence on the work grid (h, w) = subsampled (H, W).

    Attributes:
      mask: (h, w) bool frontier pixels.
      gain: (h, w) float32 unseen volume behind each frontier pixel, m^3 (0 elsewhere).
      dir_img: (h, w, 2) int32 summed offsets (dx, dy) towards unobserved neighbours.
      depth: (h, w) float32 sampled z-depth, m (0 = no return).
      points: (h, w, 3) float32 world points, m.
      u, v: (h, w) int32 full-resolution pixel column / row of each work-grid pixel.
    """

    mask: jax.Array
    gain: jax.Array
    dir_img: jax.Array
    depth: jax.Array
    points: jax.Array
    u: jax.Array
    v: jax.Array


@struct.dataclass
class Frontiers:
    """K frontier slots of one frame, sorted by gain descending; invalid slots are zero.

    Attributes:
      pix: (K, 2) float32 [u, v] full-resolution pixel of the cluster centre.
      pos: (K, 3) float32 world position of the centre (on the floor), m.
      heading: (K,) float32 world yaw of the frontier direction, rad.
      gain: (K,) float32 estimated unobserved volume, m^3.
      valid: (K,) bool.
    """

    pix: jax.Array
    pos: jax.Array
    heading: jax.Array
    gain: jax.Array
    valid: jax.Array


def _shifted(xp, r, oy, ox):
    """x[i + oy, j + ox] for every (i, j), from xp = x edge-padded by r."""
    h, w = xp.shape[0] - 2 * r, xp.shape[1] - 2 * r
    return xp[r + oy:r + oy + h, r + ox:r + ox + w]


def pixel_frontiers(depth, T_wc, K, cfg: FrontierConfig) -> PixelFrontiers:
    """Frontier pixels, their gains and image directions (see the module docstring).

    Args:
      depth: (H, W) z-depth, m (0 = no return).  T_wc: (4, 4).  K: (3, 3).
    Returns:
      PixelFrontiers on the (ceil(H / s), ceil(W / s)) work grid.
    """
    s = stride_for(depth.shape[1], cfg)
    off = s // 2
    d = jnp.asarray(depth, jnp.float32)[off::s, off::s]
    v, u = jnp.meshgrid(off + s * jnp.arange(d.shape[0]), off + s * jnp.arange(d.shape[1]),
                        indexing="ij")
    valid = (d > 0) & (d <= cfg.max_depth)
    d = jnp.where(valid, d, 0.0)
    points = to_world(pixel_rays(u, v, K) * d[..., None], T_wc)
    floor = valid & (points[..., 2] < cfg.floor_tol)
    cam_h = jnp.maximum(jnp.asarray(T_wc, jnp.float32)[2, 3], 0.1)
    slope = cfg.jump_slope_rows * s / (cam_h * K[1, 1])

    r = cfg.window
    # Edge replication: the field of view's border never looks like unobserved space.
    padded = [jnp.pad(x, r, mode="edge") for x in (d, valid, floor)]
    extent = jnp.zeros_like(d)
    dx = jnp.zeros(d.shape, jnp.int32)
    dy = jnp.zeros(d.shape, jnp.int32)
    for oy in range(-r, r + 1):
        for ox in range(-r, r + 1):
            if oy == 0 and ox == 0:
                continue
            dq, vq, fq = (_shifted(xp, r, oy, ox) for xp in padded)
            beyond = ~vq & (d >= cfg.near_min)
            near = jnp.minimum(d, dq)
            jump = jnp.abs(dq - d)
            thr = cfg.jump_min + cfg.jump_rel * near + slope * near * near
            occluded = (vq & ~fq & (jump > thr) & (jump < cfg.jump_max)
                        & (near >= cfg.near_min))
            hit = floor & (beyond | occluded)
            e = jnp.where(beyond, cfg.beyond_extent, jnp.minimum(jump, cfg.beyond_extent))
            extent = jnp.maximum(extent, jnp.where(hit, e, 0.0))
            dx = dx + jnp.where(hit, ox, 0)
            dy = dy + jnp.where(hit, oy, 0)
    mask = extent > 0
    gain = jnp.where(mask, d * s / K[0, 0] * extent * cfg.unseen_height, 0.0)
    return PixelFrontiers(mask=mask, gain=gain, dir_img=jnp.stack([dx, dy], -1), depth=d,
                          points=points, u=u.astype(jnp.int32), v=v.astype(jnp.int32))


def cluster_features(pf: PixelFrontiers, image_hw, cfg: FrontierConfig):
    """Integer clustering features (N, 5) of the flattened work grid (see module docstring)."""
    H, W = image_hw
    dx = pf.dir_img[..., 0]
    dy = pf.dir_img[..., 1]
    none = (dx == 0) & (dy == 0)
    dy = jnp.where(none, -1, dy)
    norm = jnp.sqrt((dx * dx + dy * dy).astype(jnp.float32))
    q = float(FEATURE_SCALE)
    cols = [pf.u.astype(jnp.float32) * (cfg.w_pix * q / W),
            pf.v.astype(jnp.float32) * (cfg.w_pix * q / H),
            dx.astype(jnp.float32) / norm * (cfg.w_dir * q),
            dy.astype(jnp.float32) / norm * (cfg.w_dir * q),
            pf.depth * (cfg.w_depth * q / cfg.max_depth)]
    return jnp.round(jnp.stack(cols, -1)).astype(jnp.int32).reshape(-1, 5)


def _dist2(f, c):
    """Squared integer distances (N,) from features f (N, 5) to one centre c (5,)."""
    diff = f - c
    return jnp.sum(diff * diff, axis=-1)


def _seed(f, mask, cfg: FrontierConfig):
    """Farthest-point seeds with a stopping radius: centres (K, 5) int32, active (K,) bool."""
    k = cfg.max_clusters
    r2 = int(round((cfg.cluster_radius * FEATURE_SCALE) ** 2))
    first = jnp.argmax(mask)
    centres = jnp.zeros((k, 5), jnp.int32).at[0].set(f[first])
    active = jnp.zeros((k,), bool).at[0].set(jnp.any(mask))
    mind = jnp.where(mask, _dist2(f, f[first]), -1)

    def body(i, carry):
        centres, active, mind = carry
        j = jnp.argmax(mind)
        ok = mind[j] > r2
        centres = centres.at[i].set(jnp.where(ok, f[j], 0))
        mind = jnp.where(ok & mask, jnp.minimum(mind, _dist2(f, f[j])), mind)
        return centres, active.at[i].set(ok), mind

    centres, active, _ = jax.lax.fori_loop(1, k, body, (centres, active, mind))
    return centres, active


def _assign(f, centres, active):
    """Nearest active centre (N,) int32 of every feature row."""
    diff = f[:, None, :] - centres[None]
    d2 = jnp.where(active[None], jnp.sum(diff * diff, axis=-1), _FAR)
    return jnp.argmin(d2, axis=1)


def kmeans(f, mask, cfg: FrontierConfig):
    """Seeded fixed-iteration masked k-means in integers.

    Args:
      f: (N, 5) int32 features; mask: (N,) bool rows that take part.
    Returns:
      assign: (N,) int32 cluster of each row, K for rows outside the mask.
      active: (K,) bool clusters that were seeded.
    """
    k = cfg.max_clusters
    centres, active = _seed(f, mask, cfg)
    m = mask.astype(jnp.int32)

    def step(_, centres):
        a = _assign(f, centres, active)
        sums = jax.ops.segment_sum(f * m[:, None], a, k)
        n = jax.ops.segment_sum(m, a, k)
        return jnp.where(n[:, None] > 0, sums // jnp.maximum(n, 1)[:, None], centres)

    centres = jax.lax.fori_loop(0, cfg.kmeans_iters, step, centres)
    return jnp.where(mask, _assign(f, centres, active), k), active


def cluster_centres(u, v, assign, k: int):
    """Centre row of each of K clusters: the member nearest the mean (u, v), ties to the lowest
    row; and the member counts.

    Args:
      u, v: (M,) int32 pixel column / row of each row.  assign: (M,) int32 cluster, K = none.
    Returns:
      centre: (K,) int32 row (any row for an empty cluster).  n: (K,) int32 members.
    """
    seg = functools.partial(jax.ops.segment_sum, segment_ids=assign, num_segments=k)
    member = assign < k
    own = jnp.minimum(assign, k - 1)  # gather index of a row's cluster
    n = seg(member.astype(jnp.int32))
    nf = jnp.maximum(n, 1).astype(jnp.float32)
    mu = seg(u).astype(jnp.float32) / nf
    mv = seg(v).astype(jnp.float32) / nf
    du = u.astype(jnp.float32) - mu[own]
    dv = v.astype(jnp.float32) - mv[own]
    dist = jnp.where(member, du * du + dv * dv, jnp.inf)
    best = jax.ops.segment_min(dist, assign, num_segments=k)
    m = u.shape[0]
    centre = jax.ops.segment_min(jnp.where(member & (dist == best[own]), jnp.arange(m), m),
                                 assign, num_segments=k)
    return jnp.clip(centre, 0, m - 1), n


def _summarise(pf: PixelFrontiers, rows, assign, active, T_wc, cfg: FrontierConfig, g_min):
    """Per-cluster centre, position, heading, gain and validity (unsorted K slots).

    Args:
      rows: (M,) int32 work-grid rows (flat) of the compacted frontier pixels.
      assign: (M,) int32 cluster of each compacted pixel, K where the slot is unused (such rows
        are dropped by the segment scatters).
    """
    k = cfg.max_clusters
    seg = functools.partial(segment_sum, segment_ids=assign, num_segments=k)
    u = pf.u.reshape(-1)[rows]
    v = pf.v.reshape(-1)[rows]
    centre, n = cluster_centres(u, v, assign, k)

    points = pf.points.reshape(-1, 3)[rows]
    bearing = points[:, :2] - jnp.asarray(T_wc, jnp.float32)[:2, 3]
    bearing = bearing / jnp.maximum(jnp.linalg.norm(bearing, axis=-1, keepdims=True), 1e-6)
    summed = seg(bearing)  # (K, 2)
    gain = seg(pf.gain.reshape(-1)[rows])
    return Frontiers(
        pix=jnp.stack([u[centre], v[centre]], -1).astype(jnp.float32),
        pos=points[centre],
        heading=jnp.arctan2(summed[:, 1], summed[:, 0]),
        gain=gain,
        valid=active & (n >= cfg.min_pixels) & (gain >= g_min),
    )


def sort_slots(fr: Frontiers) -> Frontiers:
    """Valid slots first by gain descending (stable); invalid slots zeroed."""
    order = jnp.argsort(-jnp.where(fr.valid, fr.gain, -1.0), stable=True)
    fr = jax.tree.map(lambda x: x[order], fr)
    keep = fr.valid
    return jax.tree.map(
        lambda x: jnp.where(keep.reshape(keep.shape + (1,) * (x.ndim - 1)), x,
                            jnp.zeros_like(x)), fr)


@functools.partial(jax.jit, static_argnames="cfg")
def detect(rgb, depth, T_wc, K, cfg: FrontierConfig = FrontierConfig(), g_min=0.5) -> Frontiers:
    """Visual frontiers of one RGB-D keyframe.

    Args:
      rgb: (H, W, 3) uint8 colour; unused by this geometric detector, taken so that it has the
        learned detector's (``ofjax.learned_frontiers``) inputs.
      depth: (H, W) float z-depth, m (0 = no return).
      T_wc: (4, 4) camera-to-world transform.  K: (3, 3) intrinsics.
      cfg: static FrontierConfig.
      g_min: traced minimum cluster gain, m^3 (paper: 0.5; the manager may halve it).
    Returns:
      Frontiers with K = cfg.max_clusters slots.
    """
    del rgb
    pf = pixel_frontiers(depth, T_wc, K, cfg)
    mask = pf.mask.reshape(-1)
    # A fixed-size buffer of frontier pixels (first in raster order): clustering costs
    # O(max_pixels K), independent of the image size.
    rows = jnp.nonzero(mask, size=cfg.max_pixels, fill_value=0)[0]
    taken = jnp.arange(cfg.max_pixels) < jnp.sum(mask)
    f = cluster_features(pf, depth.shape, cfg)[rows]
    assign, active = kmeans(f, taken, cfg)
    return sort_slots(_summarise(pf, rows, assign, active, T_wc, cfg, g_min))
