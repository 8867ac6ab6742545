"""Top-down pictures of episodes (walls, objects, goal region, path, frontiers, target), training
curves and report charts.

Everything here runs on the host on finished episodes: NumPy arrays in, a ``Figure`` out. A
Figure is drawn by OpenCV into a BGR image (the PNG) and, by the same calls, as SVG elements: a
vector copy of every picture, written beside its PNG, with the same layout (text gets OpenCV's
widths through SVG's textLength).
"""
from __future__ import annotations

import contextlib
import os
from xml.sax.saxutils import escape, quoteattr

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


# --- Figure: one picture drawn as pixels (PNG) and as vector elements (SVG) -------------------

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_INK = (0, 0, 0)
# SVG font size per unit of OpenCV's font scale: DejaVu/Helvetica capitals then stand as tall
# as FONT_HERSHEY_SIMPLEX's (about 21 px per unit of scale); textLength sets the same width.
_SVG_FONT_PX = 29.0
_MARKERS = {"tilted_cross": cv2.MARKER_TILTED_CROSS, "triangle_up": cv2.MARKER_TRIANGLE_UP,
            "star": cv2.MARKER_STAR}


def _hex(colour) -> str:
    """BGR -> "#rrggbb"."""
    b, g, r = (int(c) for c in colour[:3])
    return f"#{r:02x}{g:02x}{b:02x}"


def _num(v: float) -> str:
    return f"{float(v):.2f}".rstrip("0").rstrip(".")


class Figure:
    """A picture drawn twice by the same calls: into ``img`` ((H, W, 3) uint8 BGR on white, for
    the PNG) and as SVG elements (for a vector file), both in pixel coordinates (x right, y
    down; a point is a pixel's centre). ``save`` writes both files."""

    def __init__(self, width: int, height: int):
        self.img = np.full((int(height), int(width), 3), 255, np.uint8)
        self._items: list[str] = []

    @property
    def width(self) -> int:
        return self.img.shape[1]

    @property
    def height(self) -> int:
        return self.img.shape[0]

    def _add(self, element: str):
        self._items.append(element)

    def rect(self, p0, p1, colour, thickness: int = -1, kind: str = ""):
        """Corners ``p0``, ``p1`` (px, both inside); filled where ``thickness`` < 0."""
        p0, p1 = tuple(map(int, p0)), tuple(map(int, p1))
        cv2.rectangle(self.img, p0, p1, colour, thickness)
        (x0, x1), (y0, y1) = sorted((p0[0], p1[0])), sorted((p0[1], p1[1]))
        cls = f' class="{kind}"' if kind else ""
        if thickness < 0:  # covers the pixels x0..x1, y0..y1
            self._add(f'<rect{cls} x="{x0}" y="{y0}" width="{x1 - x0 + 1}" '
                      f'height="{y1 - y0 + 1}" fill="{_hex(colour)}"/>')
        else:
            self._add(f'<rect{cls} x="{x0 + 0.5}" y="{y0 + 0.5}" width="{x1 - x0}" '
                      f'height="{y1 - y0}" fill="none" stroke="{_hex(colour)}" '
                      f'stroke-width="{thickness}"/>')

    def polyline(self, pts, colour, thickness: int = 1, smooth: bool = False, kind: str = ""):
        """A line through ``pts`` ((N, 2) px); ``smooth``: anti-aliased in the PNG."""
        pts = np.asarray(pts, np.int32).reshape(-1, 2)
        cv2.polylines(self.img, [pts], False, colour, thickness,
                      cv2.LINE_AA if smooth else cv2.LINE_8)
        cls = f' class="{kind}"' if kind else ""
        coords = " ".join(f"{x + 0.5},{y + 0.5}" for x, y in pts.tolist())
        self._add(f'<polyline{cls} points="{coords}" fill="none" stroke="{_hex(colour)}" '
                  f'stroke-width="{thickness}" stroke-linejoin="round"/>')

    def line(self, p0, p1, colour, thickness: int = 1, smooth: bool = False):
        self.polyline([p0, p1], colour, thickness, smooth)

    def circle(self, centre, radius: int, colour, smooth: bool = False, kind: str = ""):
        """A filled disc."""
        centre = tuple(map(int, centre))
        cv2.circle(self.img, centre, int(radius), colour, -1,
                   cv2.LINE_AA if smooth else cv2.LINE_8)
        cls = f' class="{kind}"' if kind else ""
        self._add(f'<circle{cls} cx="{centre[0] + 0.5}" cy="{centre[1] + 0.5}" r="{radius}" '
                  f'fill="{_hex(colour)}"/>')

    def marker(self, centre, shape: str, size: int, colour, thickness: int = 1):
        """cv2.drawMarker's ``shape`` (a key of _MARKERS) of ``size`` px at ``centre``."""
        x, y = map(int, centre)
        cv2.drawMarker(self.img, (x, y), colour, _MARKERS[shape], size, thickness)
        h = size // 2
        cross = [((x - h, y), (x + h, y)), ((x, y - h), (x, y + h))]
        tilted = [((x - h, y - h), (x + h, y + h)), ((x + h, y - h), (x - h, y + h))]
        triangle = [((x + h, y + h), (x, y - h)), ((x, y - h), (x - h, y + h)),
                    ((x - h, y + h), (x + h, y + h))]
        segments = {"tilted_cross": tilted, "star": cross + tilted, "triangle_up": triangle}
        path = " ".join(f"M{a[0] + 0.5},{a[1] + 0.5} L{b[0] + 0.5},{b[1] + 0.5}"
                        for a, b in segments[shape])
        self._add(f'<path class="marker" d="{path}" fill="none" stroke="{_hex(colour)}" '
                  f'stroke-width="{thickness}" stroke-linecap="round"/>')

    def arrow(self, p0, p1, colour, thickness: int = 1, tip: float = 0.1):
        """cv2.arrowedLine from ``p0`` to ``p1``; ``tip``: the head's length per line length."""
        p0, p1 = tuple(map(int, p0)), tuple(map(int, p1))
        cv2.arrowedLine(self.img, p0, p1, colour, thickness, tipLength=tip)
        size = tip * float(np.hypot(p0[0] - p1[0], p0[1] - p1[1]))
        angle = np.arctan2(p0[1] - p1[1], p0[0] - p1[0])
        heads = [(p1[0] + size * np.cos(angle + s * np.pi / 4),
                  p1[1] + size * np.sin(angle + s * np.pi / 4)) for s in (1, -1)]
        path = f"M{p0[0] + 0.5},{p0[1] + 0.5} L{p1[0] + 0.5},{p1[1] + 0.5}" + "".join(
            f" M{_num(u + 0.5)},{_num(v + 0.5)} L{p1[0] + 0.5},{p1[1] + 0.5}" for u, v in heads)
        self._add(f'<path d="{path}" fill="none" stroke="{_hex(colour)}" '
                  f'stroke-width="{thickness}" stroke-linecap="round"/>')

    def text(self, text: str, org, scale: float = 0.4, colour=_INK, anchor: str = "left"):
        """Text with its baseline at ``org``; anchor "centre" or "right" aligns it there."""
        (tw, _), _ = cv2.getTextSize(text, _FONT, scale, 1)
        x = int(org[0] - (tw // 2 if anchor == "centre" else tw if anchor == "right" else 0))
        y = int(org[1])
        cv2.putText(self.img, text, (x, y), _FONT, scale, colour, 1, cv2.LINE_AA)
        self._add(f'<text x="{x}" y="{y}" font-size="{_num(_SVG_FONT_PX * scale)}" '
                  f'textLength="{tw}" lengthAdjust="spacingAndGlyphs" '
                  f'fill="{_hex(colour)}">{escape(text)}</text>')

    def vertical_text(self, text: str, centre, scale: float = 0.4):
        """Text read bottom to top (a y-axis label), centred at ``centre`` (x, y) px."""
        (tw, th), base = cv2.getTextSize(text, _FONT, scale, 1)
        strip = np.full((th + base + 4, tw + 4, 3), 255, np.uint8)
        cv2.putText(strip, text, (2, th + 2), _FONT, scale, _INK, 1, cv2.LINE_AA)
        strip = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)
        h, w = strip.shape[:2]
        y0, x0 = max(0, int(centre[1]) - h // 2), max(0, int(centre[0]) - w // 2)
        region = self.img[y0:y0 + h, x0:x0 + w]
        region[...] = np.minimum(region, strip[:region.shape[0], :region.shape[1]])
        # the strip's baseline sits th + 2 px below its top, i.e. left of centre once rotated
        bx, by = x0 + th + 2, y0 + h // 2
        self._add(f'<text transform="translate({bx},{by}) rotate(-90)" text-anchor="middle" '
                  f'font-size="{_num(_SVG_FONT_PX * scale)}" textLength="{tw}" '
                  f'lengthAdjust="spacingAndGlyphs" fill="{_hex(_INK)}">{escape(text)}</text>')

    @contextlib.contextmanager
    def group(self, kind: str, label: str = ""):
        """The SVG elements drawn inside go into one <g class=kind> (e.g. a chart's series)."""
        title = f' data-label={quoteattr(label)}' if label else ""
        self._add(f'<g class="{kind}"{title}>')
        yield
        self._add("</g>")

    def paste(self, other: "Figure", x: int, y: int):
        """``other`` with its top-left corner at (x, y) px."""
        self.img[y:y + other.height, x:x + other.width] = other.img
        self._add(f'<g transform="translate({x},{y})">')
        self._items += other._items
        self._add("</g>")

    def svg(self) -> str:
        """The SVG document: white background, then every element in drawing order."""
        w, h = self.width, self.height
        return "\n".join([
            '<?xml version="1.0" encoding="UTF-8"?>',
            f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" '
            f'viewBox="0 0 {w} {h}" font-family="DejaVu Sans, Helvetica, Arial, sans-serif">',
            f'<rect width="{w}" height="{h}" fill="#ffffff"/>', *self._items, "</svg>", ""])

    def save(self, png_path: str) -> None:
        """Writes ``png_path`` and the SVG beside it (same name, .svg)."""
        cv2.imwrite(png_path, self.img)
        with open(os.path.splitext(png_path)[0] + ".svg", "w") as f:
            f.write(self.svg())


def side_by_side(panels: list[Figure]) -> Figure:
    """Panels joined left to right, top-aligned (white below a shorter one)."""
    out = Figure(sum(p.width for p in panels), max(p.height for p in panels))
    x = 0
    for p in panels:
        out.paste(p, x, 0)
        x += p.width
    return out


def stacked(panels: list[Figure]) -> Figure:
    """Panels joined top to bottom, left-aligned (a chart and its legend band)."""
    out = Figure(max(p.width for p in panels), sum(p.height for p in panels))
    y = 0
    for p in panels:
        out.paste(p, 0, y)
        y += p.height
    return out


class _Canvas:
    """World (x, y) metres -> pixels of a Figure, y up."""

    def __init__(self, bounds):
        self.x0, self.y0, x1, y1 = (float(v) for v in bounds)
        w = int((x1 - self.x0) * PX_PER_M) + 2 * MARGIN
        self.h = int((y1 - self.y0) * PX_PER_M) + 2 * MARGIN + 56  # + title band
        self.fig = Figure(w, self.h)

    def px(self, xy) -> tuple[int, int]:
        x = MARGIN + (float(xy[0]) - self.x0) * PX_PER_M
        y = self.h - MARGIN - (float(xy[1]) - self.y0) * PX_PER_M
        return int(round(x)), int(round(y))

    def rect(self, lo, hi, colour, thickness=-1):
        self.fig.rect(self.px(lo), self.px(hi), colour, thickness)


def draw_episode(house, poses, goal_mask, view_mask, grid_origin, grid_res,
                 frontiers=None, cleared=None, target=None, title: str = "") -> Figure:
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
      a Figure: ``.img`` (H, W, 3) uint8 BGR, ``.save(png)`` writes the PNG and its SVG.
    """
    c = _Canvas(house.bounds)
    fig = c.fig
    for r in np.flatnonzero(house.room_valid):
        x0, y0, x1, y1 = house.room_rect[r]
        c.rect((x0, y0), (x1, y1), (235, 235, 235))
        fig.text(ROOM_TYPES[house.room_type[r]], c.px((x0 + 0.15, y1 - 0.35)), 0.35,
                 (110, 110, 110))
    # the success region, a rectangle per run of cells along a grid row
    for i in np.flatnonzero(np.asarray(view_mask).any(1)):
        row = np.concatenate([[False], np.asarray(view_mask[i], bool), [False]])
        edges = np.flatnonzero(row[1:] != row[:-1])
        for j0, j1 in zip(edges[::2], edges[1::2]):
            lo = (grid_origin[0] + j0 * grid_res, grid_origin[1] + i * grid_res)
            c.rect(lo, (grid_origin[0] + j1 * grid_res, lo[1] + grid_res), _GOAL_REGION)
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
            fig.text(CATEGORIES[house.obj_category[o]], c.px((a[0], a[4] + 0.1)), 0.4,
                     (0, 120, 0))
    for p in [] if cleared is None else cleared:
        fig.marker(c.px(p), "tilted_cross", 8, _CLEARED, 1)
    for p in [] if frontiers is None else frontiers:
        fig.marker(c.px(p), "triangle_up", 10, _FRONTIER, 2)
    pts = np.array([c.px(p) for p in poses], np.int32)
    if len(pts) > 1:
        fig.polyline(pts, _PATH, 2, smooth=True, kind="path")
    fig.circle(pts[0], 6, _START)
    end = poses[-1]
    tip = (end[0] + 0.35 * np.cos(end[2]), end[1] + 0.35 * np.sin(end[2]))
    fig.arrow(pts[-1], c.px(tip), (0, 0, 0), 2, tip=0.4)
    if target is not None:
        fig.marker(c.px(target), "star", 16, _TARGET, 2)
    for k, line in enumerate(title.split("\n")[:2]):
        fig.text(line, (8, 16 + 17 * k), 0.45)
    x = 8
    for name, colour in (("start", _START), ("path", _PATH), ("frontier", _FRONTIER),
                         ("cleared", _CLEARED), ("target x*", _TARGET),
                         ("goal region", _GOAL_REGION)):
        fig.rect((x, 42), (x + 10, 52), colour)
        fig.text(name, (x + 14, 51), 0.35)
        x += 14 + 8 * len(name) + 10
    return fig


def draw_curves(rows: list[dict], keys, path: str, x_key: str = "env_steps",
                size=(360, 200)) -> None:
    """One panel per key of ``rows`` (a training log) against ``x_key``, side by side; writes
    the PNG ``path`` and its SVG.

    Each panel shows the raw values (light) and a moving average over ~5% of the points."""
    w, h = size
    pad = 34
    fig = Figure(w * len(keys), h)
    x = np.array([r[x_key] for r in rows], np.float64)
    for p, key in enumerate(keys):
        y = np.array([r.get(key, np.nan) for r in rows], np.float64)
        ok = np.isfinite(y)
        ox = p * w
        fig.text(key, (ox + pad, 16), 0.45)
        fig.rect((ox + pad, 24), (ox + w - 8, h - pad), (180, 180, 180), 1)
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
        with fig.group("series", key):
            fig.polyline(px(x[ok], y[ok]), (230, 190, 150), 1, smooth=True, kind="raw")
            fig.polyline(px(x[ok][k - 1:], smooth), (160, 60, 0), 2, smooth=True,
                         kind="average")
        for yv, label in ((lo, f"{lo:.3g}"), (hi, f"{hi:.3g}")):
            fig.text(label, (ox + 2, int(px(x0, yv)[1]) + 4), 0.32)
        fig.text(f"{x_key} {x1:.3g}", (ox + w - 130, h - 12), 0.35)
    fig.save(path)


# --- Charts for reports: lines with CI whiskers, grouped bars, stacked horizontal bars ---------
# Each returns a Figure (``.img`` BGR pixels, ``.save(png)`` the PNG and its SVG); in the SVG a
# chart's series is a <g class="series" data-label=...>, holding its <circle class="point">s or
# <rect class="bar">s.

CHART_SIZE = (520, 340)  # px (width, height) of one chart panel, legend not included
LEGEND_ROW = 20  # px per legend line under a chart
_GRID = (225, 225, 225)
# Colour-blind-friendly (Okabe-Ito), BGR
PALETTE = ((178, 114, 0), (0, 159, 230), (115, 158, 0), (167, 121, 204), (0, 94, 213),
           (233, 180, 86), (66, 228, 240), (80, 80, 80))
# The chart's frame inside a panel: px from the left, top, right, bottom edges
_PAD = (64, 40, 16, 56)


def _fit(text: str, width: int, scale: float = 0.4) -> str:
    """``text`` cut (with "..") to at most ``width`` px at ``scale``."""
    if cv2.getTextSize(text, _FONT, scale, 1)[0][0] <= width:
        return text
    while len(text) > 1 and cv2.getTextSize(text + "..", _FONT, scale, 1)[0][0] > width:
        text = text[:-1]
    return text + ".."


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
        self.fig = Figure(self.w, self.h)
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
        fig = self.fig
        for y, label in yticks:
            _, v = self.px(self.xlim[0], y)
            fig.line((self.left, v), (self.right, v), _GRID)
            fig.text(label, (self.left - 6, v + 4), 0.38, anchor="right")
        slot = (self.right - self.left) / max(1, len(xticks))
        for x, label in xticks:
            u, _ = self.px(x, self.ylim[0])
            fig.line((u, self.bottom), (u, self.bottom + 4), _INK)
            fig.text(_fit(label, int(max(slot, 40)) - 4, 0.38), (u, self.bottom + 17), 0.38,
                     anchor="centre")
        fig.rect((self.left, self.top), (self.right, self.bottom), _INK, 1)
        fig.text(_fit(title, self.w - 12, 0.5), (self.w // 2, 24), 0.5, anchor="centre")
        fig.text(_fit(xlabel, self.w - 12), ((self.left + self.right) // 2, self.h - 14),
                 anchor="centre")
        fig.vertical_text(_fit(ylabel, self.bottom - self.top),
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


def _whisker(fig: Figure, u: int, v_lo: int, v_hi: int, colour):
    fig.line((u, v_lo), (u, v_hi), colour, smooth=True)
    for v in (v_lo, v_hi):
        fig.line((u - 4, v), (u + 4, v), colour, smooth=True)


def line_chart(series: list[dict], title: str, xlabel: str, ylabel: str, xticks=None,
               ylim=None, size=CHART_SIZE) -> Figure:
    """Lines with optional CI whiskers, one panel.

    Args:
      series: dicts with label (str), x (K,), y (K,) and optionally lo, hi (K,) interval bounds;
        series i is drawn in PALETTE[i] (see ``legend_band``), nudged i px sideways so that
        whiskers at one x stay apart. A NaN y draws no point.
      xticks: [(x, label)] for a categorical axis; default round ticks over the x range.
      ylim: (low, high) of the y axis; default the values and bounds with a margin.
    Returns:
      a Figure of size[0] x size[1] px.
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
        with ax.fig.group("series", s["label"]):
            if len(pts) > 1:
                ax.fig.polyline(pts, colour, 2, smooth=True)
            for k, (x, y) in enumerate(zip(s["x"], s["y"])):
                if not np.isfinite(y):
                    continue
                u, v = ax.px(x, y)
                u += int(round(nudge * 3))
                if "lo" in s and np.isfinite(s["lo"][k]) and np.isfinite(s["hi"][k]):
                    _whisker(ax.fig, u, ax.px(x, s["lo"][k])[1], ax.px(x, s["hi"][k])[1],
                             colour)
                ax.fig.circle((u, v), 4, colour, smooth=True, kind="point")
    return ax.fig


def bar_chart(groups: list[str], series: list[dict], title: str, ylabel: str, xlabel: str = "",
              ylim=None, size=CHART_SIZE) -> Figure:
    """Grouped vertical bars with optional CI whiskers, one panel.

    Args:
      groups: G labels along the x axis.
      series: dicts with label, y (G,) and optionally lo, hi (G,); series i is PALETTE[i], its
        bars the i-th of each group. NaN values draw no bar.
    Returns:
      a Figure of size[0] x size[1] px.
    """
    ys = [float(v) for s in series for k in ("y", "lo", "hi") for v in s.get(k, ())]
    ax = _Axes(size, (-0.5, len(groups) - 0.5), ylim or _limits(ys + [0.0], floor=0.0))
    ax.frame(title, xlabel, ylabel, [(float(g), name) for g, name in enumerate(groups)],
             _value_ticks(*ax.ylim))
    width = 0.8 / max(1, len(series))
    base = ax.px(0, max(ax.ylim[0], 0.0))[1]
    for i, s in enumerate(series):
        colour = PALETTE[i % len(PALETTE)]
        with ax.fig.group("series", s["label"]):
            for g, y in enumerate(s["y"]):
                if not np.isfinite(y):
                    continue
                centre = g - 0.4 + width * (i + 0.5)
                (u0, v), (u1, _) = (ax.px(centre - width * 0.45, y),
                                    ax.px(centre + width * 0.45, y))
                ax.fig.rect((u0, v), (u1, base), colour, kind="bar")
                if "lo" in s and np.isfinite(s["lo"][g]) and np.isfinite(s["hi"][g]):
                    _whisker(ax.fig, (u0 + u1) // 2, ax.px(centre, s["lo"][g])[1],
                             ax.px(centre, s["hi"][g])[1], _INK)
    return ax.fig


def stacked_bar_chart(labels: list[str], parts: list[str], shares, title: str,
                      xlabel: str = "share of episodes", width: int = 2 * CHART_SIZE[0],
                      colours=None) -> Figure:
    """Horizontal bars, one per label, each split into ``parts`` (legend on top).

    Args:
      labels: B bar names, written left of the bars.
      parts: P segment names; segment p is ``colours[p]`` (default PALETTE[p]).
      shares: (B, P) shares in [0, 1] of each bar (rows summing to 1); segments wider than the
        text get their percentage written in.
    Returns:
      a Figure of width x (100 + 28 B) px; bar b is the SVG's b-th <g class="series">.
    """
    shares = np.asarray(shares, np.float64).reshape(len(labels), len(parts))
    colours = colours or [PALETTE[p % len(PALETTE)] for p in range(len(parts))]
    label_w = min(width // 2, 12 + max([cv2.getTextSize(t, _FONT, 0.4, 1)[0][0]
                                        for t in labels] or [0]))
    fig = Figure(width, 100 + 28 * len(labels))
    left, right, top = label_w + 8, width - 16, 64
    fig.text(_fit(title, width - 12, 0.5), (width // 2, 22), 0.5, anchor="centre")
    x = left
    for name, colour in zip(parts, colours):  # legend
        fig.rect((x, 34), (x + 12, 46), colour)
        fig.text(name, (x + 16, 45), 0.4)
        x += 16 + cv2.getTextSize(name, _FONT, 0.4, 1)[0][0] + 14
    span = right - left
    for b, label in enumerate(labels):
        y0 = top + 28 * b
        fig.text(_fit(label, label_w - 8), (left - 6, y0 + 15), 0.4, anchor="right")
        acc = 0.0
        with fig.group("series", label):
            for p, share in enumerate(shares[b]):
                u0, u1 = left + int(round(acc * span)), left + int(round((acc + share) * span))
                acc += share
                if u1 <= u0:
                    continue
                fig.rect((u0, y0), (u1, y0 + 20), colours[p], kind="bar")
                text = f"{100 * share:.0f}%"
                if cv2.getTextSize(text, _FONT, 0.35, 1)[0][0] + 4 < u1 - u0:
                    fig.text(text, ((u0 + u1) // 2, y0 + 14), 0.35, (255, 255, 255), "centre")
    bottom = top + 28 * len(labels)
    fig.line((left, bottom), (right, bottom), _INK)
    for t in nice_ticks(0.0, 1.0, 4):
        u = left + int(round(t * span))
        fig.line((u, bottom), (u, bottom + 4), _INK)
        fig.text(f"{t:.2g}", (u, bottom + 17), 0.38, anchor="centre")
    fig.text(xlabel, ((left + right) // 2, bottom + 34), 0.4, anchor="centre")
    return fig


def legend_band(labels: list[str], width: int, colours=None) -> Figure:
    """A legend strip for the series of a chart (label i in PALETTE[i]), wrapped into lines.

    Returns a Figure of width x (LEGEND_ROW * lines + 6) px."""
    colours = colours or [PALETTE[i % len(PALETTE)] for i in range(len(labels))]
    placed, x, line = [], 10, 0
    for text in labels:
        text = _fit(text, width - 40)
        w = 16 + cv2.getTextSize(text, _FONT, 0.4, 1)[0][0] + 16
        if x + w > width and x > 10:
            x, line = 10, line + 1
        placed.append((x, line, text))
        x += w
    fig = Figure(width, LEGEND_ROW * (line + 1) + 6)
    for (x, row, text), colour in zip(placed, colours):
        y = 4 + LEGEND_ROW * row
        fig.rect((x, y + 3), (x + 12, y + 15), colour)
        fig.text(text, (x + 16, y + 14), 0.4)
    return fig
