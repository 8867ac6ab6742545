"""Obstacle occupancy of a triangle mesh and its decomposition into axis-aligned boxes.

MJX collides mesh geoms as convex hulls, so a room mesh cannot be one collision geom. Instead the
triangles that reach into the agent's height band (z in [z_lo, z_hi], above the floor and below
the camera) are rasterised onto a 2D grid of ``cell`` metres, and the occupied cells are merged
greedily into rectangles; each rectangle becomes one box geom spanning the band.

Rasterisation (NumPy, host side, once per scene). Coordinates are taken in cell units and snapped
to the grid lines within ``_SNAP`` (float32 vertices of a wall on a grid line land exactly on it).
A triangle is clipped to the band (Sutherland-Hodgman) and projected onto the floor plane:
  * a projection with area (a floor-parallel or sloped face) marks the cells whose open square
    overlaps it: an aligned table top marks exactly the cells under it, with no bleed into the
    neighbours it only touches;
  * a projection without area (a vertical face: a segment) is first moved 1e-3 cells against its
    normal, into the solid it bounds, and shortened by 1e-3 cells at both ends, then marks the
    cells whose closed square it touches: a wall face on a grid line marks the cells of the
    wall, not those of the room in front.
Both are separating-axis tests against every candidate cell (the square's axes and the
projection's edge normals). Every point of the clipped surface lies in a marked cell's closed
square (up to the 1e-3-cell nudges), so the boxes cover all obstacles; cells are over-covered by
at most one cell where a face crosses them. Closed objects are hollow in the grid (only their
faces are rasterised): their inside is unreachable, so collisions and geodesics are unaffected.
"""
from __future__ import annotations

import numpy as np

_SNAP = 1e-4  # cells: coordinates this close to a grid line are put on it
_NUDGE = 1e-3  # cells: vertical faces move this far into the solid they bound
_SEP = 1e-9  # cells: separating-axis slack


def clip_to_band(tri: np.ndarray, z_lo: float, z_hi: float) -> np.ndarray:
    """The part of one triangle (3, 3) with z in [z_lo, z_hi]: a convex polygon (k, 3), k <= 5
    (k = 0 when the triangle misses the band)."""
    poly = np.asarray(tri, np.float64)
    for sign, bound in ((1.0, z_lo), (-1.0, z_hi)):  # keep sign * (z - bound) >= 0
        if len(poly) == 0:
            break
        d = sign * (poly[:, 2] - bound)
        out = []
        for k in range(len(poly)):
            p, q, dp, dq = poly[k], poly[(k + 1) % len(poly)], d[k], d[(k + 1) % len(poly)]
            if dp >= 0.0:
                out.append(p)
            if (dp >= 0.0) != (dq >= 0.0):
                out.append(p + (q - p) * (dp / (dp - dq)))
        poly = np.array(out).reshape(-1, 3)
    return poly


def _axes(poly2: np.ndarray) -> np.ndarray:
    """(A, 2) unit separating axes: x, y and the normals of the polygon's non-zero edges."""
    edges = np.roll(poly2, -1, axis=0) - poly2
    length = np.linalg.norm(edges, axis=1)
    normals = np.stack([-edges[:, 1], edges[:, 0]], 1)[length > 1e-9] / length[length > 1e-9, None]
    return np.concatenate([np.eye(2), normals])


def _area(poly2: np.ndarray) -> float:
    x, y = poly2[:, 0], poly2[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _mark(grid: np.ndarray, poly2: np.ndarray, closed: bool):
    """Sets the cells of ``grid`` (Hc, Wc) whose square overlaps the convex polygon (k, 2) in cell
    units (open squares when ``closed`` is False, closed ones when it is True)."""
    hc, wc = grid.shape
    j0, i0 = np.maximum(np.floor(poly2.min(0)).astype(int) - 1, 0)
    j1, i1 = np.minimum(np.floor(poly2.max(0)).astype(int) + 1, [wc - 1, hc - 1])
    if j0 > j1 or i0 > i1:
        return
    jj, ii = np.meshgrid(np.arange(j0, j1 + 1), np.arange(i0, i1 + 1))
    corners = np.stack([np.stack([jj + dx, ii + dy], -1) for dx in (0, 1) for dy in (0, 1)], -2)
    axes = _axes(poly2)  # (A, 2)
    sq = corners @ axes.T  # (h, w, 4, A)
    pp = poly2 @ axes.T  # (k, A)
    lo_s, hi_s, lo_p, hi_p = sq.min(-2), sq.max(-2), pp.min(0), pp.max(0)
    if closed:
        apart = (hi_p < lo_s - _SEP) | (hi_s < lo_p - _SEP)
    else:
        apart = (hi_p <= lo_s + _SEP) | (hi_s <= lo_p + _SEP)
    grid[ii, jj] |= ~np.any(apart, axis=-1)


def _shrink(poly2: np.ndarray) -> np.ndarray:
    """Vertices (k, 2) moved _NUDGE towards their centroid: a segment ending on a grid line does
    not touch the cell beyond it (the face that meets it there covers that corner)."""
    off = poly2 - poly2.mean(0)
    r = np.linalg.norm(off, axis=1, keepdims=True)
    return poly2 - np.where(r > _NUDGE, _NUDGE * off / np.maximum(r, 1e-12), off)


def rasterize(tris: np.ndarray, origin, cell: float, shape, z_lo: float, z_hi: float
              ) -> np.ndarray:
    """Occupancy of the triangles' parts inside the height band (see the module docstring).

    Args:
      tris: (T, 3, 3) triangle vertices, world frame (z up), m.
      origin: (2,) world (x, y) of the grid corner, m.  cell: cell side, m.
      shape: (Hc, Wc) cells; cell [i, j] spans x in origin_x + [j, j + 1] cell, y likewise with i.
      z_lo, z_hi: the band, m.
    Returns:
      (Hc, Wc) bool occupied cells.
    """
    grid = np.zeros(shape, bool)
    origin = np.asarray(origin, np.float64)
    for tri in np.asarray(tris, np.float64):
        poly = clip_to_band(tri, z_lo, z_hi)
        if len(poly) == 0:
            continue
        p2 = (poly[:, :2] - origin) / cell
        snapped = np.round(p2)
        p2 = np.where(np.abs(p2 - snapped) < _SNAP, snapped, p2)
        if _area(p2) > 1e-9:
            _mark(grid, p2, closed=False)
            continue
        n = np.cross(tri[1] - tri[0], tri[2] - tri[0])[:2]
        norm = np.linalg.norm(n)
        _mark(grid, _shrink(p2) - (_NUDGE * n / norm if norm > 0 else 0.0), closed=True)
    return grid


def merge_rectangles(grid: np.ndarray) -> np.ndarray:
    """Greedy decomposition of occupied cells into disjoint rectangles that exactly cover them.

    Row-major scan: at each uncovered occupied cell, the rectangle grows right as far as the row
    stays occupied and uncovered, then down while the whole span of the next row does.

    Args:
      grid: (Hc, Wc) bool.
    Returns:
      (N, 4) int64 [i0, j0, i1, j1] half-open cell ranges (rows i0:i1, columns j0:j1).
    """
    free = np.asarray(grid, bool).copy()
    hc, wc = free.shape
    rects = []
    for i in range(hc):
        for j in np.flatnonzero(free[i]):
            if not free[i, j]:
                continue
            j1 = j + 1
            while j1 < wc and free[i, j1]:
                j1 += 1
            i1 = i + 1
            while i1 < hc and free[i1, j:j1].all():
                i1 += 1
            free[i:i1, j:j1] = False
            rects.append((i, j, i1, j1))
    return np.array(rects, np.int64).reshape(-1, 4)


def rectangles_to_boxes(rects: np.ndarray, origin, cell: float, z_lo: float, z_hi: float):
    """Centres (N, 3) and half extents (N, 3), m, of boxes over cell rectangles (N, 4) spanning
    the band."""
    rects = np.asarray(rects, np.float64)
    lo = np.asarray(origin, np.float64) + rects[:, [1, 0]] * cell
    hi = np.asarray(origin, np.float64) + rects[:, [3, 2]] * cell
    z = np.full((len(rects), 1), 0.5 * (z_lo + z_hi))
    hz = np.full((len(rects), 1), 0.5 * (z_hi - z_lo))
    return (np.concatenate([0.5 * (lo + hi), z], 1).astype(np.float32),
            np.concatenate([0.5 * (hi - lo), hz], 1).astype(np.float32))
