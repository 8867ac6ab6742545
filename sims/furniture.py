"""Furniture templates: what each object category is built from, and how categories group.

A template is a list of parts (name, lo, hi) in the object frame: u along the wall it backs
onto (centred at 0), v away from that wall (v = 0 at the wall), z up from the floor; metres.
Each part builder (``_bed``, ``_chair``, ...) draws its sizes from ``rng``; a group builder
(``GROUPS[name](rng)``) returns [(category, parts), ...], e.g. a desk with its chair and monitor,
in one shared frame. ``PART_RGB`` is the base colour of every (category, part name).
Placement in rooms lives in ``sims/generator.py``.
"""
from __future__ import annotations

import numpy as np

from sims import vocabulary

PART_RGB = {
    "bed": {"frame": (0.45, 0.30, 0.18), "head": (0.38, 0.25, 0.15),
            "mattress": (0.93, 0.93, 0.90), "pillow": (0.80, 0.85, 0.96)},
    "chair": {"seat": (0.58, 0.34, 0.18), "back": (0.50, 0.30, 0.16), "leg": (0.30, 0.20, 0.12)},
    "sofa": {"base": (0.30, 0.40, 0.56), "back": (0.26, 0.35, 0.50), "arm": (0.24, 0.32, 0.46)},
    "toilet": {"tank": (0.97, 0.97, 0.97), "bowl": (0.95, 0.95, 0.96), "lid": (0.88, 0.88, 0.90)},
    "tv_monitor": {"stand": (0.22, 0.19, 0.16), "neck": (0.10, 0.10, 0.10),
                   "panel": (0.04, 0.04, 0.05)},
    "plant": {"pot": (0.66, 0.35, 0.22), "foliage": (0.20, 0.55, 0.22)},
    "table": {"top": (0.62, 0.43, 0.25), "leg": (0.45, 0.30, 0.18)},
    "cabinet": {"body": (0.76, 0.70, 0.62), "top": (0.52, 0.42, 0.33)},
    "sink": {"base": (0.84, 0.84, 0.80), "basin": (0.99, 0.99, 1.00), "mirror": (0.68, 0.80, 0.86)},
    "bathtub": {"shell": (0.96, 0.96, 0.96), "water": (0.66, 0.84, 0.95)},
    "counter": {"base": (0.90, 0.87, 0.80), "top": (0.24, 0.24, 0.26), "upper": (0.86, 0.84, 0.78)},
    "shelf": {"side": (0.48, 0.34, 0.21), "board": (0.56, 0.40, 0.26),
              "base": (0.48, 0.34, 0.21)},
    "desk": {"top": (0.34, 0.30, 0.28), "leg": (0.24, 0.22, 0.20)},
    "picture": {"frame": (0.30, 0.22, 0.12), "canvas": (0.78, 0.52, 0.30)},
    "cushion": {"pad": (0.85, 0.55, 0.25)},
    "chest_of_drawers": {"body": (0.55, 0.36, 0.22), "drawer": (0.64, 0.44, 0.28),
                         "top": (0.42, 0.28, 0.17)},
    "stool": {"seat": (0.20, 0.20, 0.22), "leg": (0.62, 0.62, 0.64)},
    "towel": {"rail": (0.75, 0.75, 0.78), "cloth": (0.96, 0.62, 0.64)},
    "shower": {"tray": (0.93, 0.93, 0.93), "glass": (0.72, 0.86, 0.90), "head": (0.60, 0.60, 0.62)},
    "fireplace": {"surround": (0.70, 0.66, 0.60), "mantel": (0.50, 0.44, 0.38),
                  "firebox": (0.08, 0.06, 0.05)},
    "gym_equipment": {"deck": (0.12, 0.12, 0.13), "upright": (0.55, 0.56, 0.58),
                      "console": (0.20, 0.30, 0.45)},
    "seating": {"seat": (0.46, 0.24, 0.24), "leg": (0.25, 0.18, 0.12)},
    "clothes": {"pole": (0.30, 0.30, 0.32), "garment": (0.25, 0.45, 0.60)},
}

# The parts a paint colour (``sims.house.COLOURS``) replaces, per category that comes in colours.
COLOURED_PARTS = {
    "sofa": ("base", "back", "arm"), "chair": ("seat", "back"), "bed": ("frame", "head"),
    "cushion": ("pad",), "seating": ("seat",), "towel": ("cloth",), "clothes": ("garment",),
    "cabinet": ("body",), "chest_of_drawers": ("body", "drawer"), "stool": ("seat",),
}
PAINT_PROBABILITY = 0.7  # share of such objects painted a named colour (the rest keep PART_RGB)


def _p(name, u0, v0, z0, u1, v1, z1):
    return name, np.array([u0, v0, z0]), np.array([u1, v1, z1])


def _bed(rng):
    w, d = rng.choice([1.0, 1.4, 1.6, 1.8]), rng.uniform(1.95, 2.1)
    parts = [_p("frame", -w / 2, 0, 0, w / 2, d, 0.3),
             _p("head", -w / 2, 0, 0.3, w / 2, 0.08, rng.uniform(0.9, 1.2)),
             _p("mattress", -w / 2 + 0.03, 0.08, 0.3, w / 2 - 0.03, d - 0.03, 0.52)]
    n = 1 if w < 1.2 else 2
    pw = (w - 0.1) / n
    for k in range(n):
        u0 = -w / 2 + 0.05 + k * pw
        parts.append(_p("pillow", u0 + 0.03, 0.12, 0.52, u0 + pw - 0.03, 0.5, 0.64))
    return parts


def _chair(rng):
    s, top = rng.uniform(0.42, 0.5), rng.uniform(0.85, 1.0)
    return [_p("seat", -s / 2, 0, 0.4, s / 2, s, 0.46),
            _p("back", -s / 2, 0, 0.46, s / 2, 0.05, top),
            _p("leg", -s / 2, 0, 0, -s / 2 + 0.04, s, 0.4),
            _p("leg", s / 2 - 0.04, 0, 0, s / 2, s, 0.4)]


def _sofa(rng):
    w, d = rng.uniform(1.6, 2.2), rng.uniform(0.85, 0.95)
    return [_p("back", -w / 2, 0, 0, w / 2, 0.2, 0.85),
            _p("base", -w / 2 + 0.15, 0.2, 0, w / 2 - 0.15, d, 0.45),
            _p("arm", -w / 2, 0.2, 0, -w / 2 + 0.15, d, 0.62),
            _p("arm", w / 2 - 0.15, 0.2, 0, w / 2, d, 0.62)]


def _toilet(rng):
    d = rng.uniform(0.65, 0.72)
    return [_p("tank", -0.2, 0, 0, 0.2, 0.2, 0.8), _p("bowl", -0.18, 0.2, 0, 0.18, d, 0.4),
            _p("lid", -0.19, 0.2, 0.4, 0.19, d + 0.01, 0.44)]


def _tv(rng):
    w, h = rng.uniform(1.0, 1.6), rng.uniform(0.45, 0.6)
    pw, ph = rng.uniform(0.85, min(1.3, w)), rng.uniform(0.5, 0.7)
    return [_p("stand", -w / 2, 0, 0, w / 2, 0.4, h),
            _p("neck", -0.1, 0.1, h, 0.1, 0.2, h + 0.06),
            _p("panel", -pw / 2, 0.12, h + 0.06, pw / 2, 0.18, h + 0.06 + ph)]


def _monitor(rng, z0, d):
    """A computer monitor (a tv_monitor) standing on a desk top at height z0 of depth d."""
    pw, ph = rng.uniform(0.5, 0.7), rng.uniform(0.3, 0.42)
    v = d / 2 - 0.1
    return [_p("neck", -0.06, v, z0, 0.06, v + 0.08, z0 + 0.12),
            _p("panel", -pw / 2, v + 0.02, z0 + 0.12, pw / 2, v + 0.06, z0 + 0.12 + ph)]


def _plant(rng):
    p, f, fh = rng.uniform(0.28, 0.4), rng.uniform(0.5, 0.75), rng.uniform(0.9, 1.5)
    return [_p("pot", -p / 2, (f - p) / 2, 0, p / 2, (f + p) / 2, 0.35),
            _p("foliage", -f / 2, 0, 0.35, f / 2, f, 0.75 * fh),
            _p("foliage", -f / 3, f / 6, 0.75 * fh, f / 3, 5 * f / 6, fh)]


def _table(rng, low=False):
    w, d = (rng.uniform(0.9, 1.2), rng.uniform(0.5, 0.6)) if low else \
        (rng.uniform(1.2, 1.8), rng.uniform(0.8, 1.0))
    h, leg = (0.42 if low else 0.74), 0.06
    parts = [_p("top", -w / 2, 0, h - 0.04, w / 2, d, h)]
    for u in (-w / 2, w / 2 - leg):
        for v in (0, d - leg):
            parts.append(_p("leg", u, v, 0, u + leg, v + leg, h - 0.04))
    return parts


def _cabinet(rng, small=False):
    w, d, h = (0.45, 0.4, 0.55) if small else \
        (rng.uniform(0.6, 1.2), rng.uniform(0.45, 0.6), rng.uniform(0.8, 1.9))
    return [_p("body", -w / 2, 0, 0, w / 2, d, h), _p("top", -w / 2, 0, h, w / 2, d, h + 0.03)]


def _sink(rng):
    w = rng.uniform(0.6, 0.9)
    return [_p("base", -w / 2, 0, 0, w / 2, 0.5, 0.8),
            _p("basin", -w / 2 + 0.08, 0.08, 0.8, w / 2 - 0.08, 0.45, 0.9),
            _p("mirror", -w / 2 + 0.05, 0, 1.2, w / 2 - 0.05, 0.02, 1.8)]


def _bathtub(rng):
    w, d = rng.uniform(1.5, 1.7), rng.uniform(0.7, 0.8)
    return [_p("shell", -w / 2, 0, 0, w / 2, d, 0.5),
            _p("water", -w / 2 + 0.08, 0.08, 0.5, w / 2 - 0.08, d - 0.08, 0.52)]


def _counter(rng):
    w = rng.uniform(1.6, 2.8)
    return [_p("base", -w / 2, 0, 0, w / 2, 0.58, 0.86),
            _p("top", -w / 2, 0, 0.86, w / 2, 0.6, 0.9),
            _p("upper", -w / 2, 0, 1.45, w / 2, 0.35, 2.0)]


def _shelf(rng):
    """A bookcase on a closed base: the base rises above the agent capsule's rounded end, so the
    agent cannot roll into the bottom compartment (a thin board at the floor would let it)."""
    w, d, h = rng.uniform(0.8, 1.2), rng.uniform(0.3, 0.4), rng.uniform(1.5, 2.0)
    parts = [_p("side", -w / 2, 0, 0, -w / 2 + 0.03, d, h),
             _p("side", w / 2 - 0.03, 0, 0, w / 2, d, h),
             _p("base", -w / 2 + 0.03, 0, 0, w / 2 - 0.03, d, 0.25)]
    for z in (h / 2, h - 0.03):
        parts.append(_p("board", -w / 2 + 0.03, 0, z - 0.03, w / 2 - 0.03, d, z))
    return parts


def _desk(rng):
    w, d = rng.uniform(1.1, 1.5), rng.uniform(0.6, 0.7)
    return [_p("top", -w / 2, 0, 0.72, w / 2, d, 0.76),
            _p("leg", -w / 2, 0, 0, -w / 2 + 0.05, d, 0.72),
            _p("leg", w / 2 - 0.05, 0, 0, w / 2, d, 0.72)]


def _picture(rng):
    """A framed picture on the wall, bottom edge 1.1-1.5 m up (above the agent: never blocks)."""
    w, h, z0 = rng.uniform(0.5, 1.2), rng.uniform(0.4, 0.8), rng.uniform(1.1, 1.5)
    return [_p("frame", -w / 2, 0, z0, w / 2, 0.03, z0 + h),
            _p("canvas", -w / 2 + 0.05, 0.03, z0 + 0.05, w / 2 - 0.05, 0.04, z0 + h - 0.05)]


def _cushion(rng, u, v, z0):
    """A cushion lying at (u, v) on a surface at height z0."""
    c = rng.uniform(0.35, 0.45)
    return [_p("pad", u - c / 2, v, z0, u + c / 2, v + 0.15, z0 + c)]


def _chest(rng):
    w, d, h = rng.uniform(0.8, 1.2), rng.uniform(0.45, 0.55), rng.uniform(0.8, 1.1)
    parts = [_p("body", -w / 2, 0, 0, w / 2, d, h),
             _p("top", -w / 2, 0, h, w / 2, d + 0.02, h + 0.03)]
    n = 3 if h < 0.95 else 4
    dh = (h - 0.1) / n
    for k in range(n):  # drawer fronts stand 1 cm proud of the body: visible bands
        z = 0.08 + k * dh
        parts.append(_p("drawer", -w / 2 + 0.04, d, z, w / 2 - 0.04, d + 0.01, z + dh - 0.03))
    return parts


def _stool(rng):
    s, h = rng.uniform(0.32, 0.4), rng.uniform(0.45, 0.75)
    return [_p("seat", -s / 2, 0, h - 0.05, s / 2, s, h),
            _p("leg", -0.03, s / 2 - 0.03, 0, 0.03, s / 2 + 0.03, h - 0.05)]


def _towel(rng):
    w, z = rng.uniform(0.4, 0.7), rng.uniform(1.0, 1.3)
    return [_p("rail", -w / 2 - 0.05, 0, z, w / 2 + 0.05, 0.06, z + 0.03),
            _p("cloth", -w / 2, 0.04, z - rng.uniform(0.45, 0.6), w / 2, 0.07, z + 0.03)]


def _shower(rng):
    s = rng.uniform(0.8, 1.0)
    return [_p("tray", -s / 2, 0, 0, s / 2, s, 0.08),
            _p("glass", -s / 2, s - 0.02, 0.08, s / 2, s, 2.0),
            _p("glass", -s / 2, 0, 0.08, -s / 2 + 0.02, s - 0.02, 2.0),
            _p("head", -0.1, 0, 1.9, 0.1, 0.25, 1.95)]


def _fireplace(rng):
    w, h = rng.uniform(1.2, 1.6), rng.uniform(1.0, 1.2)
    return [_p("surround", -w / 2, 0, 0, -w / 2 + 0.3, 0.35, h),
            _p("surround", w / 2 - 0.3, 0, 0, w / 2, 0.35, h),
            _p("surround", -w / 2 + 0.3, 0, h - 0.3, w / 2 - 0.3, 0.35, h),
            _p("firebox", -w / 2 + 0.3, 0, 0, w / 2 - 0.3, 0.1, h - 0.3),
            _p("mantel", -w / 2 - 0.1, 0, h, w / 2 + 0.1, 0.45, h + 0.06)]


def _treadmill(rng):
    w, d = rng.uniform(0.7, 0.85), rng.uniform(1.6, 1.9)
    return [_p("deck", -w / 2, 0.25, 0, w / 2, d, 0.22),
            _p("upright", -w / 2, 0.2, 0, -w / 2 + 0.06, 0.3, 1.3),
            _p("upright", w / 2 - 0.06, 0.2, 0, w / 2, 0.3, 1.3),
            _p("console", -w / 2, 0.1, 1.3, w / 2, 0.45, 1.4)]


def _bench(rng):
    w = rng.uniform(1.0, 1.6)
    return [_p("seat", -w / 2, 0, 0.4, w / 2, 0.4, 0.47),
            _p("leg", -w / 2 + 0.05, 0, 0, -w / 2 + 0.12, 0.4, 0.4),
            _p("leg", w / 2 - 0.12, 0, 0, w / 2 - 0.05, 0.4, 0.4)]


def _clothes_rack(rng):
    w = rng.uniform(0.9, 1.4)
    parts = [_p("pole", -w / 2, 0.2, 0, -w / 2 + 0.04, 0.3, 1.6),
             _p("pole", w / 2 - 0.04, 0.2, 0, w / 2, 0.3, 1.6),
             _p("pole", -w / 2, 0.22, 1.6, w / 2, 0.28, 1.64)]
    n = int(rng.integers(2, 5))
    gw = (w - 0.1) / n
    for k in range(n):  # garments hanging from the bar
        u0 = -w / 2 + 0.05 + k * gw
        z0 = rng.uniform(0.7, 1.0)
        parts.append(_p("garment", u0 + 0.02, 0.1, z0, u0 + gw - 0.02, 0.4, 1.55))
    return parts


def turn(parts, k, du=0.0, dv=0.0):
    """Parts rotated by k quarter turns counter-clockwise about z, then shifted by (du, dv)."""
    c, s = ((1, 0), (0, 1), (-1, 0), (0, -1))[k % 4]
    out = []
    for name, lo, hi in parts:
        us, vs = np.array([lo[0], hi[0]]), np.array([lo[1], hi[1]])
        x, y = c * us[:, None] - s * vs[None, :], s * us[:, None] + c * vs[None, :]
        out.append((name, np.array([x.min() + du, y.min() + dv, lo[2]]),
                    np.array([x.max() + du, y.max() + dv, hi[2]])))
    return out


def _facing(parts, v_edge, toward):
    """A chair turned to face the +v (toward=+1) or -v (toward=-1) direction, its front 5 cm
    before v_edge: how chairs are set at tables and desks."""
    s = parts[0][2][1]  # seat depth
    return turn(parts, 0, 0, v_edge - 0.05 - s) if toward > 0 else \
        turn(parts, 2, 0, v_edge + 0.05 + s)


def _group_bed(rng):
    bed = _bed(rng)
    group = [("bed", bed)]
    if rng.random() < 0.5:  # a nightstand beside the headboard
        u = rng.choice([-1, 1]) * (bed[0][2][0] + 0.05 + 0.225)
        group.append(("cabinet", turn(_cabinet(rng, small=True), 0, u)))
    return group


def _group_bed_cushions(rng):
    """A bed with one to three cushions lying on its mattress towards the foot end, where they
    stay within the generator's reach rule (0.8 m from free floor) wherever the bed stands."""
    group = _group_bed(rng)
    mattress = group[0][1][2]  # ("mattress", lo, hi)
    w, v_foot, top = mattress[2][0] * 2, mattress[2][1], mattress[2][2]
    pitch = 0.47  # the largest cushion (0.45 m) and a gap: side by side, never overlapping
    n = min(int(rng.integers(1, 4)), int(w // pitch))
    for k in range(n):
        group.append(("cushion", _cushion(rng, (k - (n - 1) / 2) * pitch, v_foot - 0.45, top)))
    return group


def _group_desk(rng):
    desk = _desk(rng)
    d = desk[0][2][1]
    group = [("desk", desk)]
    if rng.random() < 0.85:
        group.append(("chair", _facing(_chair(rng), d, -1)))
    if rng.random() < 0.6:
        group.append(("tv_monitor", _monitor(rng, 0.76, d)))
    return group


def _group_dining(rng):
    table = _table(rng)
    w, d = table[0][2][0] * 2, table[0][2][1]
    group = [("table", table)]
    per_side = 2 if w >= 1.5 else 1
    for v_edge, toward in ((0.0, 1), (d, -1)) if rng.random() < 0.7 else ((0.0, 1),):
        for k in range(per_side):
            u = (k - (per_side - 1) / 2) * w / per_side
            group.append(("chair", turn(_facing(_chair(rng), v_edge, toward), 0, u)))
    return group


def _group_sofa(rng):
    sofa = _sofa(rng)
    group = [("sofa", sofa)]
    if rng.random() < 0.4:  # a coffee table in front of it
        group.append(("table", turn(_table(rng, low=True), 0, 0, sofa[1][2][1] + 0.4)))
    return group


def _group_sofa_cushions(rng):
    """A sofa with one or two cushions on the middle of its seat, between the arms: within the
    reach the generator asks of every object (0.8 m from free floor; one leaning on the back
    would lie beyond it on a deep sofa)."""
    group = _group_sofa(rng)
    base = group[0][1][1]  # ("base", lo, hi): the seat, between the arms
    seat, v_mid = base[2][0] * 2, 0.5 * (base[1][1] + base[2][1])
    for u in rng.choice([-0.3, 0.0, 0.3], int(rng.integers(1, 3)), replace=False):
        group.append(("cushion", _cushion(rng, u * seat, v_mid - 0.075, base[2][2])))
    return group


GROUPS = {
    "bed": _group_bed, "bed_cushions": _group_bed_cushions, "desk": _group_desk, "dining": _group_dining, "sofa": _group_sofa,
    "sofa_cushions": _group_sofa_cushions,
    "tv": lambda rng: [("tv_monitor", _tv(rng))],
    **{c: (lambda rng, c=c, f=f: [(c, f(rng))]) for c, f in (
        ("chair", _chair), ("plant", _plant), ("toilet", _toilet), ("cabinet", _cabinet),
        ("sink", _sink), ("bathtub", _bathtub), ("counter", _counter), ("shelf", _shelf),
        ("picture", _picture), ("chest_of_drawers", _chest), ("stool", _stool),
        ("towel", _towel), ("shower", _shower), ("fireplace", _fireplace),
        ("gym_equipment", _treadmill), ("seating", _bench), ("clothes", _clothes_rack))},
}

# The part builder of every base category (what an open-vocabulary name varies).
PART_BUILDERS = {
    "bed": _bed, "chair": _chair, "sofa": _sofa, "toilet": _toilet, "tv_monitor": _tv,
    "plant": _plant, "table": _table, "cabinet": _cabinet, "sink": _sink, "bathtub": _bathtub,
    "counter": _counter, "shelf": _shelf, "desk": _desk, "picture": _picture,
    "chest_of_drawers": _chest, "stool": _stool, "towel": _towel, "shower": _shower,
    "fireplace": _fireplace, "gym_equipment": _treadmill, "seating": _bench,
    "clothes": _clothes_rack,
}
MAX_PART_Z = 2.4  # m: a scaled-up part stops below the 2.5 m ceiling


def scaled(parts, scale):
    """Parts scaled by (su, sv, sz): u about 0, v from the wall (v = 0), z from their lowest
    point, so a wall-mounted picture grows up from where it hangs; tops clipped to MAX_PART_Z."""
    s = np.asarray(scale, float)
    z0 = min(lo[2] for _, lo, _ in parts)
    out = []
    for name, lo, hi in parts:
        z_lo, z_hi = np.minimum(z0 + (np.array([lo[2], hi[2]]) - z0) * s[2], MAX_PART_Z)
        lo, hi = lo * s, hi * s
        lo[2], hi[2] = min(z_lo, z_hi - 0.01), z_hi  # a part pressed against the cap keeps 1 cm
        out.append((name, lo, hi))
    return out


def _vocabulary_groups():
    """GROUPS and PART_RGB entries of the open-vocabulary names (``sims.vocabulary``)."""
    groups, rgb = {}, {}
    for name, entry in vocabulary.NAMES.items():
        make = PART_BUILDERS[entry.base]
        groups[name] = lambda rng, n=name, f=make, e=entry: [(n, scaled(f(rng), e.scale))]
        rgb[name] = PART_RGB[entry.base] | {p: tuple(c) for p, c in entry.rgb.items()}
    return groups, rgb


_VOCAB_GROUPS, _VOCAB_RGB = _vocabulary_groups()
GROUPS |= _VOCAB_GROUPS
PART_RGB |= _VOCAB_RGB


def group_categories(group: str, samples: int = 32) -> set[str]:
    """The categories a group can yield (optional members included), found by sampling it."""
    rng = np.random.default_rng(0)
    return {c for _ in range(samples) for c, _ in GROUPS[group](rng)}
