"""Plain NumPy oracle of ``ofjax.frontiers`` (same definition, written with loops).

See the module docstring of ``ofjax.frontiers`` for the definition. Arithmetic is float32 where
the jitted version is float32, and the clustering is integer, so masks, features and cluster
memberships agree exactly; summed gains and headings agree to float rounding.
"""
from __future__ import annotations

import numpy as np

from ofjax.frontiers import FEATURE_SCALE, FrontierConfig, stride_for


def pixel_frontiers(depth, T_wc, K, cfg: FrontierConfig) -> dict:
    """Per-pixel frontier evidence on the work grid.

    Args:
      depth: (H, W) z-depth, m.  T_wc: (4, 4).  K: (3, 3).
    Returns:
      dict with mask (h, w) bool, gain (h, w) f32 m^3, dir_img (h, w, 2) int, depth (h, w) f32,
      points (h, w, 3) f32 world, u, v (h, w) int full-resolution pixel indices.
    """
    f32 = np.float32
    s = stride_for(depth.shape[1], cfg)
    off = s // 2
    d = np.asarray(depth, f32)[off::s, off::s].copy()
    h, w = d.shape
    K = np.asarray(K, f32)
    T = np.asarray(T_wc, f32)
    valid = (d > 0) & (d <= f32(cfg.max_depth))
    d[~valid] = 0.0
    u = np.tile(off + s * np.arange(w), (h, 1))
    v = np.tile((off + s * np.arange(h))[:, None], (1, w))
    rays = np.stack([(u.astype(f32) + f32(0.5) - K[0, 2]) / K[0, 0],
                     (v.astype(f32) + f32(0.5) - K[1, 2]) / K[1, 1], np.ones((h, w), f32)], -1)
    points = (rays * d[..., None]) @ T[:3, :3].T + T[:3, 3]
    floor = valid & (points[..., 2] < f32(cfg.floor_tol))
    cam_h = max(T[2, 3], f32(0.1))
    slope = f32(cfg.jump_slope_rows) * f32(s) / (cam_h * K[1, 1])

    r = cfg.window
    mask = np.zeros((h, w), bool)
    gain = np.zeros((h, w), f32)
    dir_img = np.zeros((h, w, 2), np.int64)
    for i in range(h):
        for j in range(w):
            if not floor[i, j]:
                continue
            extent = f32(0.0)
            for oy in range(-r, r + 1):
                for ox in range(-r, r + 1):
                    if oy == 0 and ox == 0:
                        continue
                    # Edge replication: neighbours outside the image read the border pixel.
                    qi = min(max(i + oy, 0), h - 1)
                    qj = min(max(j + ox, 0), w - 1)
                    e = _unseen_extent(d[i, j], d[qi, qj], valid[qi, qj], floor[qi, qj],
                                       slope, cfg)
                    if e > 0:
                        extent = max(extent, e)
                        dir_img[i, j] += (ox, oy)
            if extent > 0:
                mask[i, j] = True
                gain[i, j] = d[i, j] * f32(s) / K[0, 0] * extent * f32(cfg.unseen_height)
    return dict(mask=mask, gain=gain, dir_img=dir_img, depth=d, points=points, u=u, v=v)


def _unseen_extent(dp, dq, valid_q, floor_q, slope, cfg: FrontierConfig):
    """Unseen depth (m) that neighbour q reveals behind floor pixel p; 0 if none."""
    f32 = np.float32
    if not valid_q:
        return f32(cfg.beyond_extent) if dp >= f32(cfg.near_min) else f32(0.0)
    if floor_q:
        return f32(0.0)
    near = min(dp, dq)
    jump = abs(dq - dp)
    thr = f32(cfg.jump_min) + f32(cfg.jump_rel) * near + slope * near * near
    if thr < jump < f32(cfg.jump_max) and near >= f32(cfg.near_min):
        return min(jump, f32(cfg.beyond_extent))
    return f32(0.0)


def cluster_features(pf: dict, image_hw, cfg: FrontierConfig) -> np.ndarray:
    """Integer features (N, 5) of the flattened work grid."""
    f32 = np.float32
    H, W = image_hw
    q = float(FEATURE_SCALE)
    dx = pf["dir_img"][..., 0].ravel()
    # Opposite unobserved neighbours cancel: point "up", away from the camera.
    dy = np.where((dx == 0) & (pf["dir_img"][..., 1].ravel() == 0), -1,
                  pf["dir_img"][..., 1].ravel())
    norm = np.sqrt((dx * dx + dy * dy).astype(f32))
    cols = [pf["u"].ravel().astype(f32) * f32(cfg.w_pix * q / W),
            pf["v"].ravel().astype(f32) * f32(cfg.w_pix * q / H),
            dx.astype(f32) / norm * f32(cfg.w_dir * q),
            dy.astype(f32) / norm * f32(cfg.w_dir * q),
            pf["depth"].ravel() * f32(cfg.w_depth * q / cfg.max_depth)]
    return np.round(np.stack(cols, -1)).astype(np.int64)


def kmeans(f: np.ndarray, mask: np.ndarray, cfg: FrontierConfig):
    """Farthest-point seeds with a stopping radius, then integer Lloyd steps.

    Returns:
      assign (N,) int (K outside the mask), active (K,) bool.
    """
    k = cfg.max_clusters
    r2 = int(round((cfg.cluster_radius * FEATURE_SCALE) ** 2))
    idx = np.flatnonzero(mask)
    centres = np.zeros((k, 5), np.int64)
    active = np.zeros(k, bool)
    assign = np.full(len(f), k)
    if len(idx) == 0:
        return assign, active
    pts = f[idx]
    centres[0] = pts[0]
    active[0] = True
    mind = ((pts - pts[0]) ** 2).sum(1)
    for i in range(1, k):
        j = int(np.argmax(mind))
        if mind[j] <= r2:
            break
        centres[i] = pts[j]
        active[i] = True
        mind = np.minimum(mind, ((pts - pts[j]) ** 2).sum(1))
    n_active = int(active.sum())
    for _ in range(cfg.kmeans_iters):
        a = _nearest(pts, centres[:n_active])
        for c in range(n_active):
            members = pts[a == c]
            if len(members):
                centres[c] = members.sum(0) // len(members)
    assign[idx] = _nearest(pts, centres[:n_active])
    return assign, active


def _nearest(pts, centres):
    """Index of the nearest centre of every row, ties to the lowest index."""
    d2 = ((pts[:, None, :] - centres[None]) ** 2).sum(-1)
    return np.argmin(d2, axis=1)


def detect(depth, T_wc, K, cfg: FrontierConfig = FrontierConfig(), g_min=0.5) -> dict:
    """Oracle of ``ofjax.frontiers.detect``.

    Returns:
      dict of NumPy arrays pix (K, 2), pos (K, 3), heading (K,), gain (K,), valid (K,), sorted
      like the jitted version, plus the per-pixel dict under "pixels".
    """
    pf = pixel_frontiers(depth, T_wc, K, cfg)
    f = cluster_features(pf, depth.shape, cfg)
    mask = pf["mask"].ravel()
    mask = mask & (np.cumsum(mask) <= cfg.max_pixels)  # the first max_pixels in raster order
    assign, active = kmeans(f, mask, cfg)
    k = cfg.max_clusters
    u, v = pf["u"].ravel(), pf["v"].ravel()
    points = pf["points"].reshape(-1, 3)
    g_pix = pf["gain"].ravel()
    cam_xy = np.asarray(T_wc, np.float32)[:2, 3]
    slots = []
    for c in range(k):
        members = np.flatnonzero(assign == c)
        if not active[c] or len(members) == 0:
            continue
        n = np.float32(len(members))
        mu = np.float32(u[members].sum()) / n
        mv = np.float32(v[members].sum()) / n
        du = u[members].astype(np.float32) - mu
        dv = v[members].astype(np.float32) - mv
        centre = members[int(np.argmin(du * du + dv * dv))]
        bearing = points[members, :2] - cam_xy
        bearing /= np.maximum(np.linalg.norm(bearing, axis=1, keepdims=True), 1e-6)
        gain = float(g_pix[members].astype(np.float64).sum())
        if len(members) < cfg.min_pixels or gain < g_min:
            continue
        slots.append(dict(pix=[u[centre], v[centre]], pos=points[centre],
                          heading=np.arctan2(bearing[:, 1].sum(), bearing[:, 0].sum()),
                          gain=gain))
    out = pack_slots(slots, k)
    out["pixels"] = pf
    return out


def pack_slots(slots: list[dict], k: int) -> dict:
    """Valid clusters [{pix, pos, heading, gain}] -> the K zero-padded slot arrays, sorted by
    gain descending (Python's sort is stable, like the jitted argsort)."""
    slots = sorted(slots, key=lambda s: -s["gain"])
    out = dict(pix=np.zeros((k, 2)), pos=np.zeros((k, 3)), heading=np.zeros(k),
               gain=np.zeros(k), valid=np.zeros(k, bool))
    for i, s in enumerate(slots):
        for key in ("pix", "pos", "heading", "gain"):
            out[key][i] = s[key]
        out["valid"][i] = True
    return out
