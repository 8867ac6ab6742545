"""sims.frontier_labels: against the NumPy oracle on random inputs, and a corridor by hand."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims import frontier_labels as fl
from sims import navgrid
from sims.generator import toy_house
from sims.house import House, HouseSpec, empty_house
from sims.reference import frontier_labels as ref
from sims.render import Camera, render

CFG = fl.LabelConfig()
CAM = Camera(width=40, height=30)
GRID = navgrid.NavGridConfig(shape=(48, 64))  # holds the 6 m x 4 m toy house


def random_grids(rng, shape):
    """(nav, observed, view): nav ~80 % of cells, observed a union of random rectangles, view
    ~70 % of cells."""
    nav = rng.random(shape) < 0.8
    observed = np.zeros(shape, bool)
    for _ in range(rng.integers(1, 4)):
        i, j = rng.integers(0, shape[0]), rng.integers(0, shape[1])
        observed[i:i + rng.integers(2, 9), j:j + rng.integers(2, 9)] = True
    return nav, observed, rng.random(shape) < 0.7


@pytest.mark.parametrize("seed", range(4))
def test_grid_stages_match_reference(seed):
    rng = np.random.default_rng(seed)
    nav, observed, view = random_grids(rng, (14, 19))
    unseen = nav & ~observed
    np.testing.assert_array_equal(jax.jit(fl.frontier_cells)(nav, observed, view),
                                  ref.frontier_cells(nav, observed, view))
    np.testing.assert_array_equal(jax.jit(fl.regions)(unseen), ref.regions(unseen))
    np.testing.assert_array_equal(jax.jit(fl.gain_cells)(nav, observed),
                                  ref.gain_cells(nav, observed))
    # sparse masks give many equidistant candidates: the tie rule decides them
    for p in (0.0, 0.02, 0.3):
        mask = rng.random((14, 19)) < p
        np.testing.assert_array_equal(jax.jit(fl.nearest_cells)(mask), ref.nearest_cells(mask))


def test_gain_classes_match_reference_at_the_edges():
    # cell counts whose volumes land on, just under and just over every edge
    res = 0.1
    counts = np.unique(np.concatenate([[0, 1, 2, 10**5]] + [
        np.round(e * CFG.gain_unit / (res * res * CFG.ceiling_height)) + np.arange(-1, 2)
        for e in CFG.gain_edges])).astype(np.int64)
    t = fl.count_thresholds(res, CFG)
    got = np.minimum(np.searchsorted(t, counts, side="right"), len(t) - 1)
    want = [ref.gain_class(c * res * res * CFG.ceiling_height, CFG) for c in counts]
    np.testing.assert_array_equal(got, want)
    assert got[counts == 20][0] == 2  # 20 cells = 0.5 m^3 = 50 units: the second edge, exactly


@pytest.fixture(scope="module")
def toy():
    house = toy_house(HouseSpec())
    nav = np.asarray(jax.jit(navgrid.navigable, static_argnums=1)(house, GRID))
    return house, nav


@pytest.mark.parametrize("seed", range(3))
def test_image_stages_match_reference(toy, seed):
    house, nav = toy
    rng = np.random.default_rng(seed)
    cells = np.argwhere(nav)
    render_jit = jax.jit(lambda h, p: render(h, p, CAM))
    while True:  # a random pose on a navigable cell that sees some floor
        i, j = cells[rng.integers(len(cells))]
        pose = np.array([(j + 0.5) * 0.1 + rng.uniform(-0.04, 0.04),
                         (i + 0.5) * 0.1 + rng.uniform(-0.04, 0.04),
                         rng.uniform(-np.pi, np.pi)], np.float32)
        depth = np.asarray(render_jit(house, pose).depth)
        if (depth[CAM.height // 2:] > 1.5).mean() > 0.5:
            break
    origin = np.asarray(house.bounds[:2], np.float64)
    points = np.asarray(jax.jit(fl.surface_points, static_argnums=2)(depth, pose, CAM))
    np.testing.assert_allclose(points, ref.surface_points(depth, pose, CAM), atol=2e-5)
    floor = np.asarray(fl.sees_floor(depth, points, CFG))
    assert floor.any() and not floor.all()
    seen = np.asarray(jax.jit(fl.seen_cells, static_argnums=(3, 4, 5))(
        floor, pose, origin.astype(np.float32), GRID.shape, 0.1, CAM))
    view = np.asarray(jax.jit(fl.view_cells, static_argnums=(2, 3, 4))(
        pose, origin.astype(np.float32), GRID.shape, 0.1, CAM))
    want, want_view, ambiguous = ref.seen_cells(floor, pose, origin, GRID.shape, 0.1, CAM)
    assert want.sum() > 20 and want_view.sum() > want.sum()
    np.testing.assert_array_equal(seen[~ambiguous], want[~ambiguous])
    np.testing.assert_array_equal(view[~ambiguous], want_view[~ambiguous])

    # The pixel stage on grids of a random earlier history plus this keyframe's view; it takes
    # any frontier mask: this one lets unseen cells in every direction count (the toy house is
    # small, so few cells in view are hidden).
    observed = random_grids(rng, GRID.shape)[1] | seen
    visible = np.asarray(fl.frontier_cells(nav, observed, np.ones_like(nav))) & seen
    nearest = np.asarray(jax.jit(fl.nearest_cells)(visible))
    gains = np.asarray(jax.jit(fl.gain_cells)(nav, observed))
    # walls lie on cell edges, where float rounding picks the cell: jitter the points off them
    points = points + rng.uniform(-3e-3, 3e-3, points.shape).astype(np.float32)
    got = jax.jit(fl.pixel_labels, static_argnums=(4, 5))(
        points, nearest, gains, origin.astype(np.float32), 0.1, CFG)
    want = ref.pixel_labels(points.astype(np.float64), nearest, gains, origin, 0.1, CFG)
    ok = ~want["ambiguous"]
    assert got.frontier.any() and ok.mean() > 0.99
    np.testing.assert_allclose(np.asarray(got.distance)[ok], want["distance"][ok], atol=1e-4)
    for k in ("frontier", "gain_class"):
        np.testing.assert_array_equal(np.asarray(getattr(got, k))[ok], want[k][ok])
    np.testing.assert_allclose(np.asarray(got.gain)[ok], want["gain"][ok], rtol=1e-6)
    np.testing.assert_allclose(got.target, -np.log(np.asarray(got.distance) / 10.0 + 1e-6),
                               rtol=1e-6)


def corridor() -> House:
    """A 10 m x 1.4 m corridor along x: floor, four 2.5 m walls 0.1 m thick, one room."""
    f = empty_house(HouseSpec(max_boxes=6))
    boxes = [((5.0, 0.7, -0.05), (5.0, 0.7, 0.05)),  # floor, top at z = 0
             ((5.0, 0.05, 1.25), (5.0, 0.05, 1.25)), ((5.0, 1.35, 1.25), (5.0, 0.05, 1.25)),
             ((0.05, 0.7, 1.25), (0.05, 0.7, 1.25)), ((9.95, 0.7, 1.25), (0.05, 0.7, 1.25))]
    for g, (pos, half) in enumerate(boxes):
        f["box_pos"][g], f["box_half"][g], f["box_valid"][g] = pos, half, True
        f["box_rgba"][g] = (0.7, 0.7, 0.7, 1.0)
    f["room_rect"][0], f["room_valid"][0] = (0.1, 0.1, 9.9, 1.3), True
    f["bounds"][:] = (0.0, 0.0, 10.0, 1.4)
    return House(**f)


def test_corridor_frontier_at_the_range_limit():
    """Seen: x < 3 m earlier, now 1.4 ... 5 m ahead of a camera at x = 1 m looking down +x: the
    frontier is the last seen column (x = 5.95 m), opening onto every navigable cell beyond."""
    house = corridor()
    grid = navgrid.NavGridConfig(shape=(16, 104))
    cam = Camera(width=160, height=120)
    nav = np.asarray(jax.jit(navgrid.navigable, static_argnums=1)(house, grid))
    x = (np.arange(104) + 0.5) * 0.1
    assert nav.sum(0).max() == 8 and nav[:, x > 9.7].sum() == 0  # 8 rows, 0.18 m from walls
    before = nav & (x < 3.0)[None, :]
    pose = jnp.array([1.0, 0.7, 0.0])
    depth = jax.jit(render, static_argnums=2)(house, pose, cam).depth
    labels, observed = jax.jit(fl.frame_labels, static_argnums=(5, 6))(
        depth, pose, nav, before, house.bounds[:2], 0.1, cam)
    np.testing.assert_array_equal(np.asarray(observed) & nav, nav & (x < 6.0)[None, :])
    unseen = nav & (x > 6.0)[None, :]
    volume = unseen.sum() * 0.1 * 0.1 * 2.5  # 296 cells x 0.025 m^3 = 7.4 m^3 = 740 units
    assert unseen.sum() == 296
    k = np.searchsorted(CFG.gain_edges, volume / CFG.gain_unit, side="right")
    assert k == 5  # [450, 750) units
    front = np.asarray(labels.frontier)
    assert front.sum() > 50
    np.testing.assert_array_equal(np.asarray(labels.gain_class)[front], k)
    np.testing.assert_allclose(np.asarray(labels.gain)[front], volume, rtol=1e-6)
    assert (np.asarray(labels.gain_class)[~front] == 0).all()
    pts = np.asarray(jax.jit(fl.surface_points, static_argnums=2)(depth, pose, cam))
    assert np.abs(pts[front][:, 0] - 5.95).max() < 0.3
    # the floor short of the frontier is no frontier, and its distance is the way there
    d = np.asarray(labels.distance)
    near = (np.asarray(depth) > 0) & (pts[..., 0] < 4.0) & (pts[..., 2] < 0.01)
    assert near.any() and (d[near] > 1.9).all()
