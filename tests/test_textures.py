"""Surface textures: pattern properties, room-type assignment, and that they touch colour only."""
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.studies import gallery
from sims import textures as tx
from sims.generator import ROOM_TEXTURES, generate_house
from sims.house import CATEGORIES, ROOM_TYPES
from sims.render import Camera, render

RNG = np.random.default_rng(0)
U, V = (jnp.asarray(RNG.uniform(0.0, 12.0, 4000), jnp.float32) for _ in range(2))


def _b(name, u, v):
    return np.asarray(tx.brightness(jnp.full(u.shape, tx.TEXTURES.index(name)), u, v))


def _hash_np(i, j):
    i, j = (np.asarray(a, np.float32).astype(np.int32).view(np.uint32) for a in (i, j))
    with np.errstate(over="ignore"):
        h = i * np.uint32(0x8DA6B343) ^ j * np.uint32(0xD8163841)
        h = (h ^ (h >> 13)) * np.uint32(0x85EBCA6B)
    h = h ^ (h >> 16)
    return (h & np.uint32(0xFFFF)).astype(np.float32) / 65536.0


def _near_np(x, pitch, width):
    r = np.mod(x, pitch)
    return np.minimum(r, pitch - r) < width / 2


def _reference(name, u, v):
    """Each pattern written out on its own in NumPy: the table-driven ``brightness`` agrees."""
    if name == "plain":
        return np.ones_like(u)
    if name == "tiles":
        return np.where(_near_np(u, tx.TILE, tx.GROUT) | _near_np(v, tx.TILE, tx.GROUT),
                        tx.GROUT_SHADE, 1.0)
    if name == "planks":
        row = np.floor(v / tx.PLANK_WIDTH)
        shifted = u + tx.PLANK_LENGTH * _hash_np(row, np.zeros_like(row))
        col = np.floor(shifted / tx.PLANK_LENGTH)
        seam = _near_np(v, tx.PLANK_WIDTH, 0.01) | _near_np(shifted, tx.PLANK_LENGTH, 0.01)
        return np.where(seam, tx.SEAM_SHADE,
                        1 - tx.PLANK_SPREAD / 2 + tx.PLANK_SPREAD * _hash_np(row, col))
    if name == "carpet":
        return 1 - tx.CARPET_SPREAD / 2 + tx.CARPET_SPREAD * _hash_np(
            np.floor(v / tx.CARPET_CELL), np.floor(u / tx.CARPET_CELL))
    assert name == "stripes"
    return np.where(np.floor(u / tx.STRIPE) % 2 == 0, 1.0, tx.STRIPE_SHADE)


@pytest.mark.parametrize("name", tx.TEXTURES)
def test_brightness_matches_each_pattern_written_out(name):
    u, v = (RNG.uniform(-12.0, 12.0, 20000).astype(np.float32) for _ in range(2))
    got = _b(name, jnp.asarray(u), jnp.asarray(v))
    want = _reference(name, u, v)
    same = np.isclose(got, want, rtol=0, atol=1e-6)
    # Only a point within float rounding of a line or cell edge may land on its other side.
    assert same.mean() > 0.999, (name, same.mean())


def test_plain_is_one_everywhere():
    np.testing.assert_array_equal(_b("plain", U, V), 1.0)


def test_tiles_grout_on_the_lattice_and_bright_between():
    k = jnp.asarray(RNG.integers(1, 30, 200), jnp.float32)
    on_line = _b("tiles", k * tx.TILE, jnp.asarray(RNG.uniform(0, 9, 200), jnp.float32))
    centre = _b("tiles", (k + 0.5) * tx.TILE, (k + 0.5) * tx.TILE)
    np.testing.assert_allclose(on_line, tx.GROUT_SHADE)
    np.testing.assert_allclose(centre, 1.0)


def test_planks_constant_within_a_plank_and_varied_between():
    b = _b("planks", U, V)
    seams = np.isclose(b, tx.SEAM_SHADE)
    lo, hi = 1 - tx.PLANK_SPREAD / 2, 1 + tx.PLANK_SPREAD / 2
    assert ((b[~seams] >= lo) & (b[~seams] <= hi)).all()
    assert b[~seams].std() > tx.PLANK_SPREAD / 6  # planks are not all one shade
    # two points 1 cm apart along the middle of one plank's row share its shade
    v = (np.floor(np.asarray(V) / tx.PLANK_WIDTH) + 0.5) * tx.PLANK_WIDTH
    a, c = _b("planks", U, jnp.asarray(v)), _b("planks", U + 0.01, jnp.asarray(v))
    # (they differ only where a plank end falls between them: under 1 % of draws)
    assert np.isclose(a, c).mean() > 0.97


def test_stripes_alternate_along_u():
    u = (jnp.arange(40) + 0.5) * tx.STRIPE
    b = _b("stripes", u, jnp.zeros_like(u))
    np.testing.assert_allclose(b[0::2], 1.0)
    np.testing.assert_allclose(b[1::2], tx.STRIPE_SHADE)


def test_face_coords_span_the_face():
    x, y, z = (jnp.full(3, c) for c in (1.0, 2.0, 3.0))
    u, v = tx.face_coords(x, y, z, jnp.asarray([0, 1, 2]))
    np.testing.assert_allclose(np.asarray(u), [2.0, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(v), [3.0, 3.0, 2.0])


def test_every_floor_and_wall_carries_its_room_types_texture():
    house = generate_house(5)
    lo, hi = house.box_pos - house.box_half, house.box_pos + house.box_half
    floors = house.box_valid & (hi[:, 2] <= 1e-6)
    for r in np.nonzero(house.room_valid)[0]:
        x0, y0, x1, y1 = house.room_rect[r]
        # centre +- half in float32 is off by ~1e-6 m at these coordinates
        near = lambda a, b: np.isclose(a, b, atol=1e-5)  # noqa: E731
        mine = floors & near(lo[:, 0], x0) & near(lo[:, 1], y0) & near(hi[:, 0], x1) \
            & near(hi[:, 1], y1)
        assert mine.sum() == 1
        floor_tex = ROOM_TEXTURES[ROOM_TYPES[house.room_type[r]]][0]
        assert tx.TEXTURES[house.box_tex[mine][0]] == floor_tex
    assert (house.box_tex[house.box_inst > 0] == 0).all()  # furniture is plain-coloured


@pytest.fixture(scope="module")
def two_renders():
    house = jax.tree.map(jnp.asarray, generate_house(5))
    plain = house.replace(box_tex=jnp.zeros_like(house.box_tex))
    cam = Camera(width=64, height=48)
    r = np.asarray(house.room_rect[0])
    pose = jnp.asarray([(r[0] + r[2]) / 2, (r[1] + r[3]) / 2, 0.3])
    fn = jax.jit(lambda h: render(h, pose, cam))
    return fn(house), fn(plain), house


def test_textures_change_colour_only(two_renders):
    textured, plain, house = two_renders
    np.testing.assert_array_equal(np.asarray(textured.depth), np.asarray(plain.depth))
    np.testing.assert_array_equal(np.asarray(textured.inst), np.asarray(plain.inst))
    assert np.asarray(house.box_tex).max() > 0  # the house has textured surfaces
    assert (np.asarray(textured.rgb) != np.asarray(plain.rgb)).any()


def test_gallery_shows_every_object_of_the_house(tmp_path):
    found = gallery.gallery(str(tmp_path), width=48, height=36, max_houses=1)
    house = generate_house(gallery.house_seed("hm3d-like", 0, 0))
    present = {CATEGORIES[c] for c in house.obj_category[house.obj_valid]}
    assert all(found[c] > 0 for c in present), found
    assert all(found[ROOM_TYPES[t]] > 0 for t in house.room_type[house.room_valid])
    holdable = [c for c in found if c not in ROOM_TYPES]  # categories hm3d-like houses hold
    assert set(present) <= set(holdable) and "gym_equipment" not in holdable
    for name, n in (("rooms.png", len(ROOM_TYPES)), ("objects.png", len(holdable))):
        img = cv2.imread(str(tmp_path / name))
        cols = max(4, math.ceil(math.sqrt(n)))  # at least 4 columns, square-ish when many
        rows = -(-n // cols)
        assert img.shape == (36 * rows, 48 * cols, 3)
