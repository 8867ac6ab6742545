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


# --- Charts for reports: lines with CI whiskers, grouped bars, stacked horizontal bars ---------

CHART_SIZE = (520, 340)  # px (width, height) of one chart panel, legend not included
LEGEND_ROW = 20  # px per legend line under a chart
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_INK = (0, 0, 0)
_GRID = (225, 225, 225)
# Colour-blind-friendly (Okabe-Ito), BGR
PALETTE = ((178, 114, 0), (0, 159, 230), (115, 158, 0), (167, 121, 204), (0, 94, 213),
           (233, 180, 86), (66, 228, 240), (80, 80, 80))
# The chart's frame inside a panel: px from the left, top, right, bottom edges
_PAD = (64, 40, 16, 56)


def _put(img, text: str, org, scale: float = 0.4, colour=_INK, anchor: str = "left"):
    """Text with its baseline at ``org``; anchor "centre" or "right" aligns it there."""
    (tw, _), _ = cv2.getTextSize(text, _FONT, scale, 1)
    x = org[0] - (tw // 2 if anchor == "centre" else tw if anchor == "right" else 0)
    cv2.putText(img, text, (int(x), int(org[1])), _FONT, scale, colour, 1, cv2.LINE_AA)


def _fit(text: str, width: int, scale: float = 0.4) -> str:
    """``text`` cut (with "..") to at most ``width`` px at ``scale``."""
    if cv2.getTextSize(text, _FONT, scale, 1)[0][0] <= width:
        return text
    while len(text) > 1 and cv2.getTextSize(text + "..", _FONT, scale, 1)[0][0] > width:
        text = text[:-1]
    return text + ".."


def _put_vertical(img, text: str, centre, scale: float = 0.4):
    """Text read bottom to top (a y-axis label), centred at ``centre`` (x, y) px."""
    (tw, th), base = cv2.getTextSize(text, _FONT, scale, 1)
    strip = np.full((th + base + 4, tw + 4, 3), 255, np.uint8)
    cv2.putText(strip, text, (2, th + 2), _FONT, scale, _INK, 1, cv2.LINE_AA)
    strip = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)
    h, w = strip.shape[:2]
    y0, x0 = max(0, int(centre[1]) - h // 2), max(0, int(centre[0]) - w // 2)
    region = img[y0:y0 + h, x0:x0 + w]
    region[...] = np.minimum(region, strip[:region.shape[0], :region.shape[1]])


def nice_ticks(lo: float, hi: float, count: int = 5) -> np.ndarray:
    """Round tick values (steps of 1, 2, 2.5 or 5 times a power of ten) covering [lo, hi]."""
    span = hi - lo if hi > lo else 1.0
    raw = span / max(1, count)
    mag = 10.0 ** np.floor(np.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw * (1 - 1e-9))
    first = np.ceil(lo / step - 1e-9) * step
    return np.round(np.arange(first, hi + step * 1e-6, step), 10) + 0.0  # + 0.0: no "-0"


class _Axes:
    """One chart panel: data (x, y) -> pixels inside the frame, with ticks, labels, title."""

    def __init__(self, size, xlim, ylim):
        self.w, self.h = size
        self.img = np.full((self.h, self.w, 3), 255, np.uint8)
        self.left, self.top = _PAD[0], _PAD[1]
        self.right, self.bottom = self.w - _PAD[2], self.h - _PAD[3]
        self.xlim, self.ylim = xlim, ylim

    def px(self, x, y) -> tuple[int, int]:
        (x0, x1), (y0, y1) = self.xlim, self.ylim
        u = self.left + (float(x) - x0) / (x1 - x0) * (self.right - self.left)
        v = self.bottom - (float(y) - y0) / (y1 - y0) * (self.bottom - self.top)
        return int(round(u)), int(round(v))

    def frame(self, title: str, xlabel: str, ylabel: str, xticks, yticks):
        """Grid lines and labels; ``xticks``/``yticks`` are [(value, label)]."""
        for y, label in yticks:
            _, v = self.px(self.xlim[0], y)
            cv2.line(self.img, (self.left, v), (self.right, v), _GRID, 1)
            _put(self.img, label, (self.left - 6, v + 4), 0.38, anchor="right")
        slot = (self.right - self.left) / max(1, len(xticks))
        for x, label in xticks:
            u, _ = self.px(x, self.ylim[0])
            cv2.line(self.img, (u, self.bottom), (u, self.bottom + 4), _INK, 1)
            _put(self.img, _fit(label, int(max(slot, 40)) - 4, 0.38), (u, self.bottom + 17),
                 0.38, anchor="centre")
        cv2.rectangle(self.img, (self.left, self.top), (self.right, self.bottom), _INK, 1)
        _put(self.img, _fit(title, self.w - 12, 0.5), (self.w // 2, 24), 0.5, anchor="centre")
        _put(self.img, _fit(xlabel, self.w - 12), ((self.left + self.right) // 2,
                                                   self.h - 14), anchor="centre")
        _put_vertical(self.img, _fit(ylabel, self.bottom - self.top),
                      (14, (self.top + self.bottom) // 2))


def _value_ticks(lo: float, hi: float) -> list[tuple[float, str]]:
    return [(float(t), f"{t:.3g}") for t in nice_ticks(lo, hi)]


def _limits(values, floor: float | None = None) -> tuple[float, float]:
    """A y range holding the finite ``values`` with a 5% margin (from ``floor`` if given)."""
    v = np.asarray([x for x in values if np.isfinite(x)], np.float64)
    lo, hi = (float(v.min()), float(v.max())) if v.size else (0.0, 1.0)
    lo = min(lo, floor) if floor is not None else lo
    hi = hi if hi > lo else lo + 1.0
    margin = 0.05 * (hi - lo)
    return (lo if floor is not None and lo == floor else lo - margin), hi + margin


def _whisker(img, u: int, v_lo: int, v_hi: int, colour):
    cv2.line(img, (u, v_lo), (u, v_hi), colour, 1, cv2.LINE_AA)
    for v in (v_lo, v_hi):
        cv2.line(img, (u - 4, v), (u + 4, v), colour, 1, cv2.LINE_AA)


def line_chart(series: list[dict], title: str, xlabel: str, ylabel: str, xticks=None,
               ylim=None, size=CHART_SIZE) -> np.ndarray:
    """Lines with optional CI whiskers, one panel.

    Args:
      series: dicts with label (str), x (K,), y (K,) and optionally lo, hi (K,) interval bounds;
        series i is drawn in PALETTE[i] (see ``legend_band``), nudged i px sideways so that
        whiskers at one x stay apart.
      xticks: [(x, label)] for a categorical axis; default round ticks over the x range.
      ylim: (low, high) of the y axis; default the values and bounds with a margin.
    Returns:
      (size[1], size[0], 3) uint8 BGR image.
    """
    xs = [float(x) for s in series for x in s["x"]]
    x0, x1 = (min(xs), max(xs)) if xs else (0.0, 1.0)
    # categories sit half a slot in from the frame; numbers 6% of their range
    pad = 0.06 * (x1 - x0) if x1 > x0 and xticks is None else 0.5
    ys = [float(v) for s in series for k in ("y", "lo", "hi") for v in s.get(k, ())]
    ax = _Axes(size, (x0 - pad, x1 + pad), ylim or _limits(ys))
    ticks = xticks if xticks is not None else _value_ticks(x0, x1)
    ax.frame(title, xlabel, ylabel, [(x, t) for x, t in ticks if x0 - pad <= x <= x1 + pad],
             _value_ticks(*ax.ylim))
    for i, s in enumerate(series):
        colour, nudge = PALETTE[i % len(PALETTE)], i - (len(series) - 1) / 2
        pts = [(ax.px(x, y)[0] + int(round(nudge * 3)), ax.px(x, y)[1])
               for x, y in zip(s["x"], s["y"]) if np.isfinite(y)]
        if len(pts) > 1:
            cv2.polylines(ax.img, [np.array(pts, np.int32)], False, colour, 2, cv2.LINE_AA)
        for k, (x, y) in enumerate(zip(s["x"], s["y"])):
            if not np.isfinite(y):
                continue
            u, v = ax.px(x, y)
            u += int(round(nudge * 3))
            if "lo" in s and np.isfinite(s["lo"][k]) and np.isfinite(s["hi"][k]):
                _whisker(ax.img, u, ax.px(x, s["lo"][k])[1], ax.px(x, s["hi"][k])[1], colour)
            cv2.circle(ax.img, (u, v), 4, colour, -1, cv2.LINE_AA)
    return ax.img


def bar_chart(groups: list[str], series: list[dict], title: str, ylabel: str, xlabel: str = "",
              ylim=None, size=CHART_SIZE) -> np.ndarray:
    """Grouped vertical bars with optional CI whiskers, one panel.

    Args:
      groups: G labels along the x axis.
      series: dicts with label, y (G,) and optionally lo, hi (G,); series i is PALETTE[i], its
        bars the i-th of each group. NaN values draw no bar.
    Returns:
      (size[1], size[0], 3) uint8 BGR image.
    """
    ys = [float(v) for s in series for k in ("y", "lo", "hi") for v in s.get(k, ())]
    ax = _Axes(size, (-0.5, len(groups) - 0.5), ylim or _limits(ys + [0.0], floor=0.0))
    ax.frame(title, xlabel, ylabel, [(float(g), name) for g, name in enumerate(groups)],
             _value_ticks(*ax.ylim))
    width = 0.8 / max(1, len(series))
    base = ax.px(0, max(ax.ylim[0], 0.0))[1]
    for i, s in enumerate(series):
        colour = PALETTE[i % len(PALETTE)]
        for g, y in enumerate(s["y"]):
            if not np.isfinite(y):
                continue
            centre = g - 0.4 + width * (i + 0.5)
            (u0, v), (u1, _) = ax.px(centre - width * 0.45, y), ax.px(centre + width * 0.45, y)
            cv2.rectangle(ax.img, (u0, v), (u1, base), colour, -1)
            if "lo" in s and np.isfinite(s["lo"][g]) and np.isfinite(s["hi"][g]):
                _whisker(ax.img, (u0 + u1) // 2, ax.px(centre, s["lo"][g])[1],
                         ax.px(centre, s["hi"][g])[1], _INK)
    return ax.img


def stacked_bar_chart(labels: list[str], parts: list[str], shares, title: str,
                      xlabel: str = "share of episodes", width: int = 2 * CHART_SIZE[0],
                      colours=None) -> np.ndarray:
    """Horizontal bars, one per label, each split into ``parts`` (legend on top).

    Args:
      labels: B bar names, written left of the bars.
      parts: P segment names; segment p is ``colours[p]`` (default PALETTE[p]).
      shares: (B, P) shares in [0, 1] of each bar (rows summing to 1); segments wider than the
        text get their percentage written in.
    Returns:
      (H, width, 3) uint8 BGR image, H = 100 + 28 B px.
    """
    shares = np.asarray(shares, np.float64).reshape(len(labels), len(parts))
    colours = colours or [PALETTE[p % len(PALETTE)] for p in range(len(parts))]
    label_w = min(width // 2, 12 + max([cv2.getTextSize(t, _FONT, 0.4, 1)[0][0]
                                        for t in labels] or [0]))
    img = np.full((100 + 28 * len(labels), width, 3), 255, np.uint8)
    left, right, top = label_w + 8, width - 16, 64
    _put(img, _fit(title, width - 12, 0.5), (width // 2, 22), 0.5, anchor="centre")
    x = left
    for name, colour in zip(parts, colours):  # legend
        cv2.rectangle(img, (x, 34), (x + 12, 46), colour, -1)
        _put(img, name, (x + 16, 45), 0.4)
        x += 16 + cv2.getTextSize(name, _FONT, 0.4, 1)[0][0] + 14
    span = right - left
    for b, label in enumerate(labels):
        y0 = top + 28 * b
        _put(img, _fit(label, label_w - 8), (left - 6, y0 + 15), 0.4, anchor="right")
        acc = 0.0
        for p, share in enumerate(shares[b]):
            u0, u1 = left + int(round(acc * span)), left + int(round((acc + share) * span))
            acc += share
            if u1 <= u0:
                continue
            cv2.rectangle(img, (u0, y0), (u1, y0 + 20), colours[p], -1)
            text = f"{100 * share:.0f}%"
            if cv2.getTextSize(text, _FONT, 0.35, 1)[0][0] + 4 < u1 - u0:
                _put(img, text, ((u0 + u1) // 2, y0 + 14), 0.35, (255, 255, 255), "centre")
    bottom = top + 28 * len(labels)
    cv2.line(img, (left, bottom), (right, bottom), _INK, 1)
    for t in nice_ticks(0.0, 1.0, 4):
        u = left + int(round(t * span))
        cv2.line(img, (u, bottom), (u, bottom + 4), _INK, 1)
        _put(img, f"{t:.2g}", (u, bottom + 17), 0.38, anchor="centre")
    _put(img, xlabel, ((left + right) // 2, bottom + 34), 0.4, anchor="centre")
    return img


def legend_band(labels: list[str], width: int, colours=None) -> np.ndarray:
    """A legend strip for the series of a chart (label i in PALETTE[i]), wrapped into lines.

    Returns (LEGEND_ROW * lines + 6, width, 3) uint8 BGR."""
    colours = colours or [PALETTE[i % len(PALETTE)] for i in range(len(labels))]
    placed, x, line = [], 10, 0
    for text in labels:
        text = _fit(text, width - 40)
        w = 16 + cv2.getTextSize(text, _FONT, 0.4, 1)[0][0] + 16
        if x + w > width and x > 10:
            x, line = 10, line + 1
        placed.append((x, line, text))
        x += w
    img = np.full((LEGEND_ROW * (line + 1) + 6, width, 3), 255, np.uint8)
    for (x, row, text), colour in zip(placed, colours):
        y = 4 + LEGEND_ROW * row
        cv2.rectangle(img, (x, y + 3), (x + 12, y + 15), colour, -1)
        _put(img, text, (x + 16, y + 14), 0.4)
    return img


def side_by_side(panels: list[np.ndarray]) -> np.ndarray:
    """Equal-height panels joined left to right."""
    return np.concatenate(panels, axis=1)
