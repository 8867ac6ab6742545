"""Ground-truth visual frontiers of one keyframe, from the simulator's exact geometry.

FrontierNet's training targets (``ofjax.frontiernet``: a distance field and 11 gain classes per
pixel). Nothing public defines its labels, so the definitions below are the spec; the NumPy
oracle ``sims.reference.frontier_labels`` writes them with loops.

Inputs: the keyframe's z-depth (H, W) (rendered from the house, ``sims.render``), the agent pose,
the camera, the house's navigable grid (``sims.navgrid``: cell [i, j] centred at origin +
((j + 0.5) res, (i + 0.5) res)) and the cells observed before this keyframe (a bool grid the
caller accumulates over the trajectory). Definitions, in order:

  1. Surface point P of pixel (u, v): the pixel centre's ray scaled by its depth, in the world
     (``sims.render.camera_pose``); no return (depth 0) reads as the camera's max_depth, as the
     network's preprocessing reads it. The pixel sees the floor iff depth > 0 and P_z <
     floor_clearance (0.02 m; the floor slab's top is z = 0).
  2. Seen cells of the keyframe: cell c is seen iff its centre on the floor (z = 0) lies in front
     of the camera at z-depth <= max_depth, projects into the image, and the pixel nearest to
     its projection (index floor(u + 0.5), floor(v + 0.5) with the ``ofjax.camera`` pixel
     convention: pixel i's centre projects to i) sees the floor. The depth thus decides
     visibility: a cell behind an obstacle projects to a pixel that sees the obstacle.
  3. Observed cells after the keyframe: O = (observed before) | seen. Free space is the
     navigable grid N; observed free space A = N & O, unobserved free space U = N & ~O.
  4. Frontier cells: cells of A with a 4-neighbour in U that is in the keyframe's view (its
     centre on the floor is in front of the camera and projects into the image, at any depth:
     hidden by an obstacle or beyond the range). Unseen space past the image's left, right or
     bottom edge is where the camera did not look (the bottom: the floor within ~1.4 m, below
     the field of view), not space hidden from it, so it makes no frontier of this image.
     Visible frontier cells F: frontier cells seen in this keyframe.
  5. Unseen regions: the 4-connected components of U (labelled by their lowest flat index
     i Wg + j). Gain of a frontier cell: the summed cell count of the distinct regions among its
     4-neighbours, as a volume count x res^2 x ceiling_height (m^3; the houses' free space is
     floor to ceiling, 2.5 m). Every frontier cell bordering one region carries that region's
     whole volume: the region is what the frontier opens onto.
  6. Per pixel: c* = the cell of F nearest to the cell containing P_xy (lattice distance; ties:
     the lowest flat index; P_xy outside the grid is clamped to its border cell). The distance
     d = |P - (centre of c*, z = 0)| in metres (3D, from the pixel's surface point to the
     frontier cell's centre on the floor), clipped to df_scale (10 m); d = df_scale when F is
     empty. The network's target is y = -log(d / df_scale + 1e-6) (FACTS 4), so y is in
     [~0, 13.8].
  7. Frontier pixels: d < frontier_dist (0.3 m). Gain class of a frontier pixel: the bin of its
     c*'s gain among FrontierNet's edges e_0 < ... < e_10 (units of gain_unit = 0.01 m^3):
     class k for e_{k-1} <= gain < e_k, class 10 from e_9 on (the last bin is open), class 0
     below e_0; every other pixel is class 0. A frontier always borders >= 1 unseen cell
     (0.025 m^3 = 2.5 units at 0.1 m and 2.5 m), so frontier pixels are classes 1 ... 10.
     Classes are decided on the integer cell count (the smallest count whose volume reaches
     each edge), so float rounding never moves a gain across an edge.

Everything is for ONE keyframe in jnp; vmap outside. Shapes: image (H, W), grid (Hg, Wg).
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sims.navgrid import cell_centers, min_plus_scan, shift
from sims.render import Camera, camera_pose, intrinsics, ray_directions

_NONE = 2**30  # squared lattice distance standing in for "no frontier in this row" (int32-safe)
_FOUR = ((-1, 0), (1, 0), (0, -1), (0, 1))  # 4-neighbour offsets (di, dj)


@dataclasses.dataclass(frozen=True)
class LabelConfig:
    """Static label settings (see the module docstring); the defaults are FrontierNet's.

    Attributes:
      floor_clearance: m; a surface point below this height is floor.
      ceiling_height: m; height of the free space over a cell (the houses' wall height).
      df_scale: m; distances clip here and y = -log(d / df_scale + 1e-6).
      frontier_dist: m; a pixel is frontier where d < frontier_dist.
      gain_edges: FrontierNet's gain bin edges, in units of gain_unit (one per class).
      gain_unit: m^3 per gain unit.
    """

    floor_clearance: float = 0.02
    ceiling_height: float = 2.5
    df_scale: float = 10.0
    frontier_dist: float = 0.3
    gain_edges: tuple[float, ...] = (1, 50, 150, 300, 450, 750, 1000, 1500, 2000, 2500, 3500)
    gain_unit: float = 0.01


@struct.dataclass
class FrameLabels:
    """Per-pixel labels of one keyframe (image (H, W)).

    Attributes:
      distance: (H, W) float32 d, m, in [0, df_scale].
      target: (H, W) float32 y = -log(d / df_scale + 1e-6), the distance head's target.
      frontier: (H, W) bool d < frontier_dist.
      gain: (H, W) float32 m^3 of the nearest visible frontier cell's regions; 0 off frontier.
      gain_class: (H, W) int32 in [0, C); 0 off frontier.
    """

    distance: jax.Array
    target: jax.Array
    frontier: jax.Array
    gain: jax.Array
    gain_class: jax.Array


def surface_points(depth, pose, cam: Camera):
    """(H, W, 3) float32 world surface point of every pixel (no return at max_depth), m.

    Args: depth (H, W) z-depth, m (0 = no return).  pose (3,) [x, y, yaw].
    """
    d = jnp.where(depth > 0, depth, cam.max_depth).astype(jnp.float32)
    T = camera_pose(jnp.asarray(pose, jnp.float32), cam)
    cam_pts = jnp.asarray(ray_directions(cam)) * d[..., None]
    return jnp.einsum("ij,hwj->hwi", T[:3, :3], cam_pts) + T[:3, 3]


def sees_floor(depth, points, cfg: LabelConfig):
    """(H, W) bool: the pixel's first hit is the floor (a return below floor_clearance)."""
    return (depth > 0) & (points[..., 2] < cfg.floor_clearance)


def _project_cells(pose, origin, shape: tuple[int, int], res: float, cam: Camera):
    """Cell centres on the floor in the image: (z-depth (Hg, Wg), nearest pixel row and column
    (Hg, Wg) int32, clamped into the image, and whether the centre is in front of the camera
    and projects into the image)."""
    K = intrinsics(cam)
    c = cell_centers(origin, shape, res)
    pose = jnp.asarray(pose, jnp.float32)
    dx, dy = c[..., 0] - pose[0], c[..., 1] - pose[1]
    cos, sin = jnp.cos(pose[2]), jnp.sin(pose[2])
    z = dx * cos + dy * sin  # along the optical axis (forward)
    x = dx * sin - dy * cos  # along the camera's right
    zs = jnp.where(z > 0, z, 1.0)
    u = jnp.floor(K[0, 0] * x / zs + K[0, 2])  # nearest pixel: floor(u + 0.5), u = ... - 0.5
    v = jnp.floor(K[1, 1] * cam.height_m / zs + K[1, 2])
    inside = (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    vi = jnp.clip(v, 0, cam.height - 1).astype(jnp.int32)
    return z, vi, jnp.clip(u, 0, cam.width - 1).astype(jnp.int32), inside


def view_cells(pose, origin, shape: tuple[int, int], res: float, cam: Camera):
    """(Hg, Wg) bool cells whose centre on the floor is in front of the camera and projects into
    the image, at any depth (definition 4's view)."""
    return _project_cells(pose, origin, shape, res, cam)[3]


def seen_cells(floor, pose, origin, shape: tuple[int, int], res: float, cam: Camera):
    """(Hg, Wg) bool cells whose floor the keyframe sees (definition 2).

    Args: floor (H, W) bool from ``sees_floor``.  pose (3,).  origin (2,) grid corner, m.
    """
    z, vi, ui, inside = _project_cells(pose, origin, shape, res, cam)
    return inside & (z <= cam.max_depth) & floor[vi, ui]


def _any_neighbour(a):
    """(Hg, Wg) bool: a 4-neighbour of the cell is in ``a``."""
    return functools.reduce(jnp.logical_or, [shift(a, di, dj, False) for di, dj in _FOUR])


def frontier_cells(nav, observed, view):
    """(Hg, Wg) bool observed navigable cells with a 4-neighbour in U = nav & ~observed that is
    in ``view`` (definition 4)."""
    return nav & observed & _any_neighbour(nav & ~observed & view)


def _row_components(lab, mask):
    """Propagates the minimum label along runs of mask cells in every row, both ways."""
    inf = jnp.float32(jnp.inf)
    linked = mask & jnp.pad(mask, ((0, 0), (1, 0)))[:, :-1]  # cell j-1 and j both in the mask
    c_w = jnp.where(linked, 0.0, inf)
    c_e = jnp.pad(c_w, ((0, 0), (0, 1)), constant_values=inf)[:, 1:]  # edge j <-> j + 1
    lab = min_plus_scan(lab, c_w)
    return min_plus_scan(lab[:, ::-1], c_e[:, ::-1])[:, ::-1]


def regions(unseen):
    """(Hg, Wg) int32 4-connected component of every unseen cell, as its lowest flat index
    i Wg + j; -1 off ``unseen``.

    Label propagation: each round takes the minimum along row runs, then along column runs
    (associative scans, ``navgrid.min_plus_scan`` with costs 0 inside a run); rounds repeat
    until one changes nothing. Labels are float32, exact below 2^24 cells.
    """
    h, w = unseen.shape
    lab = jnp.where(unseen, jnp.arange(h * w, dtype=jnp.float32).reshape(h, w), jnp.inf)

    def body(state):
        lab, _ = state
        new = _row_components(lab, unseen)
        new = _row_components(new.T, unseen.T).T
        return new, jnp.any(new < lab)

    lab, _ = jax.lax.while_loop(lambda s: s[1], body, (lab, jnp.bool_(True)))
    return jnp.where(unseen, lab, -1.0).astype(jnp.int32)


def gain_cells(nav, observed):
    """(Hg, Wg) int32 summed cell count of the distinct unseen regions among every observed
    navigable cell's 4-neighbours (definition 5; 0 where there are none)."""
    unseen = nav & ~observed
    lab = regions(unseen)
    h, w = nav.shape
    size = jax.ops.segment_sum(unseen.reshape(-1).astype(jnp.int32),
                               jnp.maximum(lab, 0).reshape(-1), num_segments=h * w)
    nbrs = [shift(lab, di, dj, -1) for di, dj in _FOUR]
    total = jnp.zeros((h, w), jnp.int32)
    for k, n in enumerate(nbrs):
        fresh = n >= 0
        for m in nbrs[:k]:
            fresh = fresh & (n != m)
        total = total + jnp.where(fresh, size[jnp.maximum(n, 0)], 0)
    return jnp.where(nav & observed, total, 0)


def nearest_cells(mask):
    """(Hg, Wg) int32 flat index of the mask cell nearest to every cell (squared lattice
    distance; ties: the lowest flat index); -1 everywhere when the mask is empty.

    Exact separable transform: per row the nearest mask column (ties to the left), then per
    column the row minimising g(i', j)^2 + (i - i')^2 (ties to the lowest row).
    """
    h, w = mask.shape
    j = jnp.arange(w, dtype=jnp.int32)[None, :]
    left = jax.lax.cummax(jnp.where(mask, j, -w), axis=1)
    right = jax.lax.cummin(jnp.where(mask, j, 2 * w), axis=1, reverse=True)
    take_left = j - left <= right - j
    col = jnp.where(take_left, left, right)
    g = jnp.where(take_left, j - left, right - j)
    g2 = jnp.where(g < w, g * g, _NONE)
    rows = jnp.arange(h, dtype=jnp.int32)

    def per_row(i):
        return jnp.argmin(g2 + ((i - rows) ** 2)[:, None], axis=0).astype(jnp.int32)

    best = jax.lax.map(per_row, rows)  # (Hg, Wg) row of the nearest mask cell
    flat = best * w + jnp.take_along_axis(col, best, axis=0)
    return jnp.where(jnp.any(mask), flat, -1)


def count_thresholds(res: float, cfg: LabelConfig) -> np.ndarray:
    """(C,) int64: the smallest unseen cell count whose volume reaches each gain edge."""
    cell_units = res * res * cfg.ceiling_height / cfg.gain_unit
    return np.array([math.ceil(e / cell_units - 1e-9) for e in cfg.gain_edges], np.int64)


def pixel_labels(points, nearest, gains, origin, res: float, cfg: LabelConfig) -> FrameLabels:
    """Definitions 6 and 7 from the surface points and the grid results.

    Args:
      points: (H, W, 3) world surface points, m.  nearest: (Hg, Wg) from ``nearest_cells`` of
        the visible frontier cells.  gains: (Hg, Wg) int32 from ``gain_cells``.
      origin: (2,) grid corner, m.  res: cell side, m.
    """
    h, w = nearest.shape
    ij = jnp.floor((points[..., :2] - jnp.asarray(origin, jnp.float32)) / res).astype(jnp.int32)
    ci = jnp.clip(ij[..., 1], 0, h - 1)
    cj = jnp.clip(ij[..., 0], 0, w - 1)
    c = nearest[ci, cj]
    fi, fj = jnp.maximum(c, 0) // w, jnp.maximum(c, 0) % w
    centre = jnp.stack([origin[0] + (fj + 0.5) * res, origin[1] + (fi + 0.5) * res], -1)
    d = jnp.sqrt(jnp.sum((points[..., :2] - centre) ** 2, -1) + points[..., 2] ** 2)
    d = jnp.where(c >= 0, jnp.minimum(d, cfg.df_scale), cfg.df_scale).astype(jnp.float32)
    frontier = d < cfg.frontier_dist
    count = jnp.where(frontier, gains[fi, fj], 0)
    cls = jnp.searchsorted(jnp.asarray(count_thresholds(res, cfg)), count, side="right")
    cls = jnp.where(frontier, jnp.minimum(cls, len(cfg.gain_edges) - 1), 0).astype(jnp.int32)
    volume = count.astype(jnp.float32) * (res * res * cfg.ceiling_height)
    return FrameLabels(distance=d, target=-jnp.log(d / cfg.df_scale + 1e-6), frontier=frontier,
                       gain=volume, gain_class=cls)


def frame_labels(depth, pose, nav, observed, origin, res: float, cam: Camera,
                 cfg: LabelConfig = LabelConfig()) -> tuple[FrameLabels, jax.Array]:
    """Labels of one keyframe and the observed grid after it.

    Args:
      depth: (H, W) float32 z-depth, m (0 = no return), rendered at ``pose`` with ``cam``.
      pose: (3,) [x, y, yaw] (m, m, rad).  nav: (Hg, Wg) bool navigable cells.
      observed: (Hg, Wg) bool cells observed before this keyframe.
      origin: (2,) grid corner (house.bounds[:2]), m.  res: cell side, m.
    Returns:
      (FrameLabels (H, W), observed after this keyframe (Hg, Wg) bool).
    """
    points = surface_points(depth, pose, cam)
    seen = seen_cells(sees_floor(depth, points, cfg), pose, origin, nav.shape, res, cam)
    observed = observed | seen
    view = view_cells(pose, origin, nav.shape, res, cam)
    visible = frontier_cells(nav, observed, view) & seen
    labels = pixel_labels(points, nearest_cells(visible), gain_cells(nav, observed), origin,
                          res, cfg)
    return labels, observed
