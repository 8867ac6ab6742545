"""Procedural houses: rooms by recursive rectangle splitting, walls with doors, furnished rooms.

Layout conventions (on top of ``sims/house.py``):
- ``bounds`` = [0, 0, W, D] is the outer face of the outer walls (W, D <= 14 m).
- ``room_rect`` is the room's cell between wall centre lines; rooms tile
  [t/2, t/2, W - t/2, D - t/2] (t = wall thickness). The free floor of a room is its rect shrunk
  by t/2 on every side (its "interior").
- Every wall a room sees is its own half-thickness slab coloured by its room type (the full
  thickness on the outer walls), so the two faces of an interior wall can differ in colour.
- Doors are gaps in both slabs with a lintel box from 2.0 m up to the ceiling.
- Objects are furniture groups from ``sims/furniture.py`` (``GROUPS``, re-exported here), drawn
  per room from the split's room priors (``sims/splits``) and placed against a wall or
  free-standing so that the room stays navigable.

Everything is drawn from ``np.random.default_rng((seed, attempt))``: same seed, same house.
"""
from __future__ import annotations

import concurrent.futures
import multiprocessing
import os

import numpy as np

from sims.furniture import COLOURED_PARTS, GROUPS, PAINT_PROBABILITY, PART_RGB, turn
from sims.house import CATEGORIES, COLOURS, ROOM_TYPES, House, HouseSpec, empty_house
from sims.splits import Split, load_split
from sims.textures import TEXTURES

AGENT_CLEAR = 0.2  # m: agent radius 0.18 plus a margin, for the navigability check
DOOR_CLEAR = 0.7  # m: objects stay this far from door openings
DOOR_END_GAP = 0.3  # m: doors keep this far from wall ends (junctions)
MIN_ROOM = 2.4  # m: shortest side of a room (hallways excepted)
LINTEL_Z = 2.0  # m
SLAB = 0.025  # m: half thickness of floor and ceiling boxes
NAV_RES = 0.1  # m: cell size of the per-room navigability check

# Floor and wall colours per room type (same order as ROOM_TYPES), chosen so that each room
# type is recognisable from its floor alone.
ROOM_COLOURS = {
    "bedroom": ((0.62, 0.48, 0.56), (0.86, 0.78, 0.86)),
    "bathroom": ((0.78, 0.88, 0.93), (0.92, 0.96, 0.98)),
    "kitchen": ((0.55, 0.56, 0.52), (0.96, 0.92, 0.78)),
    "living_room": ((0.66, 0.49, 0.30), (0.93, 0.87, 0.76)),
    "dining_room": ((0.42, 0.27, 0.17), (0.86, 0.73, 0.62)),
    "office": ((0.36, 0.42, 0.55), (0.78, 0.85, 0.78)),
    "hallway": ((0.72, 0.70, 0.64), (0.90, 0.90, 0.88)),
}
TRIM_RGB = (0.97, 0.97, 0.95)  # lintels and ceiling
# Floor and wall textures per room type (names from sims/textures.py): the surface cues a person
# (or a VLM) reads a room type from, besides its furniture.
ROOM_TEXTURES = {
    "bedroom": ("planks", "stripes"),
    "bathroom": ("tiles", "tiles"),
    "kitchen": ("tiles", "plain"),
    "living_room": ("planks", "plain"),
    "dining_room": ("planks", "stripes"),
    "office": ("carpet", "plain"),
    "hallway": ("carpet", "plain"),
}



# ----------------------------------------------------------------------------- layout

def _split_rooms(rng, w, d, t, n_rooms):
    """Recursive splitting of the centre-line rectangle into rooms.

    Returns a list of ([x0, y0, x1, y1], is_hallway); fewer than ``n_rooms`` when no room can
    be split any more.
    """
    rects = [([t / 2, t / 2, w - t / 2, d - t / 2], False)]
    short = min(w, d) - t
    if n_rooms >= 5 and short >= 2 * MIN_ROOM + 1.5 and rng.random() < 0.35:
        # A corridor along the long axis through the middle, rooms on both sides.
        ax = 1 if w >= d else 0  # split coordinate axis (1: corridor parallel to x)
        lo, hi = rects[0][0][ax], rects[0][0][ax + 2]
        width = rng.uniform(1.3, min(1.7, short - 2 * MIN_ROOM))  # leaves MIN_ROOM both sides
        c0 = rng.uniform(lo + MIN_ROOM, hi - MIN_ROOM - width)
        r = rects.pop()[0]
        for a, b, hall in ((lo, c0, False), (c0, c0 + width, True), (c0 + width, hi, False)):
            cell = list(r)
            cell[ax], cell[ax + 2] = a, b
            rects.append((cell, hall))
    while len(rects) < n_rooms:
        sizes = [(r[2] - r[0], r[3] - r[1]) for r, hall in rects]
        cands = [i for i, (sx, sy) in enumerate(sizes)
                 if not rects[i][1] and max(sx, sy) >= 2 * MIN_ROOM]
        if not cands:
            break
        i = max(cands, key=lambda j: sizes[j][0] * sizes[j][1])
        sx, sy = sizes[i]
        can = [ax for ax, s in ((0, sx), (1, sy)) if s >= 2 * MIN_ROOM]
        long_ax = 0 if sx >= sy else 1
        # Mostly cut across the long side (rooms stay compact), sometimes along it.
        ax = (long_ax if rng.random() < 0.8 else 1 - long_ax) if len(can) == 2 else can[0]
        r = rects.pop(i)[0]
        length = r[ax + 2] - r[ax]
        c = r[ax] + np.clip(rng.uniform(0.35, 0.65) * length, MIN_ROOM, length - MIN_ROOM)
        a, b = list(r), list(r)
        a[ax + 2], b[ax] = c, c
        rects += [(a, False), (b, False)]
    return rects


def _shared_edges(rects):
    """Wall lines two rooms share: (i, j, ax, c, lo, hi); the wall is x = c (ax 0) or y = c."""
    edges = []
    for i in range(len(rects)):
        for j in range(i + 1, len(rects)):
            a, b = rects[i], rects[j]
            for ax in (0, 1):
                if abs(a[ax + 2] - b[ax]) < 1e-6:
                    c = a[ax + 2]
                elif abs(b[ax + 2] - a[ax]) < 1e-6:
                    c = a[ax]
                else:
                    continue
                o = 1 - ax
                lo, hi = max(a[o], b[o]), min(a[o + 2], b[o + 2])
                if hi > lo:
                    edges.append((i, j, ax, c, lo, hi))
    return edges


def _place_doors(rng, rects, t):
    """Doors on a random spanning tree of the room adjacency plus a few extra ones.

    Returns (doors, connected); a door is (i, j, ax, c, a, b): the gap [a, b] in wall x = c
    (ax 0) or y = c (ax 1) between rooms i and j.
    """
    end = DOOR_END_GAP + t / 2  # from the junction's centre line to the door's edge
    edges = [e for e in _shared_edges(rects) if e[5] - e[4] >= 1.1 + 2 * end]
    parent = list(range(len(rects)))

    def root(k):
        while parent[k] != k:
            k = parent[k]
        return k

    doors = []
    for e in (edges[k] for k in rng.permutation(len(edges))):
        i, j, ax, c, lo, hi = e
        tree = root(i) != root(j)
        if tree or rng.random() < 0.25:
            parent[root(i)] = root(j)
            width = rng.uniform(0.9, 1.1)
            mid = rng.uniform(lo + end + width / 2, hi - end - width / 2)
            doors.append((i, j, ax, c, mid - width / 2, mid + width / 2))
    return doors, len({root(k) for k in range(len(rects))}) == 1


def _room_types(rng, rects, halls):
    """ROOM_TYPES index per room: the corridor or else one narrow room is a hallway, the largest
    room is the living room, the smallest a bathroom, then a bedroom, often one kitchen."""
    n = len(rects)
    size = [(r[2] - r[0], r[3] - r[1]) for r in rects]
    types = ["hallway" if h else None for h in halls]
    for i, (sx, sy) in enumerate(size):
        narrow = max(sx, sy) >= 2.3 * min(sx, sy) and min(sx, sy) <= 2.8
        if narrow and "hallway" not in types and types.count(None) > 3 and rng.random() < 0.5:
            types[i] = "hallway"
    rest = sorted((i for i in range(n) if types[i] is None),
                  key=lambda i: -size[i][0] * size[i][1])
    types[rest[0]], types[rest[-1]] = "living_room", "bathroom"
    middle = [rest[k] for k in rng.permutation(len(rest) - 2) + 1]
    pool = ("bedroom", "office", "dining_room", "bathroom", "kitchen")
    for k, i in enumerate(middle):
        if k == 0:
            types[i] = "bedroom"
        elif k == 1 and rng.random() < 0.85:
            types[i] = "kitchen"
        else:
            p = np.array([0.4, 0.2, 0.2, 0.1, 0.0 if "kitchen" in types else 0.3])
            types[i] = pool[rng.choice(len(pool), p=p / p.sum())]
    return [ROOM_TYPES.index(x) for x in types]


def _cut(lo, hi, gaps):
    """The parts of [lo, hi] outside the sorted gaps [(a, b), ...]."""
    parts, start = [], lo
    for a, b in sorted(gaps):
        parts.append((start, a))
        start = b
    parts.append((start, hi))
    return [(a, b) for a, b in parts if b - a > 1e-3]


def _structure(rng, rects, types, doors, w, d, spec):
    """Floor, ceiling, wall slabs and lintels as boxes (lo (3,), hi (3,), rgb (3,), texture id)."""
    h, top = spec.wall_thickness / 2, spec.wall_height
    boxes = [((0.0, 0.0, top), (w, d, top + 2 * SLAB), TRIM_RGB, 0)]
    for i, (x0, y0, x1, y1) in enumerate(rects):
        room = ROOM_TYPES[types[i]]
        floor_rgb, wall_rgb = (np.clip(np.array(c) + rng.normal(0, 0.02, 3), 0, 1)
                               for c in ROOM_COLOURS[room])
        floor_tex, wall_tex = (TEXTURES.index(t) for t in ROOM_TEXTURES[room])
        boxes.append(((x0, y0, -2 * SLAB), (x1, y1, 0.0), floor_rgb, floor_tex))
        # Outer walls: this room's slab takes the full thickness, outwards to the bounds.
        ox0, oy0 = h * (abs(x0 - h) < 1e-6), h * (abs(y0 - h) < 1e-6)
        ox1, oy1 = h * (abs(x1 - (w - h)) < 1e-6), h * (abs(y1 - (d - h)) < 1e-6)
        sides = (  # (wall axis, line coordinate, slab [lo, hi] across, span [lo, hi] along)
            (1, y0, (y0 - oy0, y0 + h), (x0 - ox0, x1 + ox1)),
            (0, x1, (x1 - h, x1 + ox1), (y0 + h, y1 - h)),
            (1, y1, (y1 - h, y1 + oy1), (x0 - ox0, x1 + ox1)),
            (0, x0, (x0 - ox0, x0 + h), (y0 + h, y1 - h)),
        )
        for ax, c, (s0, s1), (lo, hi) in sides:
            gaps = [(a, b) for di, dj, dax, dc, a, b in doors
                    if i in (di, dj) and dax == ax and abs(dc - c) < 1e-6]
            for a, b in _cut(lo, hi, gaps):
                lo3, hi3 = ((s0, a, 0.0), (s1, b, top)) if ax == 0 else ((a, s0, 0.0), (b, s1, top))
                boxes.append((lo3, hi3, wall_rgb, wall_tex))
    for _, _, ax, c, a, b in doors:
        lo3, hi3 = ((c - h, a, LINTEL_Z), (c + h, b, top)) if ax == 0 else \
            ((a, c - h, LINTEL_Z), (b, c + h, top))
        boxes.append((lo3, hi3, TRIM_RGB, 0))
    return boxes


# ----------------------------------------------------------------------------- placement

def _rect_gap(a, b):
    """Euclidean gap between 2-D rectangles [x0, y0, x1, y1] (0 when they touch or overlap)."""
    dx = max(a[0] - b[2], b[0] - a[2], 0.0)
    dy = max(a[1] - b[3], b[1] - a[3], 0.0)
    return float(np.hypot(dx, dy))


def _footprint(parts):
    """[x0, y0, x1, y1] of a part list."""
    lo = np.min([lo for _, lo, _ in parts], axis=0)
    hi = np.max([hi for _, _, hi in parts], axis=0)
    return np.array([lo[0], lo[1], hi[0], hi[1]])


def _navigable(interior, fps, door_pts):
    """Whether an agent can still use the room: all doors connected, most of the free floor
    reachable, and every object reachable to within 0.8 m.

    Args:
      interior: [x0, y0, x1, y1] free floor of the room; fps: (N, 4) object footprints;
      door_pts: (M, 2) points 0.3 m inside the room in front of each door.
    """
    xs = np.arange(interior[0] + NAV_RES / 2, interior[2], NAV_RES)
    ys = np.arange(interior[1] + NAV_RES / 2, interior[3], NAV_RES)
    px, py = np.meshgrid(xs, ys)
    free = np.minimum(np.minimum(px - interior[0], interior[2] - px),
                      np.minimum(py - interior[1], interior[3] - py)) >= AGENT_CLEAR
    dist = [np.hypot(np.maximum(np.maximum(f[0] - px, px - f[2]), 0),
                     np.maximum(np.maximum(f[1] - py, py - f[3]), 0)) for f in fps]
    for dd in dist:
        free &= dd >= AGENT_CLEAR
    seeds = [(int((y - ys[0]) / NAV_RES + 0.5), int((x - xs[0]) / NAV_RES + 0.5))
             for x, y in door_pts]
    if not all(free[s] for s in seeds):
        return False
    reach = np.zeros_like(free)
    reach[seeds[0]] = True
    while True:  # 4-connected flood fill by repeated dilation
        grown = reach.copy()
        grown[1:] |= reach[:-1]
        grown[:-1] |= reach[1:]
        grown[:, 1:] |= reach[:, :-1]
        grown[:, :-1] |= reach[:, 1:]
        grown &= free
        if (grown == reach).all():
            break
        reach = grown
    return (all(reach[s] for s in seeds) and reach.sum() >= 0.75 * free.sum()
            and all((dd[reach] <= 0.8).any() for dd in dist))


def _try_group(rng, group, mode, interior, placed, door_rects, door_pts, tries=24):
    """Samples a pose for a furniture group in one room, or None.

    A "wall" group backs onto one of the four walls (rotation k faces it into the room), a
    "free" group stands at least 0.75 m from every wall. The group must clear the placed
    footprints by 5 cm and the door openings by DOOR_CLEAR, and leave the room navigable.
    """
    ix0, iy0, ix1, iy1 = interior
    # Tries turn and shift the members' footprints only; the parts follow once a pose passes.
    members = np.array([_footprint(p) for _, p in group])
    for _ in range(tries):
        k = int(rng.integers(4))
        fr = _turn_rects(members, k)
        f = (fr[:, 0].min(), fr[:, 1].min(), fr[:, 2].max(), fr[:, 3].max())
        gw, gd = f[2] - f[0], f[3] - f[1]
        pad = 0.01 if mode == "wall" else 0.75
        x_rng, y_rng = (ix0 + pad, ix1 - gw - pad), (iy0 + pad, iy1 - gd - pad)
        if x_rng[1] < x_rng[0] or y_rng[1] < y_rng[0]:
            continue
        snap = rng.random() < 0.3  # into a corner
        x, y = (rng.choice(x_rng) if snap else rng.uniform(*x_rng),
                rng.choice(y_rng) if snap else rng.uniform(*y_rng))
        if mode == "wall":  # object frame's v = 0 side flush with wall k's face
            x, y = ((x, y_rng[0]), (x_rng[1], y), (x, y_rng[1]), (x_rng[0], y))[k]
        du, dv = x - f[0], y - f[1]
        fps = list(fr + np.array([du, dv, du, dv]))
        if any(_rect_gap(a, b) < 0.05 for a in fps for b in placed):
            continue
        if any(_rect_gap(a, r) < DOOR_CLEAR for a in fps for r in door_rects):
            continue
        if _navigable(interior, np.array(list(placed) + fps), door_pts):
            return [(c, turn(turn(p, k), 0, du, dv)) for c, p in group]
    return None


def _turn_rects(rects, k):
    """(N, 4) footprints [x0, y0, x1, y1] turned by k quarter turns, as ``turn`` turns parts
    (the same signed permutation of coordinates, so the results are equal bit for bit)."""
    c, s = ((1, 0), (0, 1), (-1, 0), (0, -1))[k % 4]
    us, vs = rects[:, [0, 2]], rects[:, [1, 3]]
    x = c * us[:, :, None] - s * vs[:, None, :]
    y = s * us[:, :, None] + c * vs[:, None, :]
    return np.stack([x.min((1, 2)), y.min((1, 2)), x.max((1, 2)), y.max((1, 2))], axis=1)


def _door_geometry(i, rect, doors, t):
    """Door opening rectangles (M, 4) of room i and the points 0.3 m in front of them (M, 2)."""
    rects, pts = [], []
    centre = ((rect[0] + rect[2]) / 2, (rect[1] + rect[3]) / 2)
    for di, dj, ax, c, a, b in doors:
        if i not in (di, dj):
            continue
        inward = np.sign(centre[ax] - c) * (t / 2 + 0.3)
        mid = (a + b) / 2
        rects.append((c - t / 2, a, c + t / 2, b) if ax == 0 else (a, c - t / 2, b, c + t / 2))
        pts.append((c + inward, mid) if ax == 0 else (mid, c + inward))
    return rects, np.array(pts)


def _furnish(rng, spec, priors, rects, types, doors, n_boxes, absent=frozenset()):
    """Objects by the split's room priors: [(category, room, parts in world frame)].

    Every room's first-priority group is tried before any room's second, so the box and object
    capacities (whichever fills first) cut clutter, not beds and toilets. Members of a category
    in ``absent`` are dropped from their groups (a desk keeps its chair without its monitor).
    """
    t = spec.wall_thickness
    jobs = [(rank, i, name, p, mode) for i, ty in enumerate(types)
            for rank, (name, p, mode) in enumerate(priors[ROOM_TYPES[ty]])]
    placed = [[] for _ in rects]
    objects = []
    for _, i, name, p, mode in sorted(jobs, key=lambda j: j[:2]):
        if rng.random() >= p:
            continue
        group = [(c, parts) for c, parts in GROUPS[name](rng) if c not in absent]
        if not group:
            continue
        if (len(objects) + len(group) > spec.max_objects
                or n_boxes + sum(len(parts) for _, parts in group) > spec.max_boxes):
            continue
        r = rects[i]
        interior = (r[0] + t / 2, r[1] + t / 2, r[2] - t / 2, r[3] - t / 2)
        door_rects, door_pts = _door_geometry(i, r, doors, t)
        g = _try_group(rng, group, mode, interior, placed[i], door_rects, door_pts)
        if g is None:
            continue
        placed[i] += [_footprint(parts) for _, parts in g]
        objects += [(c, i, parts) for c, parts in g]
        n_boxes += sum(len(parts) for _, parts in g)
    return objects


def _pack(rng, spec, structure, objects, rects, types, bounds):
    """Fills the fixed-capacity House arrays; object colours get a small per-object jitter."""
    f = empty_house(spec)
    boxes = [(lo, hi, rgb, 0, tex) for lo, hi, rgb, tex in structure]
    for k, (cat, room, parts) in enumerate(objects):
        jitter = rng.normal(0, 0.04, 3)
        rgb = dict(PART_RGB[cat])
        if cat in COLOURED_PARTS and rng.random() < PAINT_PROBABILITY:
            f["obj_colour"][k] = rng.integers(len(COLOURS))
            # a little darker part by part, so a painted sofa's arms still read as separate
            rgb |= {name: np.array(COLOURS[f["obj_colour"][k]][1]) * (1.0 - 0.08 * i)
                    for i, name in enumerate(COLOURED_PARTS[cat])}
        boxes += [(lo, hi, np.clip(np.array(rgb[name]) + jitter, 0, 1), k + 1, 0)
                  for name, lo, hi in parts]
        lo = np.min([p[1] for p in parts], axis=0)
        hi = np.max([p[2] for p in parts], axis=0)
        f["obj_category"][k], f["obj_room"][k] = CATEGORIES.index(cat), room
        f["obj_aabb"][k], f["obj_valid"][k] = np.concatenate([lo, hi]), True
    if len(boxes) > spec.max_boxes or len(rects) > spec.max_rooms:
        raise ValueError(f"house needs {len(boxes)} boxes and {len(rects)} rooms; spec {spec}")
    for g, (lo, hi, rgb, inst, tex) in enumerate(boxes):
        lo, hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
        f["box_pos"][g], f["box_half"][g] = (lo + hi) / 2, (hi - lo) / 2
        f["box_rgba"][g] = (*rgb, 1.0)
        f["box_inst"][g], f["box_valid"][g], f["box_tex"][g] = inst, True, tex
    f["room_rect"][: len(rects)] = rects
    f["room_type"][: len(rects)] = types
    f["room_valid"][: len(rects)] = True
    f["bounds"][:] = bounds
    return House(**f)


# ----------------------------------------------------------------------------- public

def _attempt(rng, spec, definition: Split):
    """One try at a house; None when this draw breaks a rule (then the next draw is used)."""
    lay = definition.layout
    w, d = rng.uniform(*lay.width_m), rng.uniform(*lay.depth_m)
    if rng.random() < 0.5:
        w, d = d, w
    n_rooms = int(np.clip(round(w * d / lay.m2_per_room + rng.uniform(-1, 1)), lay.rooms[0],
                          min(lay.rooms[1], spec.max_rooms)))
    split = _split_rooms(rng, w, d, spec.wall_thickness, n_rooms)
    if len(split) < 4:
        return None
    rects = [r for r, _ in split]
    doors, connected = _place_doors(rng, rects, spec.wall_thickness)
    if not connected:
        return None
    types = _room_types(rng, rects, [h for _, h in split])
    structure = _structure(rng, rects, types, doors, w, d, spec)
    absent = frozenset(c for c, p in sorted(definition.house_presence.items())
                       if rng.random() >= p)
    objects = _furnish(rng, spec, definition.room_priors, rects, types, doors, len(structure),
                       absent)
    goals = {c for c, _, _ in objects} & set(definition.goal_categories)
    if len(goals) < definition.min_goal_categories:
        return None
    return _pack(rng, spec, structure, objects, rects, types, (0.0, 0.0, w, d))


def generate_house(seed: int, spec: HouseSpec | None = None, split: str = "hm3d-like") -> House:
    """A procedural house, fully determined by ``seed`` and the split's definition (NumPy arrays
    of ``spec``'s capacities; None: the split's ``layout.spec``).

    Size and room count from the split's layout (hm3d-like: 5-9 rooms in 9-14 m by 7.5-11 m),
    every room reachable through doors, furnished from the split's room priors, with at least
    its ``min_goal_categories`` distinct goal categories.
    """
    definition = load_split(split)
    spec = spec or definition.layout.spec
    if spec.max_rooms < 4:
        raise ValueError("generate_house needs spec.max_rooms >= 4")
    for attempt in range(200):
        house = _attempt(np.random.default_rng((seed, attempt)), spec, definition)
        if house is not None:
            return house
    raise RuntimeError(f"no valid house for seed {seed} with {spec}")


def _generate_one(args) -> House:
    return generate_house(*args)


CGROUP_CPU_MAX = "/sys/fs/cgroup/cpu.max"  # cgroup v2: "QUOTA PERIOD" (µs) or "max PERIOD"


def usable_cpus() -> int:
    """CPUs this process may run on: its affinity mask, capped by a cgroup v2 CPU quota (a
    container's ``--cpus``). ``os.cpu_count()`` counts the host's CPUs, so in a container it
    may start many more workers than there are CPUs to run them."""
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    try:
        with open(CGROUP_CPU_MAX) as f:
            quota, period = f.read().split()[:2]
        if quota != "max":
            n = min(n, max(1, -(-int(quota) // int(period))))
    except (OSError, ValueError):
        pass  # no cgroup v2 quota
    return n


def generate_houses(seeds, spec: HouseSpec | None = None, split: str = "hm3d-like",
                    workers: int | None = None) -> list[House]:
    """``[generate_house(s, spec, split) for s in seeds]``, in worker processes for large lists.

    A house takes ~20 ms of Python, so 4,096 of them would idle a GPU for over a minute; each
    house depends on its seed only, so the result is the same with any number of workers.
    workers: processes (None: one per usable CPU, at most one per 32 houses, since a worker's
    start imports the package, ~1 s; lists under 256 houses stay in this process).
    """
    jobs = [(int(s), spec, split) for s in seeds]
    workers = workers or max(1, min(usable_cpus(), len(jobs) // 32))
    if len(jobs) < 256 or workers == 1:
        return [_generate_one(j) for j in jobs]
    # spawn, not fork: the parent usually has JAX's threads running
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        return list(pool.map(_generate_one, jobs, chunksize=max(len(jobs) // (4 * workers), 1)))


def toy_house(spec: HouseSpec = HouseSpec()) -> House:
    """A hand-made 6 m x 4 m house for tests: a bedroom (x < 3 m) with a chair against its south
    wall at x = 1.5 m and a living room with a plant in its north-east corner, joined by a 1 m door
    at x = 3 m, y in [1.5, 2.5]."""
    rng = np.random.default_rng(0)
    t = spec.wall_thickness
    w, d = 6.0, 4.0
    rects = [[t / 2, t / 2, 3.0, d - t / 2], [3.0, t / 2, w - t / 2, d - t / 2]]
    types = [ROOM_TYPES.index("bedroom"), ROOM_TYPES.index("living_room")]
    doors = [(0, 1, 0, 3.0, 1.5, 2.5)]
    structure = _structure(rng, rects, types, doors, w, d, spec)
    chair = turn(GROUPS["chair"](rng)[0][1], 0, 1.5, t)  # back to the south wall's face at y = t
    plant = GROUPS["plant"](rng)[0][1]
    pf = _footprint(plant)
    plant = turn(plant, 2, w - t - pf[2] - 0.05, d - t)  # rotated to face south, in the corner
    objects = [("chair", 0, chair), ("plant", 1, plant)]
    return _pack(rng, spec, structure, objects, rects, types, (0.0, 0.0, w, d))
