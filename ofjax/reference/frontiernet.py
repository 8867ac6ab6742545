"""Plain NumPy / cv2 oracle of FrontierNet's decoding and of ``ofjax.learned_frontiers``.

The definitions are the module docstrings of ``ofjax.frontiernet`` and
``ofjax.learned_frontiers``; this writes them with loops, the gradient with cv2.Sobel and the
clustering with the oracle ``ofjax.reference.frontiers.kmeans``. Per-pixel arithmetic is
float32 where the jitted version's is, so masks and integer features agree exactly where the
gradients do (they do exactly for depths on a binary grid, e.g. multiples of 1/8 m); gains,
positions and headings agree to float rounding.
"""
from __future__ import annotations

import cv2
import numpy as np

from ofjax.frontiernet import FrontierNetConfig
from ofjax.frontiers import FEATURE_SCALE, FrontierConfig
from ofjax.learned_frontiers import LearnedFrontierConfig
from ofjax.reference.frontiers import kmeans, pack_slots

f32 = np.float32


def decode(df, logits, cfg: FrontierNetConfig):
    """(mask (...) bool, gain (...) float32 m^3) as the original's prediction2frontiermap."""
    mask = cfg.df_scale * np.exp(-np.asarray(df, np.float64)) < cfg.frontier_dist
    edges = np.log1p(np.asarray(cfg.gain_edges, np.float64))
    label = np.argmax(logits, axis=-1)
    gain = np.zeros(label.shape, np.float64)
    for k in range(1, len(edges)):
        gain[label == k] = (edges[k - 1] + edges[k]) / 2.0
    gain = np.expm1(gain) * cfg.gain_unit
    return mask, np.where(mask, gain, 0.0).astype(f32)


def edge_samples(mask, gain, depth, T_wc, K, cfg: LearnedFrontierConfig) -> dict:
    """Per-pixel edge tests on the work grid: dict of keep, gain, direction, depth, heading,
    points, u, v with the shapes of ``learned_frontiers.EdgeSamples``."""
    d = np.asarray(depth, f32)
    h, w = d.shape
    K = np.asarray(K, f32)
    T = np.asarray(T_wc, f32)
    gx = cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=cfg.sobel_size)
    gy = cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=cfg.sobel_size)

    def world(i, j, z):
        ray = np.array([(f32(j) + f32(0.5) - K[0, 2]) / K[0, 0],
                        (f32(i) + f32(0.5) - K[1, 2]) / K[1, 1], f32(1.0)], f32)
        return T[:3, :3] @ (ray * z) + T[:3, 3]

    s, o = cfg.stride, cfg.stride // 2
    rows, cols = range(o, h, s), range(o, w, s)
    out = dict(keep=np.zeros((len(rows), len(cols)), bool),
               gain=np.zeros((len(rows), len(cols)), f32),
               direction=np.zeros((len(rows), len(cols), 2), f32),
               depth=np.zeros((len(rows), len(cols)), f32),
               heading=np.zeros((len(rows), len(cols), 2), f32),
               points=np.zeros((len(rows), len(cols), 3), f32),
               u=np.tile(np.array(cols), (len(rows), 1)),
               v=np.tile(np.array(rows)[:, None], (1, len(cols))))
    for a, i in enumerate(rows):
        for b, j in enumerate(cols):
            norm = np.sqrt(gx[i, j] * gx[i, j] + gy[i, j] * gy[i, j])
            edge = norm >= f32(cfg.grad_min)
            t = (gx[i, j] / norm, gy[i, j] / norm) if edge else (f32(1.0), f32(0.0))
            step = np.clip(f32(1.0) / d[i, j], f32(cfg.step_min), f32(cfg.step_max))
            di, dj = int(np.round(t[1] * step)), int(np.round(t[0] * step))
            ni, nj = min(max(i - di, 0), h - 1), min(max(j - dj, 0), w - 1)
            fi, fj = min(max(i + di, 0), h - 1), min(max(j + dj, 0), w - 1)
            near, far = d[ni, nj], d[fi, fj]
            jump = abs(far - near)
            mean = f32(0.5) * (near + far)
            step_xy = (world(fi, fj, far) - world(ni, nj, near))[:2]
            out["keep"][a, b] = (mask[i, j] and edge and near >= f32(cfg.near_min)
                                 and f32(cfg.jump_min) < jump < f32(cfg.jump_max))
            out["gain"][a, b] = gain[i, j]
            out["direction"][a, b] = t
            out["depth"][a, b] = mean
            out["heading"][a, b] = step_xy / max(np.linalg.norm(step_xy), 1e-6)
            out["points"][a, b] = world(i, j, mean)
    return out


def cluster_features(es: dict, size: int, cfg: LearnedFrontierConfig) -> np.ndarray:
    """Integer features (N, 5) of the flattened work grid."""
    q = float(FEATURE_SCALE)
    cols = [es["u"].ravel().astype(f32) * f32(cfg.w_pix * q / size),
            es["v"].ravel().astype(f32) * f32(cfg.w_pix * q / size),
            es["direction"][..., 0].ravel() * f32(cfg.w_dir * q),
            es["direction"][..., 1].ravel() * f32(cfg.w_dir * q),
            es["depth"].ravel() * f32(cfg.w_depth * q)]
    return np.round(np.stack(cols, -1)).astype(np.int64)


def robust_gain(gains) -> float:
    """The original's robust gain of one cluster's member gains."""
    g = np.sort(np.asarray(gains, f32))
    if len(g) < 10:
        return float(g.mean())
    return float(np.median(g[len(g) // 2:int(0.9 * len(g))]))


def cluster(es: dict, size: int, cfg: LearnedFrontierConfig, g_min) -> dict:
    """Oracle of ``learned_frontiers.cluster``: dict of pix (K, 2) (crop pixels), pos (K, 3),
    heading (K,), gain (K,), valid (K,), sorted and zero-padded like the jitted version."""
    keep = es["keep"].ravel()
    keep = keep & (np.cumsum(keep) <= cfg.max_pixels)  # the first max_pixels in raster order
    k = cfg.max_clusters
    kcfg = FrontierConfig(max_clusters=k, kmeans_iters=cfg.kmeans_iters,
                          cluster_radius=cfg.cluster_radius)
    assign, active = kmeans(cluster_features(es, size, cfg), keep, kcfg)
    u, v = es["u"].ravel(), es["v"].ravel()
    slots = []
    for c in range(k):
        members = np.flatnonzero(assign == c)
        if not active[c] or len(members) == 0:
            continue
        n = f32(len(members))
        du = u[members].astype(f32) - f32(u[members].sum()) / n
        dv = v[members].astype(f32) - f32(v[members].sum()) / n
        centre = members[int(np.argmin(du * du + dv * dv))]
        gain = robust_gain(es["gain"].ravel()[members])
        if len(members) < cfg.min_pixels or gain < g_min:
            continue
        summed = es["heading"].reshape(-1, 2)[members].sum(0)
        slots.append(dict(pix=[u[centre], v[centre]], pos=es["points"].reshape(-1, 3)[centre],
                          heading=np.arctan2(summed[1], summed[0]), gain=gain))
    return pack_slots(slots, k)
