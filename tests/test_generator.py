"""Procedural houses: determinism, capacities, layout rules, furniture rules, navigability."""
import dataclasses
import os

import numpy as np
import pytest
from scipy import ndimage

from sims.generator import generate_house, toy_house
from sims.house import (CATEGORIES, GOAL_CATEGORIES, PARK_Z, ROOM_TYPES, House, HouseSpec,
                        box_bounds)
from sims.splits import load_split

LAYOUT = load_split("hm3d-like").layout
SPEC = LAYOUT.spec  # what generate_house(seed) fills
SEEDS = range(12)


@pytest.fixture(scope="module")
def houses():
    return [generate_house(s) for s in SEEDS]


def _objects(h):
    return np.flatnonzero(h.obj_valid)


def test_same_seed_same_house_and_seeds_differ():
    a, b, c = generate_house(7), generate_house(7), generate_house(8)
    for f in dataclasses.fields(House):
        np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name))
    assert not np.array_equal(a.box_pos, c.box_pos)


def test_shapes_dtypes_and_capacities(houses):
    g, r, o = SPEC.max_boxes, SPEC.max_rooms, SPEC.max_objects
    shapes = dict(box_pos=(g, 3), box_half=(g, 3), box_rgba=(g, 4), box_inst=(g,), box_valid=(g,),
                  room_rect=(r, 4), room_type=(r,), room_valid=(r,), obj_category=(o,),
                  obj_room=(o,), obj_aabb=(o, 6), obj_valid=(o,), obj_colour=(o,), bounds=(4,))
    for h in houses:
        for name, shape in shapes.items():
            x = getattr(h, name)
            assert x.shape == shape, name
            kind = {"valid": np.bool_, "inst": np.int32, "type": np.int32, "category": np.int32,
                    "room": np.int32, "colour": np.int32}.get(name.split("_")[-1], np.float32)
            assert x.dtype == kind, name
        # Unused slots are parked far below the floor.
        assert np.all(h.box_pos[~h.box_valid, 2] == PARK_Z)


def test_small_capacities_are_respected():
    spec = HouseSpec(max_boxes=90, max_objects=6)
    for seed in range(4):
        h = generate_house(seed, spec)
        assert h.box_pos.shape == (90, 3) and h.obj_valid.shape == (6,)
        assert h.obj_valid.sum() <= 6 and h.box_valid.sum() <= 90


def test_rooms_tile_the_house(houses):
    t = SPEC.wall_thickness
    for h in houses:
        n = h.room_valid.sum()
        assert LAYOUT.rooms[0] <= n <= LAYOUT.rooms[1] and h.room_valid[:n].all()
        types = [ROOM_TYPES[k] for k in h.room_type[:n]]
        assert "bedroom" in types and "bathroom" in types
        x0, y0, x1, y1 = h.bounds
        sides = sorted([x1 - x0, y1 - y0])
        lo = sorted([LAYOUT.width_m[0], LAYOUT.depth_m[0]])
        hi = sorted([LAYOUT.width_m[1], LAYOUT.depth_m[1]])
        assert x0 == 0 and y0 == 0 and lo[0] <= sides[0] and sides[1] <= hi[1]
        assert max(sides) <= LAYOUT.grid_cells * 0.1  # the split's navigation grid holds it
        rects = h.room_rect[:n]
        area = np.prod(rects[:, 2:] - rects[:, :2], axis=1).sum()
        np.testing.assert_allclose(area, (x1 - t) * (y1 - t), rtol=1e-4)


def test_objects_lie_inside_their_rooms(houses):
    for h in houses:
        for k in _objects(h):
            a, r = h.obj_aabb[k], h.room_rect[h.obj_room[k]]
            assert h.room_valid[h.obj_room[k]]
            assert a[0] >= r[0] and a[1] >= r[1] and a[3] <= r[2] and a[4] <= r[3]
            assert a[2] >= 0 and a[5] <= SPEC.wall_height


def test_object_boxes_and_aabbs_agree(houses):
    for h in houses:
        lo, hi = box_bounds(h)
        assert set(h.box_inst[h.box_valid & (h.box_inst > 0)]) == set(_objects(h) + 1)
        for k in _objects(h):
            mine = h.box_valid & (h.box_inst == k + 1)
            # silhouettes are built from several boxes; a cushion is one pad
            assert mine.sum() >= (1 if CATEGORIES[h.obj_category[k]] == "cushion" else 2)
            union = np.concatenate([lo[mine].min(0), hi[mine].max(0)])
            np.testing.assert_allclose(h.obj_aabb[k], union, atol=1e-5)


def test_objects_do_not_overlap(houses):
    """Boxes around objects are disjoint, but for a cushion on a sofa or a bed: within its
    footprint, on its seat or mattress."""
    for h in houses:
        idx = _objects(h)
        a = h.obj_aabb[idx]
        lo, hi = a[:, :3], a[:, 3:]
        inter = np.clip(np.minimum(hi[:, None], hi[None]) - np.maximum(lo[:, None], lo[None]),
                        0, None).prod(-1)
        np.fill_diagonal(inter, 0)
        cats = [CATEGORIES[c] for c in h.obj_category[idx]]
        for i, j in zip(*np.nonzero(inter >= 1e-6)):
            pair = sorted((cats[i], cats[j]))
            assert pair in (["cushion", "sofa"], ["bed", "cushion"]), pair
            inner, outer = (i, j) if cats[i] == "cushion" else (j, i)
            assert (lo[inner, :2] >= lo[outer, :2] - 1e-6).all()
            assert (hi[inner, :2] <= hi[outer, :2] + 1e-6).all()
            assert lo[inner, 2] > lo[outer, 2] + 0.1  # on the seat, not on the floor


def test_goal_categories_and_room_priors(houses):
    toilet_rooms = set()
    for h in houses:
        cats = {CATEGORIES[c] for c in h.obj_category[_objects(h)]}
        assert len(cats & set(GOAL_CATEGORIES)) >= 3
        for k in _objects(h):
            room = ROOM_TYPES[h.room_type[h.obj_room[k]]]
            cat = CATEGORIES[h.obj_category[k]]
            if cat in ("toilet", "bathtub"):
                toilet_rooms.add(room)
            if cat == "bed":
                assert room == "bedroom"
    assert toilet_rooms == {"bathroom"}


def test_plants_appear_in_several_room_types(houses):
    rooms = set()
    for h in houses + [generate_house(s) for s in range(100, 112)]:
        for k in _objects(h):
            if CATEGORIES[h.obj_category[k]] == "plant":
                rooms.add(h.room_type[h.obj_room[k]])
    assert len(rooms) >= 3


def _free_cells(h, res=0.05, radius=0.18):
    """Cells of a 16 m grid where the agent's disc clears every box in its height band."""
    lo, hi = box_bounds(h)
    solid = h.box_valid & (lo[:, 2] < 0.88) & (hi[:, 2] > 0.05)
    c = (np.arange(int(16 / res)) + 0.5) * res
    px, py = np.meshgrid(c, c)
    free = np.ones(px.shape, bool)
    for a, b in zip(lo[solid], hi[solid]):
        dx = np.maximum(np.maximum(a[0] - px, px - b[0]), 0)
        dy = np.maximum(np.maximum(a[1] - py, py - b[1]), 0)
        free &= np.hypot(dx, dy) > radius
    inside = (px < h.bounds[2]) & (py < h.bounds[3])
    return free & inside, px, py


def test_every_room_and_goal_object_is_reachable(houses):
    for h in houses[:6]:
        free, px, py = _free_cells(h)
        labels, _ = ndimage.label(free)
        main = labels == np.argmax(np.bincount(labels[free]))
        for r in h.room_rect[h.room_valid]:
            assert (main & (px > r[0]) & (px < r[2]) & (py > r[1]) & (py < r[3])).any()
        for k in _objects(h):
            if CATEGORIES[h.obj_category[k]] in GOAL_CATEGORIES:
                a = h.obj_aabb[k]
                dx = np.maximum(np.maximum(a[0] - px, px - a[3]), 0)
                dy = np.maximum(np.maximum(a[1] - py, py - a[4]), 0)
                assert (main & (np.hypot(dx, dy) < 1.0)).any()


def test_toy_house():
    h = toy_house()
    assert h.room_valid.sum() == 2 and h.obj_valid.sum() == 2
    assert [CATEGORIES[c] for c in h.obj_category[:2]] == ["chair", "plant"]
    lo, hi = box_bounds(h)

    def solid(p):
        return bool((h.box_valid & np.all((lo <= p) & (p <= hi), axis=1)).any())

    assert not solid(np.array([3.0, 2.0, 1.0]))  # the door
    assert solid(np.array([3.0, 1.0, 1.0])) and solid(np.array([3.0, 3.0, 1.0]))
    assert solid(np.array([3.0, 2.0, 2.2]))  # its lintel
    free, px, py = _free_cells(h)
    labels, n = ndimage.label(free)
    assert n == 1


def test_corridor_fits_the_narrowest_house_that_gets_one():
    """A house just wide enough for a corridor (short side 2 MIN_ROOM + 1.5 m) once drew a
    corridor up to 1.7 m wide and crashed; every split must still leave MIN_ROOM on both sides."""
    from sims.generator import MIN_ROOM, _split_rooms
    t = SPEC.wall_thickness
    short = 2 * MIN_ROOM + 1.5 + t
    corridors = 0
    for seed in range(200):
        rects = _split_rooms(np.random.default_rng(seed), 12.0, short, t, 6)
        for (x0, y0, x1, y1), hall in rects:
            assert min(x1 - x0, y1 - y0) >= (1.3 if hall else MIN_ROOM) - 1e-9
            corridors += hall
    assert corridors > 20  # the corridor branch really ran


@pytest.mark.parametrize("text, want", [("max 100000", None), ("150000 100000", 2),
                                        ("50000 100000", 1), ("garbage", None)])
def test_usable_cpus_follows_the_cgroup_quota(tmp_path, monkeypatch, text, want):
    """A container's CPU quota caps the workers (os.cpu_count() counts the host's CPUs); no
    quota, or a file that cannot be read, leaves the affinity mask's count."""
    from sims import generator
    path = tmp_path / "cpu.max"
    path.write_text(text + "\n")
    monkeypatch.setattr(generator, "CGROUP_CPU_MAX", str(path))
    mask = len(os.sched_getaffinity(0))
    assert generator.usable_cpus() == (mask if want is None else min(mask, want))
