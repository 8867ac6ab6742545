"""Plain NumPy oracle of ``sims.frontier_labels``: the definitions of its docstring with loops.

Geometry is float64 here (float32 there), so each function that rounds a coordinate also
returns where that rounding is ambiguous (within ``TOL`` of a boundary); tests compare the
rest exactly.
"""
from __future__ import annotations

from collections import deque

import numpy as np

from sims.frontier_labels import LabelConfig
from sims.render import Camera, intrinsics

TOL = 1e-4  # pixels or cells from a rounding boundary that count as ambiguous
FOUR = ((-1, 0), (1, 0), (0, -1), (0, 1))


def surface_points(depth, pose, cam: Camera) -> np.ndarray:
    """(H, W, 3) world point of every pixel, no return read as max_depth."""
    K = intrinsics(cam).astype(np.float64)
    x, y, yaw = (float(p) for p in pose)
    fwd = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    eye = np.array([x, y, cam.height_m])
    out = np.zeros(depth.shape + (3,))
    for v in range(depth.shape[0]):
        for u in range(depth.shape[1]):
            d = depth[v, u] if depth[v, u] > 0 else cam.max_depth
            rx = (u + 0.5 - K[0, 2]) / K[0, 0]
            ry = (v + 0.5 - K[1, 2]) / K[1, 1]
            out[v, u] = eye + d * (rx * right + ry * down + fwd)
    return out


def seen_cells(floor, pose, origin, shape, res: float, cam: Camera):
    """(seen, view, ambiguous), each (Hg, Wg) bool, by projecting every cell centre."""
    K = intrinsics(cam).astype(np.float64)
    x, y, yaw = (float(p) for p in pose)
    seen, view, ambiguous = (np.zeros(shape, bool) for _ in range(3))
    for i in range(shape[0]):
        for j in range(shape[1]):
            dx = origin[0] + (j + 0.5) * res - x
            dy = origin[1] + (i + 0.5) * res - y
            z = dx * np.cos(yaw) + dy * np.sin(yaw)
            if z <= 0:
                continue
            u = K[0, 0] * (dx * np.sin(yaw) - dy * np.cos(yaw)) / z + K[0, 2] - 0.5
            v = K[1, 1] * cam.height_m / z + K[1, 2] - 0.5
            frac = min(abs(u + 0.5 - round(u + 0.5)), abs(v + 0.5 - round(v + 0.5)))
            ambiguous[i, j] = frac < TOL or abs(z - cam.max_depth) < TOL
            iu, iv = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
            if 0 <= iu < cam.width and 0 <= iv < cam.height:
                view[i, j] = True
                seen[i, j] = z <= cam.max_depth and bool(floor[iv, iu])
    return seen, view, ambiguous


def frontier_cells(nav, observed, view) -> np.ndarray:
    h, w = nav.shape
    out = np.zeros((h, w), bool)
    for i in range(h):
        for j in range(w):
            if not (nav[i, j] and observed[i, j]):
                continue
            for di, dj in FOUR:
                a, b = i + di, j + dj
                if (0 <= a < h and 0 <= b < w and nav[a, b] and not observed[a, b]
                        and view[a, b]):
                    out[i, j] = True
    return out


def regions(unseen) -> np.ndarray:
    """4-connected components by breadth-first search, labelled by their lowest flat index."""
    h, w = unseen.shape
    lab = np.full((h, w), -1, np.int64)
    for start in range(h * w):
        i0, j0 = divmod(start, w)
        if not unseen[i0, j0] or lab[i0, j0] >= 0:
            continue
        lab[i0, j0] = start  # raster order: the first cell met is the lowest index
        queue = deque([(i0, j0)])
        while queue:
            i, j = queue.popleft()
            for di, dj in FOUR:
                a, b = i + di, j + dj
                if 0 <= a < h and 0 <= b < w and unseen[a, b] and lab[a, b] < 0:
                    lab[a, b] = start
                    queue.append((a, b))
    return lab


def gain_cells(nav, observed) -> np.ndarray:
    unseen = nav & ~observed
    lab = regions(unseen)
    sizes = {k: int((lab == k).sum()) for k in np.unique(lab[lab >= 0])}
    h, w = nav.shape
    out = np.zeros((h, w), np.int64)
    for i, j in zip(*np.nonzero(nav & observed)):
        near = {lab[i + di, j + dj] for di, dj in FOUR
                if 0 <= i + di < h and 0 <= j + dj < w and lab[i + di, j + dj] >= 0}
        out[i, j] = sum(sizes[k] for k in near)
    return out


def nearest_cells(mask) -> np.ndarray:
    """Brute force: for every cell, the mask cell of least squared lattice distance, the first
    in flat order on ties; -1 when the mask is empty."""
    h, w = mask.shape
    cells = np.flatnonzero(mask)
    if len(cells) == 0:
        return np.full((h, w), -1, np.int64)
    ci, cj = cells // w, cells % w
    out = np.zeros((h, w), np.int64)
    for i in range(h):
        for j in range(w):
            out[i, j] = cells[np.argmin((ci - i) ** 2 + (cj - j) ** 2)]
    return out


def gain_class(volume: float, cfg: LabelConfig) -> int:
    """The bin of a volume (m^3) among the edges, the last bin open."""
    units = volume / cfg.gain_unit
    k = sum(units >= e * (1 - 1e-9) for e in cfg.gain_edges)
    return min(k, len(cfg.gain_edges) - 1)


def pixel_labels(points, nearest, gains, origin, res: float, cfg: LabelConfig) -> dict:
    """distance, frontier, gain (m^3), gain_class per pixel, and ambiguous: pixels whose cell
    is within TOL of a cell edge or whose distance is within TOL of frontier_dist."""
    h, w = nearest.shape
    H, W = points.shape[:2]
    out = {"distance": np.zeros((H, W)), "frontier": np.zeros((H, W), bool),
           "gain": np.zeros((H, W)), "gain_class": np.zeros((H, W), np.int64),
           "ambiguous": np.zeros((H, W), bool)}
    for v in range(H):
        for u in range(W):
            p = points[v, u]
            fx, fy = (p[0] - origin[0]) / res, (p[1] - origin[1]) / res
            i = min(max(int(np.floor(fy)), 0), h - 1)
            j = min(max(int(np.floor(fx)), 0), w - 1)
            c = nearest[i, j]
            if c < 0:
                d = cfg.df_scale
            else:
                centre = origin + (np.array([c % w, c // w]) + 0.5) * res
                d = min(np.sqrt(np.sum((p[:2] - centre) ** 2) + p[2] ** 2), cfg.df_scale)
            frontier = d < cfg.frontier_dist
            edge = min(abs(fx - round(fx)), abs(fy - round(fy))) < TOL
            out["ambiguous"][v, u] = edge or abs(d - cfg.frontier_dist) < TOL
            out["distance"][v, u] = d
            out["frontier"][v, u] = frontier
            if frontier:
                vol = gains[c // w, c % w] * res * res * cfg.ceiling_height
                out["gain"][v, u] = vol
                out["gain_class"][v, u] = gain_class(vol, cfg)
    return out
