"""Top-down pictures of episodes (walls, objects, goal region, path, frontiers, target), in OpenCV.

Everything here runs on the host on finished episodes: NumPy arrays in, a BGR image out.
"""
from __future__ import annotations

import cv2
import numpy as np

from sims.house import CATEGORIES, ROOM_TYPES

PX_PER_M = 40
MARGIN = 20  # px around the house
_WALL = (60, 60, 60)
_GOAL_REGION = (150, 230, 150)
_PATH = (40, 40, 220)
_START = (200, 120, 20)
_FRONTIER = (0, 150, 255)
_CLEARED = (150, 150, 150)
_TARGET = (200, 0, 200)


def _bgr(rgb) -> tuple[int, int, int]:
    r, g, b = (int(255 * float(c)) for c in rgb[:3])
    return (b, g, r)


class _Canvas:
    """World (x, y) metres -> image pixels, y up."""

    def __init__(self, bounds):
        self.x0, self.y0, x1, y1 = (float(v) for v in bounds)
        self.w = int((x1 - self.x0) * PX_PER_M) + 2 * MARGIN
        self.h = int((y1 - self.y0) * PX_PER_M) + 2 * MARGIN + 56  # + title band
        self.img = np.full((self.h, self.w, 3), 255, np.uint8)

    def px(self, xy) -> tuple[int, int]:
        x = MARGIN + (float(xy[0]) - self.x0) * PX_PER_M
        y = self.h - MARGIN - (float(xy[1]) - self.y0) * PX_PER_M
        return int(round(x)), int(round(y))

    def rect(self, lo, hi, colour, thickness=-1):
        cv2.rectangle(self.img, self.px(lo), self.px(hi), colour, thickness)


def draw_episode(house, poses, goal_mask, view_mask, grid_origin, grid_res,
                 frontiers=None, cleared=None, target=None, title: str = "") -> np.ndarray:
    """A top-down plot of one episode.

    Args:
      house: one House of NumPy arrays.
      poses: (T + 1, 3) agent poses from the start to the end, (x, y, yaw).
      goal_mask: (O,) bool the goal instances (those that satisfy the goal's relation).
      view_mask: (Hg, Wg) bool goal view-point cells (the success region).
      grid_origin: (2,) world (x, y) of the grid corner; grid_res: m per cell.
      frontiers: optional (F, 3) positions of frontiers left in the manager at the end.
      cleared: optional (C, 3) cleared positions.  target: optional (3,) confirmed target x*.
      title: up to two lines.
    Returns:
      (H, W, 3) uint8 BGR image.
    """
    c = _Canvas(house.bounds)
    for r in np.flatnonzero(house.room_valid):
        x0, y0, x1, y1 = house.room_rect[r]
        c.rect((x0, y0), (x1, y1), (235, 235, 235))
        cv2.putText(c.img, ROOM_TYPES[house.room_type[r]], c.px((x0 + 0.15, y1 - 0.35)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, (110, 110, 110), 1, cv2.LINE_AA)
    ii, jj = np.nonzero(view_mask)
    for i, j in zip(ii, jj):
        lo = (grid_origin[0] + j * grid_res, grid_origin[1] + i * grid_res)
        c.rect(lo, (lo[0] + grid_res, lo[1] + grid_res), _GOAL_REGION)
    lo, hi = house.box_pos - house.box_half, house.box_pos + house.box_half
    for g in np.flatnonzero(house.box_valid):
        if hi[g, 2] <= 0.02 or lo[g, 2] >= 2.0:  # floors, ceiling, lintels: not obstacles
            continue
        inst = house.box_inst[g]
        if inst == 0:
            c.rect(lo[g, :2], hi[g, :2], _WALL)
        else:
            c.rect(lo[g, :2], hi[g, :2], _bgr(house.box_rgba[g]))
    for o in np.flatnonzero(house.obj_valid):
        a = house.obj_aabb[o]
        is_goal = bool(goal_mask[o])
        c.rect(a[:2], a[3:5], (0, 160, 0) if is_goal else (90, 90, 90), 2 if is_goal else 1)
        if is_goal:
            cv2.putText(c.img, CATEGORIES[house.obj_category[o]], c.px((a[0], a[4] + 0.1)),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 120, 0), 1, cv2.LINE_AA)
    for p in [] if cleared is None else cleared:
        q = c.px(p)
        cv2.drawMarker(c.img, q, _CLEARED, cv2.MARKER_TILTED_CROSS, 8, 1)
    for p in [] if frontiers is None else frontiers:
        cv2.drawMarker(c.img, c.px(p), _FRONTIER, cv2.MARKER_TRIANGLE_UP, 10, 2)
    pts = np.array([c.px(p) for p in poses], np.int32)
    if len(pts) > 1:
        cv2.polylines(c.img, [pts], False, _PATH, 2, cv2.LINE_AA)
    cv2.circle(c.img, tuple(pts[0]), 6, _START, -1)
    end = poses[-1]
    tip = (end[0] + 0.35 * np.cos(end[2]), end[1] + 0.35 * np.sin(end[2]))
    cv2.arrowedLine(c.img, tuple(pts[-1]), c.px(tip), (0, 0, 0), 2, tipLength=0.4)
    if target is not None:
        cv2.drawMarker(c.img, c.px(target), _TARGET, cv2.MARKER_STAR, 16, 2)
    for k, line in enumerate(title.split("\n")[:2]):
        cv2.putText(c.img, line, (8, 16 + 17 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
    _legend(c)
    return c.img


def _legend(c: _Canvas):
    items = (("start", _START), ("path", _PATH), ("frontier", _FRONTIER),
             ("cleared", _CLEARED), ("target x*", _TARGET), ("goal region", _GOAL_REGION))
    x = 8
    for name, colour in items:
        cv2.rectangle(c.img, (x, 42), (x + 10, 52), colour, -1)
        cv2.putText(c.img, name, (x + 14, 51), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1,
                    cv2.LINE_AA)
        x += 14 + 8 * len(name) + 10


def draw_curves(rows: list[dict], keys, path: str, x_key: str = "env_steps",
                size=(360, 200)) -> None:
    """One panel per key of ``rows`` (a training log) against ``x_key``, side by side; PNG.

    Each panel shows the raw values (light) and a moving average over ~5% of the points."""
    w, h = size
    pad = 34
    img = np.full((h, w * len(keys), 3), 255, np.uint8)
    x = np.array([r[x_key] for r in rows], np.float64)
    for p, key in enumerate(keys):
        y = np.array([r.get(key, np.nan) for r in rows], np.float64)
        ok = np.isfinite(y)
        ox = p * w
        cv2.putText(img, key, (ox + pad, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
        cv2.rectangle(img, (ox + pad, 24), (ox + w - 8, h - pad), (180, 180, 180), 1)
        if ok.sum() < 1:
            continue
        lo, hi = float(y[ok].min()), float(y[ok].max())
        hi = hi if hi > lo else lo + 1.0
        x0, x1 = float(x.min()), float(max(x.max(), x.min() + 1))

        def px(xv, yv, ox=ox, lo=lo, hi=hi, x0=x0, x1=x1):
            u = ox + pad + (xv - x0) / (x1 - x0) * (w - 8 - pad)
            v = h - pad - (yv - lo) / (hi - lo) * (h - pad - 24)
            return np.stack([u, v], -1).round().astype(np.int32)

        k = max(1, int(0.05 * ok.sum()))
        smooth = np.convolve(y[ok], np.ones(k) / k, mode="valid")
        cv2.polylines(img, [px(x[ok], y[ok])], False, (230, 190, 150), 1, cv2.LINE_AA)
        cv2.polylines(img, [px(x[ok][k - 1:], smooth)], False, (160, 60, 0), 2, cv2.LINE_AA)
        for yv, label in ((lo, f"{lo:.3g}"), (hi, f"{hi:.3g}")):
            cv2.putText(img, label, (ox + 2, int(px(x0, yv)[1]) + 4), cv2.FONT_HERSHEY_SIMPLEX,
                        0.32, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, f"{x_key} {x1:.3g}", (ox + w - 130, h - 12), cv2.FONT_HERSHEY_SIMPLEX,
                    0.35, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.imwrite(path, img)
