"""Learned visual frontiers: FrontierNet's per-pixel prediction -> the same fixed K slots
(``ofjax.frontiers.Frontiers``) the geometric detector emits, so the two are interchangeable.

Definition (the NumPy oracle ``ofjax.reference.frontiernet`` implements the same with loops),
on the S x S crop the network saw, with its metric depth (no return read as max_depth):
  * Frontier pixels: decoded distance d < frontier_dist (``frontiernet.decode``), each with the
    volume of its gain class (0 for class 0).
  * Depth edge, as the original: Sobel gradient g (sobel_size, cv2's kernels and
    reflect-101 border) of the depth; unit direction t = g / |g|; offset (di, dj) =
    round(step t) rows / columns with step = clip(1 / depth, step_min, step_max) pixels; the
    near sample is the depth at p - (di, dj), the far sample at p + (di, dj) (clamped to the
    image). A pixel is kept if |g| >= grad_min, the near side is >= near_min and the jump
    |far - near| lies in (jump_min, jump_max); its depth is the mean of the two samples.
    grad_min is ours: where the gradient vanishes (a saddle at a box corner, a flat patch)
    its direction is float rounding, so the original samples such a pixel along an arbitrary
    line and its result can hinge on the last bit of the depth; here it is dropped.
  * Work grid: the kept pixels at (s i + s // 2, s j + s // 2), s = stride, and of those the
    first max_pixels in raster order (a fixed buffer).
  * Clustering: features [w_pix u / S, w_pix v / S, w_dir t_x, w_dir t_y, w_depth depth]
    (the original's weights 10, 10, 1, 1, 0.3 on its HDBSCAN features), quantised to
    integers and clustered by ``ofjax.frontiers.kmeans`` (farthest-point seeds with a stopping
    radius, fixed Lloyd steps, at most K clusters).
    This is NOT HDBSCAN: HDBSCAN finds any number of density-connected clusters of any shape
    and labels sparse pixels noise; here at most K compact clusters cover every kept pixel
    (no noise label), a long frontier can be cut into pieces of about cluster_radius, and
    small groups survive clustering and are dropped only by min_pixels afterwards. HDBSCAN's
    min_cluster_size 20 at full resolution is about 5 pixels on the stride-2 grid.
  * Per cluster: centre = member nearest the mean (u, v) (ties: lowest index); gain = the
    original's robust value: mean of the member gains below 10 members, else the median of the
    sorted gains between the 50th and 90th percentile (indices n // 2 to floor(0.9 n)); pos =
    the centre back-projected at its depth into the world; heading = yaw of the summed unit
    world-xy displacements from each member's near sample point to its far sample point
    (into the unseen side of the edge; the original rotates the image-plane direction into
    the world as a 3D vector, which has no yaw where the edge is horizontal in the image).
    Valid iff seeded, >= min_pixels members, and gain >= g_min. Sorted as the geometric slots.
  * pix is the centre in the input frame's pixels (``frontiernet.crop_to_frame``), pos and
    heading in the world frame, gain in m^3.
Left out from the original: its gradient-magnitude guard (> 1e5, unreachable for depths within
a 5 m range) and its second near test on a cluster's robust depth (the per-pixel test already
holds the near side >= near_min).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ofjax import frontiernet as fnet
from ofjax.camera import pixel_rays, to_world
from ofjax.frontiers import (FEATURE_SCALE, FrontierConfig, Frontiers, cluster_centres, kmeans,
                             sort_slots)
from ofjax.segments import segment_sum

G_MIN = 1.0  # m^3: the original's minimum cluster gain
_SMALL = 10  # clusters with fewer members take the mean gain, not the band median


@dataclasses.dataclass(frozen=True)
class LearnedFrontierConfig:
    """Static post-processing settings (see the module docstring).

    Attributes:
      sobel_size: Sobel aperture (the original's 9).
      grad_min: Sobel magnitude (depth units) below which a pixel has no edge direction and is
        dropped; 1.0 is a 0.1 mm step or a 3e-5 m/px slope for the 9-aperture kernels.
      step_min, step_max: pixels; the edge sampling offset is 1 / depth clipped to these.
      near_min: m; edges whose near side is closer are dropped.
      jump_min, jump_max: m; edges whose depth jump lies outside (jump_min, jump_max) are
        dropped.
      stride: work-grid stride over the crop.
      max_pixels: capacity of the buffer of kept pixels that is clustered.
      w_pix, w_dir, w_depth: clustering feature weights (position, direction, depth in m).
      max_clusters: K, frontier slots per frame.
      kmeans_iters: Lloyd iterations after seeding.
      cluster_radius: feature-space distance below which no further seed is placed (2.0 with
        w_pix 10 is a fifth of the crop, the geometric detector's default scale).
      min_pixels: clusters with fewer work-grid members are dropped.
      network_frames: most frames through FrontierNet at once, vmapped episodes included
        (``frontiernet.predict_bounded``): bounds its activations (500 frames at S = 320 in
        float32 asked an H100 for one 29 GiB buffer); what is computed does not change.
      network_dtype: FrontierNet's computation dtype, "float32" (the original's) or
        "bfloat16" (half the activation memory, the tensor cores' fast path, not the same
        outputs: ``frontiernet.predict_bounded``).
    """

    sobel_size: int = 9
    grad_min: float = 1.0
    step_min: float = 2.5
    step_max: float = 4.0
    near_min: float = 0.3
    jump_min: float = 0.05
    jump_max: float = 10.0
    stride: int = 2
    max_pixels: int = 1024
    w_pix: float = 10.0
    w_dir: float = 1.0
    w_depth: float = 0.3
    max_clusters: int = 11
    kmeans_iters: int = 8
    cluster_radius: float = 2.0
    min_pixels: int = 5
    network_frames: int = 128
    network_dtype: str = "float32"

    def __post_init__(self):
        if self.sobel_size < 3 or self.sobel_size % 2 == 0:
            raise ValueError(f"sobel_size must be odd and >= 3, got {self.sobel_size}")
        if self.network_frames < 1:
            raise ValueError(f"network_frames must be >= 1, got {self.network_frames}")
        if self.network_dtype not in fnet.DTYPES:
            raise ValueError(f"network_dtype must be one of {', '.join(fnet.DTYPES)}, got "
                             f"{self.network_dtype!r}")


@struct.dataclass
class EdgeSamples:
    """Per-pixel depth-edge evidence on the work grid (h, w) = the crop subsampled by stride.

    Attributes:
      keep: (h, w) bool frontier pixels that pass the edge tests.
      gain: (h, w) float32 decoded gain, m^3 (0 for class 0).
      direction: (h, w, 2) float32 unit image-plane depth gradient (x right, y down).
      depth: (h, w) float32 mean of the near and far samples, m.
      heading: (h, w, 2) float32 unit world-xy displacement near sample -> far sample.
      points: (h, w, 3) float32 world point of each pixel at ``depth``, m.
      u, v: (h, w) int32 crop pixel column / row.
    """

    keep: jax.Array
    gain: jax.Array
    direction: jax.Array
    depth: jax.Array
    heading: jax.Array
    points: jax.Array
    u: jax.Array
    v: jax.Array


def _binomial(order: int) -> np.ndarray:
    c = np.array([1.0])
    for _ in range(order):
        c = np.convolve(c, [1.0, 1.0])
    return c


def sobel_kernels(size: int) -> tuple[np.ndarray, np.ndarray]:
    """cv2's Sobel kernels of odd aperture ``size`` >= 3: (smoothing, derivative), (size,) each.

    Smoothing: binomial coefficients; derivative: the shorter binomial convolved with
    [-1, 0, 1] (both applied as correlations, so the derivative is positive uphill).
    """
    return _binomial(size - 1), np.convolve(_binomial(size - 3), [-1.0, 0.0, 1.0])


def sobel(image, size: int):
    """(gx, gy) (H, W) float32 of an (H, W) image: cv2.Sobel with ksize=size and its default
    reflect-101 border, written as shifted sums."""
    smooth, deriv = (k.astype(np.float32) for k in sobel_kernels(size))
    r = size // 2
    h, w = image.shape
    p = jnp.pad(jnp.asarray(image, jnp.float32), r, mode="reflect")

    def rows(x, k):  # correlate along axis 0
        return sum(k[t] * x[t:t + h] for t in range(size))

    def cols(x, k):  # correlate along axis 1
        return sum(k[t] * x[:, t:t + w] for t in range(size))

    return cols(rows(p, smooth), deriv), rows(cols(p, smooth), deriv)


def edge_samples(mask, gain, depth, T_wc, K, cfg: LearnedFrontierConfig) -> EdgeSamples:
    """Depth-edge tests and samples of one frame's frontier pixels (see the module docstring).

    Args:
      mask: (S, S) bool frontier pixels.  gain: (S, S) float32 m^3 (``frontiernet.decode``).
      depth: (S, S) float32 metric depth of the crop, m, > 0 (``frontiernet.crop_frames``).
      T_wc: (4, 4) camera-to-world.  K: (3, 3) intrinsics of the crop.
    Returns:
      EdgeSamples on the work grid.
    """
    d = jnp.asarray(depth, jnp.float32)
    h, w = d.shape
    gx, gy = sobel(d, cfg.sobel_size)
    norm = jnp.sqrt(gx * gx + gy * gy)
    edge = norm >= cfg.grad_min
    safe = jnp.where(edge, norm, 1.0)
    tx = jnp.where(edge, gx / safe, 1.0)  # (1, 0) off edges: any direction, such pixels drop
    ty = jnp.where(edge, gy / safe, 0.0)
    step = jnp.clip(1.0 / d, cfg.step_min, cfg.step_max)
    di = jnp.round(ty * step).astype(jnp.int32)
    dj = jnp.round(tx * step).astype(jnp.int32)
    v, u = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")

    def sample(sign):
        i = jnp.clip(v + sign * di, 0, h - 1)
        j = jnp.clip(u + sign * dj, 0, w - 1)
        z = d[i, j]
        return z, to_world(pixel_rays(j, i, K) * z[..., None], T_wc)

    near, near_pt = sample(-1)
    far, far_pt = sample(1)
    jump = jnp.abs(far - near)
    keep = (mask & edge & (near >= cfg.near_min) & (jump > cfg.jump_min)
            & (jump < cfg.jump_max))
    mean = 0.5 * (near + far)
    step_xy = far_pt[..., :2] - near_pt[..., :2]
    heading = step_xy / jnp.maximum(jnp.linalg.norm(step_xy, axis=-1, keepdims=True), 1e-6)
    points = to_world(pixel_rays(u, v, K) * mean[..., None], T_wc)
    o, s = cfg.stride // 2, cfg.stride
    grid = (slice(o, None, s), slice(o, None, s))
    return EdgeSamples(keep=keep[grid], gain=gain[grid],
                       direction=jnp.stack([tx, ty], -1)[grid], depth=mean[grid],
                       heading=heading[grid], points=points[grid],
                       u=u[grid].astype(jnp.int32), v=v[grid].astype(jnp.int32))


def cluster_features(es: EdgeSamples, size: int, cfg: LearnedFrontierConfig):
    """Integer clustering features (N, 5) of the flattened work grid of an S x S crop."""
    q = float(FEATURE_SCALE)
    cols = [es.u.astype(jnp.float32) * (cfg.w_pix * q / size),
            es.v.astype(jnp.float32) * (cfg.w_pix * q / size),
            es.direction[..., 0] * (cfg.w_dir * q),
            es.direction[..., 1] * (cfg.w_dir * q),
            es.depth * (cfg.w_depth * q)]
    return jnp.round(jnp.stack(cols, -1)).astype(jnp.int32).reshape(-1, 5)


def robust_gain(gain, assign, n, k: int):
    """(K,) the original's robust cluster gain: the mean below 10 members, else the median of
    the sorted member gains at indices n // 2 .. floor(0.9 n) - 1.

    Args:
      gain: (M,) float32 per row.  assign: (M,) int32 cluster (K = none).  n: (K,) members.
    """
    own = assign[None, :] == jnp.arange(k)[:, None]
    ordered = jnp.sort(jnp.where(own, gain[None, :], jnp.inf), axis=1)  # (K, M)
    lo, hi = n // 2, (9 * n) // 10
    a = lo + (hi - lo - 1) // 2  # the band's two middle indices (equal for an odd band)
    b = lo + (hi - lo) // 2
    m = gain.shape[0]
    pick = functools.partial(jnp.take_along_axis, ordered, axis=1)
    median = 0.5 * (pick(jnp.clip(a, 0, m - 1)[:, None])[:, 0]
                    + pick(jnp.clip(b, 0, m - 1)[:, None])[:, 0])
    mean = segment_sum(gain, assign, k) / jnp.maximum(n, 1)
    return jnp.where(n < _SMALL, mean, median)


def _kmeans_config(cfg: LearnedFrontierConfig) -> FrontierConfig:
    """The geometric detector's config carrying the three settings ``kmeans`` reads."""
    return FrontierConfig(max_clusters=cfg.max_clusters, kmeans_iters=cfg.kmeans_iters,
                          cluster_radius=cfg.cluster_radius)


def cluster(es: EdgeSamples, size: int, cfg: LearnedFrontierConfig, g_min) -> Frontiers:
    """Kept work-grid pixels of one S x S crop -> K sorted frontier slots (pix in the crop)."""
    k = cfg.max_clusters
    keep = es.keep.reshape(-1)
    rows = jnp.nonzero(keep, size=cfg.max_pixels, fill_value=0)[0]
    taken = jnp.arange(cfg.max_pixels) < jnp.sum(keep)
    assign, active = kmeans(cluster_features(es, size, cfg)[rows], taken, _kmeans_config(cfg))
    u = es.u.reshape(-1)[rows]
    v = es.v.reshape(-1)[rows]
    centre, n = cluster_centres(u, v, assign, k)
    gain = robust_gain(es.gain.reshape(-1)[rows], assign, n, k)
    summed = segment_sum(es.heading.reshape(-1, 2)[rows], assign, k)
    return sort_slots(Frontiers(
        pix=jnp.stack([u[centre], v[centre]], -1).astype(jnp.float32),
        pos=es.points.reshape(-1, 3)[rows][centre],
        heading=jnp.arctan2(summed[:, 1], summed[:, 0]),
        gain=gain,
        valid=active & (n >= cfg.min_pixels) & (gain >= g_min),
    ))


def from_prediction(mask, gain, depth, T_wc, K, cfg: LearnedFrontierConfig,
                    g_min=G_MIN) -> Frontiers:
    """One frame's decoded prediction -> Frontiers with pix in the S x S crop.

    Args: as ``edge_samples``; g_min: traced minimum cluster gain, m^3.
    """
    es = edge_samples(mask, gain, depth, T_wc, K, cfg)
    return cluster(es, depth.shape[0], cfg, g_min)


@functools.partial(jax.jit, static_argnames=("net_cfg", "cfg"))
def detect(variables, rgb, depth, T_wc, K, net_cfg: fnet.FrontierNetConfig,
           cfg: LearnedFrontierConfig = LearnedFrontierConfig(), g_min=G_MIN) -> Frontiers:
    """Learned visual frontiers of N RGB-D keyframes (network, decoding, post-processing).

    Args:
      variables: FrontierNet variables (``frontiernet_convert.load_params``).
      rgb: (N, H, W, 3) uint8.  depth: (N, H, W) z-depth, m (0 = no return).
      T_wc: (N, 4, 4) camera-to-world.  K: (3, 3) intrinsics shared by the frames, or (N, 3, 3).
      net_cfg, cfg: static configs.  g_min: traced minimum cluster gain, m^3, () or (N,).
    Returns:
      Frontiers with leading axis N: pix (N, K, 2) in the input frame's pixels, pos (N, K, 3),
      heading (N, K), gain (N, K) m^3, valid (N, K).
    """
    hw = depth.shape[1:3]
    rgb_crop, depth_crop = fnet.crop_frames(rgb, depth, net_cfg)
    df, logits = fnet.predict_bounded(variables, fnet.network_input(rgb_crop, depth_crop),
                                      net_cfg, cfg.network_frames, cfg.network_dtype)
    mask, gain = fnet.decode(df, logits, net_cfg)
    K_crop = fnet.crop_intrinsics(K, hw, net_cfg)

    def one(mask, gain, depth, T_wc, K, g_min):
        return from_prediction(mask, gain, depth, T_wc, K, cfg, g_min)

    per_frame = (0 if K_crop.ndim == 3 else None, 0 if jnp.ndim(g_min) == 1 else None)
    fr = jax.vmap(one, in_axes=(0, 0, 0, 0) + per_frame)(mask, gain, depth_crop, T_wc, K_crop,
                                                          g_min)
    pix = jnp.where(fr.valid[..., None], fnet.crop_to_frame(fr.pix, hw, net_cfg), 0.0)
    return fr.replace(pix=pix)
