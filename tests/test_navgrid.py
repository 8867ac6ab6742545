"""Navigable grid, geodesic fields (vs scipy's Dijkstra) and view points (vs a NumPy ray test)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from sims import navgrid
from sims.generator import generate_house, toy_house
from sims.house import HouseSpec, box_bounds

SPEC = HouseSpec()
# The toy house is 6 m x 4 m: a 6.4 m x 4.8 m grid holds it and keeps the CPU tests quick.
CFG = navgrid.NavGridConfig(shape=(48, 64))
FULL = navgrid.NavGridConfig()


@pytest.fixture(scope="module")
def toy():
    return toy_house(SPEC)


@pytest.fixture(scope="module")
def toy_vp(toy):
    """(nav, view points) of the toy house, NumPy."""
    nav = jax.jit(navgrid.navigable, static_argnums=1)(toy, CFG)
    vp = jax.jit(navgrid.view_points, static_argnums=2)(toy, nav, CFG)
    return np.asarray(nav), np.asarray(vp)


@pytest.fixture(scope="module")
def house():
    return generate_house(3, SPEC)


def grid_graph(nav, res):
    """scipy CSR graph of the navigation graph built independently from the module docstring."""
    h, w = nav.shape
    rows, cols, cost = [], [], []
    for i in range(h):
        for j in range(w):
            if not nav[i, j]:
                continue
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    a, b = i + di, j + dj
                    if (di, dj) == (0, 0) or not (0 <= a < h and 0 <= b < w) or not nav[a, b]:
                        continue
                    if di and dj and not (nav[a, j] and nav[i, b]):
                        continue
                    rows.append(i * w + j)
                    cols.append(a * w + b)
                    cost.append(res * (np.sqrt(2.0) if di and dj else 1.0))
    return coo_matrix((cost, (rows, cols)), shape=(h * w, h * w)).tocsr()


def dijkstra_field(nav, sources, res):
    idx = np.flatnonzero(sources & nav)
    if len(idx) == 0:
        return np.full(nav.shape, np.inf)
    d = dijkstra(grid_graph(nav, res), indices=idx, min_only=True)
    return np.where(nav.ravel(), d, np.inf).reshape(nav.shape)


def np_first_hit(origin, direction, lo, hi, valid):
    """Index of the first box a ray enters (NumPy slab test), -1 on a miss."""
    safe = np.where(np.abs(direction) < 1e-9, 1e-9, direction)
    t0, t1 = (lo - origin) / safe, (hi - origin) / safe
    tn, tf = np.minimum(t0, t1).max(-1), np.maximum(t0, t1).min(-1)
    t = np.where(valid & (tf >= tn) & (tn > 0), tn, np.inf)
    return int(np.argmin(t)) if np.isfinite(t.min()) else -1


geodesic_jit = jax.jit(navgrid.geodesic, static_argnums=(2,))


def test_geodesic_matches_dijkstra_on_random_grids():
    rng = np.random.default_rng(0)
    for density in (0.55, 0.7, 0.9):
        nav = rng.random((23, 31)) < density
        src = rng.random(nav.shape) < 0.01
        got = np.asarray(geodesic_jit(jnp.asarray(nav), jnp.asarray(src), 0.1))
        want = dijkstra_field(nav, src, 0.1)
        assert np.array_equal(np.isinf(got), np.isinf(want))
        fin = np.isfinite(want)
        np.testing.assert_allclose(got[fin], want[fin], rtol=1e-5, atol=1e-5)


def test_geodesic_no_corner_cutting():
    nav = np.array([[1, 0], [0, 1]], bool)  # two cells touching only at a corner
    src = np.array([[1, 0], [0, 0]], bool)
    d = np.asarray(navgrid.geodesic(jnp.asarray(nav), jnp.asarray(src), 0.1))
    assert d[0, 0] == 0.0 and np.isinf(d[1, 1]) and np.isinf(d[0, 1])


def test_navigable_is_the_capsule_test_at_cell_centres(house):
    # NumPy: inside a room, and the capsule (radius 0.18, axis from 0.05 + 0.18 to
    # 0.88 - 0.18 m) at the centre clear of every box by hypot(xy distance, z gap to its axis)
    nav = np.asarray(navgrid.navigable(house, FULL))
    p = np.asarray(navgrid.cell_centers(house.bounds[:2], FULL.shape, FULL.resolution))
    p = p.reshape(-1, 2)
    lo, hi = box_bounds(house)
    gap = np.maximum(np.maximum(lo[:, 2] - 0.70, 0.23 - hi[:, 2]), 0)
    block = house.box_valid & (lo[:, 2] < 0.88) & (hi[:, 2] > 0.05)
    assert np.array_equal(np.asarray(navgrid.blocking_boxes(house, FULL)), block)
    assert np.array_equal(block, house.box_valid & (gap < 0.18))
    assert block.sum() < house.box_valid.sum()  # floors and ceiling do not block
    assert (block & (gap > 0)).any()  # boxes the capsule's rounded ends reach: tops, trays
    dx = np.maximum(np.maximum(lo[None, block, 0] - p[:, None, 0],
                               p[:, None, 0] - hi[None, block, 0]), 0)
    dy = np.maximum(np.maximum(lo[None, block, 1] - p[:, None, 1],
                               p[:, None, 1] - hi[None, block, 1]), 0)
    clear = np.sqrt(dx**2 + dy**2 + gap[None, block] ** 2).min(axis=1)
    r = house.room_rect[house.room_valid]
    inside = ((p[:, None, 0] >= r[:, 0]) & (p[:, None, 0] <= r[:, 2])
              & (p[:, None, 1] >= r[:, 1]) & (p[:, None, 1] <= r[:, 3])).any(axis=1)
    want = inside & (clear > FULL.agent_radius)
    away = np.abs(clear - FULL.agent_radius) > 1e-5  # float32 may go either way at a tie
    assert want.sum() > 1000
    np.testing.assert_array_equal(nav.reshape(-1)[away], want[away])


def test_geodesic_matches_dijkstra_on_a_house(house):
    nav = np.asarray(navgrid.navigable(house, FULL))
    src = np.zeros_like(nav)
    src[tuple(np.argwhere(nav)[len(np.argwhere(nav)) // 2])] = True
    got = np.asarray(geodesic_jit(jnp.asarray(nav), jnp.asarray(src), 0.1))
    want = dijkstra_field(nav, src, 0.1)
    assert np.array_equal(np.isinf(got), np.isinf(want))
    fin = np.isfinite(want)
    assert fin.sum() > 0.9 * nav.sum()  # doors connect the rooms
    np.testing.assert_allclose(got[fin], want[fin], rtol=1e-5, atol=1e-5)


def test_world_to_cell_inverts_cell_centers():
    origin = jnp.array([-1.3, 2.2])
    c = navgrid.cell_centers(origin, (7, 9), 0.1)
    ij = np.asarray(navgrid.world_to_cell(c, origin, 0.1))
    assert np.array_equal(ij[..., 0], np.repeat(np.arange(7)[:, None], 9, 1))
    assert np.array_equal(ij[..., 1], np.repeat(np.arange(9)[None], 7, 0))


def test_distance_at():
    field = np.arange(20, dtype=np.float32).reshape(4, 5) * 0.01  # m
    origin = jnp.zeros(2)
    c = np.asarray(navgrid.cell_centers(origin, (4, 5), 0.1))
    assert float(navgrid.distance_at(field, c[2, 3], origin, 0.1)) == pytest.approx(0.13)
    # off-centre in a cell whose own value is inf: through the cheapest of the 3x3 block
    field[1, 1] = np.inf
    xy = np.array([0.16, 0.15], np.float32)
    want = min(field[a, b] + np.linalg.norm(c[a, b] - xy) for a in range(3) for b in range(3))
    got = float(navgrid.distance_at(jnp.asarray(field), jnp.asarray(xy), origin, 0.1))
    assert got == pytest.approx(want, rel=1e-5) and np.isfinite(want)
    assert np.isinf(float(navgrid.distance_at(field, jnp.array([-0.5, 0.1]), origin, 0.1)))
    # no finite cell in the 3x3 block: the 5x5 block's cheapest; none there either: inf
    far = np.full((7, 7), np.inf, np.float32)
    far[0, 5] = 1.0
    c7 = np.asarray(navgrid.cell_centers(origin, (7, 7), 0.1))
    got = float(navgrid.distance_at(jnp.asarray(far), jnp.asarray(c7[2, 3]), origin, 0.1))
    assert got == pytest.approx(1.0 + np.linalg.norm(c7[0, 5] - c7[2, 3]), rel=1e-5)
    assert np.isinf(float(navgrid.distance_at(jnp.asarray(far), jnp.asarray(c7[3, 3]), origin,
                                              0.1)))


def brute_view_points(house, nav, cfg):
    """NumPy view points: every navigable cell within view_radius, every probe ray, no window."""
    centres = np.asarray(navgrid.cell_centers(house.bounds[:2], cfg.shape, cfg.resolution))
    lo, hi = box_bounds(house)
    out = np.zeros((len(house.obj_valid),) + nav.shape, bool)
    for o in np.flatnonzero(house.obj_valid):
        a = house.obj_aabb[o]
        probes = np.asarray(navgrid.probe_points(jnp.asarray(a)))
        foot = np.asarray(navgrid.rect_distance(centres, jnp.array([a[0], a[1], a[3], a[4]])))
        for i, j in zip(*np.nonzero(nav & (foot <= cfg.view_radius))):
            eye = np.array([*centres[i, j], cfg.camera_height])
            for q in probes:
                d = (q - eye) / np.linalg.norm(q - eye)
                g = np_first_hit(eye, d, lo, hi, house.box_valid)
                if g >= 0 and house.box_inst[g] == o + 1:
                    out[o, i, j] = True
                    break
    return out


def test_view_points_match_numpy_brute_force(toy, toy_vp):
    nav, vp = toy_vp
    assert vp.shape == (SPEC.max_objects,) + CFG.shape
    assert not vp[~toy.obj_valid].any()  # invalid objects
    assert all(vp[o].sum() > 20 for o in np.flatnonzero(toy.obj_valid))
    assert np.array_equal(vp, brute_view_points(toy, nav, CFG))


def test_view_points_near_and_visible(toy, toy_vp):
    nav, vp = toy_vp
    centres = np.asarray(navgrid.cell_centers(toy.bounds[:2], CFG.shape, CFG.resolution))
    lo, hi = box_bounds(toy)
    rng = np.random.default_rng(0)
    for o in np.flatnonzero(toy.obj_valid):
        a = toy.obj_aabb[o]
        d = np.asarray(navgrid.rect_distance(centres, jnp.array([a[0], a[1], a[3], a[4]])))
        assert np.all(d[vp[o]] <= CFG.view_radius) and np.all(nav[vp[o]])
        # one random view point, checked with NumPy rays towards the object's probe points
        i, j = np.argwhere(vp[o])[rng.integers(vp[o].sum())]
        eye = np.array([*centres[i, j], CFG.camera_height])
        probes = np.asarray(navgrid.probe_points(jnp.asarray(a)))
        hits = [np_first_hit(eye, (q - eye) / np.linalg.norm(q - eye), lo, hi, toy.box_valid)
                for q in probes]
        assert any(g >= 0 and toy.box_inst[g] == o + 1 for g in hits)
