"""Geometric visual frontiers: jitted detector vs the NumPy oracle, and scene-level behaviour.

Scenes are axis-aligned boxes (floor, ceiling, walls with openings, objects) rendered here by an
analytic slab test with the camera convention of docs/DESIGN.md.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ofjax import camera
from ofjax.frontiers import FrontierConfig, cluster_features, detect, pixel_frontiers
from ofjax.reference import frontiers as ref

HFOV = np.deg2rad(79.0)
CAM_Z = 0.88
WALL_H = 2.5
MAX_RANGE = 5.0
CFG = FrontierConfig()
pixels_jit = jax.jit(pixel_frontiers, static_argnames="cfg")
features_jit = jax.jit(cluster_features, static_argnames=("image_hw", "cfg"))


def intrinsics(w, h):
    f = w / (2.0 * np.tan(HFOV / 2.0))
    return np.array([[f, 0, w / 2.0], [0, f, h / 2.0], [0, 0, 1]], np.float32)


def pose(x, y, yaw):
    """T_wc of a level camera at (x, y, CAM_Z) looking along yaw (columns [right, down, fwd])."""
    T = np.eye(4, dtype=np.float32)
    fwd = [np.cos(yaw), np.sin(yaw), 0.0]
    right = [np.sin(yaw), -np.cos(yaw), 0.0]
    T[:3, :3] = np.array([right, [0.0, 0.0, -1.0], fwd]).T
    T[:3, 3] = [x, y, CAM_Z]
    return T


def render(boxes, T, K, w, h):
    """z-depth (h, w) of boxes [(lo, hi), ...]; 0 where the ray is longer than MAX_RANGE."""
    lo = np.array([b[0] for b in boxes], np.float64)
    hi = np.array([b[1] for b in boxes], np.float64)
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1],
                     np.ones((h, w))], -1).reshape(-1, 3)
    dirs = rays @ T[:3, :3].T.astype(np.float64)  # unit z-component: t is z-depth
    o = T[:3, 3].astype(np.float64)
    inv = 1.0 / np.where(np.abs(dirs) < 1e-12, 1e-12, dirs)
    t0 = (lo[None] - o) * inv[:, None]
    t1 = (hi[None] - o) * inv[:, None]
    t_near = np.minimum(t0, t1).max(-1)
    t_far = np.maximum(t0, t1).min(-1)
    t = np.where((t_far >= t_near) & (t_near > 0), t_near, np.inf).min(-1)
    t = np.where(t * np.linalg.norm(rays, axis=-1) <= MAX_RANGE, t, 0.0)
    return t.reshape(h, w).astype(np.float32)


def floor_and_ceiling(x0, y0, x1, y1):
    return [((x0, y0, -0.1), (x1, y1, 0.0)), ((x0, y0, WALL_H), (x1, y1, WALL_H + 0.1))]


def wall_x(x, y0, y1, gaps=()):
    """Wall boxes along x = const from y0 to y1, with openings [(a, b), ...] (full height)."""
    return _wall(lambda a, b: ((x - 0.05, a, 0.0), (x + 0.05, b, WALL_H)), y0, y1, gaps)


def wall_y(y, x0, x1, gaps=()):
    return _wall(lambda a, b: ((a, y - 0.05, 0.0), (b, y + 0.05, WALL_H)), x0, x1, gaps)


def _wall(make, a0, a1, gaps):
    edges = [a0] + [e for g in sorted(gaps) for e in g] + [a1]
    return [make(a, b) for a, b in zip(edges[::2], edges[1::2]) if b > a]


def closed_room(x1=4.0, y1=4.0):
    return (floor_and_ceiling(-20, -20, 20, 20) + wall_x(0, 0, y1) + wall_x(x1, 0, y1)
            + wall_y(0, 0, x1) + wall_y(y1, 0, x1))


def doorway_scene(far_x=12.0):
    """Room [0, 4] x [-2, 2] with a door y in [-0.5, 0.5] in the wall x = 4; next room to far_x."""
    return (floor_and_ceiling(-20, -20, 20, 20) + wall_x(0, -2, 2) + wall_y(-2, 0, 4)
            + wall_y(2, 0, 4) + wall_x(4, -3, 3, gaps=[(-0.5, 0.5)]) + wall_x(far_x, -3, 3)
            + wall_y(-3, 4, far_x) + wall_y(3, 4, far_x))


def random_scene(rng):
    """A room with random size, random door openings and random boxes; a free camera pose."""
    lx, ly = rng.uniform(3.0, 8.0, 2)
    boxes = floor_and_ceiling(-20, -20, 20, 20)
    for make, c, a1 in ((wall_x, 0.0, ly), (wall_x, lx, ly), (wall_y, 0.0, lx),
                        (wall_y, ly, lx)):
        gaps = []
        if rng.random() < 0.6:
            g0 = rng.uniform(0.2, a1 - 1.2)
            gaps = [(g0, g0 + rng.uniform(0.7, 1.0))]
        boxes += make(c, 0.0, a1, gaps)
    objects = []
    for _ in range(rng.integers(0, 4)):
        half = rng.uniform(0.15, 0.5, 2)
        centre = rng.uniform([0.5, 0.5], [lx - 0.5, ly - 0.5])
        top = rng.uniform(0.3, 1.5)
        objects.append((np.r_[centre - half, 0.0], np.r_[centre + half, top]))
    while True:
        xy = rng.uniform([0.5, 0.5], [lx - 0.5, ly - 0.5])
        if all(np.any(xy < o[0][:2] - 0.3) or np.any(xy > o[1][:2] + 0.3) for o in objects):
            break
    return boxes + [tuple(map(tuple, o)) for o in objects], pose(*xy, rng.uniform(-np.pi, np.pi))


def run(depth, T, K, g_min=0.5, cfg=CFG):
    rgb = np.zeros(depth.shape + (3,), np.uint8)
    return jax.tree.map(np.asarray, detect(rgb, depth, T, K, cfg, g_min))


def assert_matches_reference(depth, T, K, cfg=CFG, g_min=0.5):
    want = ref.detect(depth, T, K, cfg, g_min)
    pf = pixels_jit(depth, T, K, cfg)
    np.testing.assert_array_equal(np.asarray(pf.mask), want["pixels"]["mask"])
    np.testing.assert_array_equal(np.asarray(pf.dir_img), want["pixels"]["dir_img"])
    np.testing.assert_allclose(np.asarray(pf.gain), want["pixels"]["gain"], rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(features_jit(pf, depth.shape, cfg)),
                                  ref.cluster_features(want["pixels"], depth.shape, cfg))
    got = run(depth, T, K, g_min, cfg)
    np.testing.assert_array_equal(got.valid, want["valid"])
    np.testing.assert_array_equal(got.pix, want["pix"])
    np.testing.assert_allclose(got.pos, want["pos"], atol=1e-4)
    np.testing.assert_allclose(got.gain, want["gain"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(got.heading, want["heading"], atol=1e-4)
    return got, want


@pytest.mark.parametrize("seed", range(6))
def test_matches_reference_on_random_scenes(seed):
    rng = np.random.default_rng(seed)
    w, h = ((80, 60), (120, 90), (160, 120))[seed % 3]
    boxes, T = random_scene(rng)
    K = intrinsics(w, h)
    assert_matches_reference(render(boxes, T, K, w, h), T, K)


def test_matches_reference_with_stride():
    w, h = 320, 240  # stride 2 onto a 160x120 work grid
    boxes, T = random_scene(np.random.default_rng(11))
    K = intrinsics(w, h)
    depth = render(boxes, T, K, w, h)
    got, _ = assert_matches_reference(depth, T, K)
    assert pixels_jit(depth, T, K, CFG).mask.shape == (120, 160)
    assert np.all(got.pix[got.valid] % 2 == 1)  # full-resolution pixels s * i + s // 2


def test_doorway_frontier_lies_in_the_doorway_and_points_through_it():
    w, h = 160, 120
    K = intrinsics(w, h)
    for x, y, yaw in ((1.0, 0.0, 0.0), (1.5, -1.0, 0.4), (0.8, 1.2, -0.5)):
        T = pose(x, y, yaw)
        depth = render(doorway_scene(), T, K, w, h)
        got, _ = assert_matches_reference(depth, T, K)
        assert got.valid[0], "no frontier seen through the doorway"
        px, py, _ = got.pos[0]
        assert px > 4.0 and abs(got.pos[0, 2]) < CFG.floor_tol
        # The straight line camera -> frontier crosses the door wall inside the opening.
        y_cross = y + (py - y) * (4.0 - x) / (px - x)
        assert abs(y_cross) < 0.5, (got.pos[0], y_cross)
        # The heading points through the opening too.
        y_head = y + np.tan(got.heading[0]) * (4.0 - x)
        assert abs(np.cos(got.heading[0])) > 0.5 and abs(y_head) < 0.5, got.heading[0]
        # Every valid frontier is beyond the door wall: the room itself is closed.
        assert np.all(got.pos[got.valid, 0] > 4.0 - 0.1)


def test_doorway_with_near_far_wall_yields_jamb_frontiers():
    w, h = 160, 120
    K = intrinsics(w, h)
    T = pose(1.0, -0.8, 0.3)
    got, _ = assert_matches_reference(render(doorway_scene(far_x=6.5), T, K, w, h), T, K)
    assert got.valid.any()
    pos = got.pos[got.valid]
    assert np.all((pos[:, 0] > 4.0) & (pos[:, 0] < 6.5) & (np.abs(pos[:, 1]) < 3.0))


@pytest.mark.parametrize("yaw", [0.0, 1.0, 2.5, -2.0])
def test_closed_room_yields_none(yaw):
    w, h = 160, 120
    K = intrinsics(w, h)
    T = pose(1.5, 2.0, yaw)
    depth = render(closed_room(), T, K, w, h)
    assert (depth > 0).all()
    pf = pixels_jit(depth, T, K, CFG)
    assert not np.asarray(pf.mask).any()
    assert not run(depth, T, K, g_min=0.0).valid.any()


def test_g_min_filters_clusters():
    w, h = 160, 120
    K = intrinsics(w, h)
    T = pose(1.0, 0.5, 0.2)
    depth = render(doorway_scene(), T, K, w, h)
    everything = run(depth, T, K, g_min=0.0)
    gains = everything.gain[everything.valid]
    assert len(gains) >= 2
    cut = float(np.median(gains))
    some = run(depth, T, K, g_min=cut)
    np.testing.assert_allclose(some.gain[some.valid], gains[gains >= cut], rtol=1e-6)
    assert not run(depth, T, K, g_min=1e6).valid.any()
    assert_matches_reference(depth, T, K, g_min=cut)


def test_compiles_once_for_different_g_min():
    w, h = 160, 120
    K = intrinsics(w, h)
    T = pose(1.0, 0.0, 0.1)
    depth = render(doorway_scene(), T, K, w, h)
    n = [int(run(depth, T, K, g_min=0.0).valid.sum())]
    compiled = detect._cache_size()
    n += [int(run(depth, T, K, g_min=g).valid.sum()) for g in (0.25, 0.5, 1.0, 4.0, 1e6)]
    assert detect._cache_size() == compiled  # g_min is traced: no retrace
    assert n == sorted(n, reverse=True) and n[0] > 0 and n[-1] == 0


def test_pixel_buffer_cap_matches_reference():
    w, h = 160, 120
    K = intrinsics(w, h)
    T = pose(1.0, -0.3, 0.2)
    depth = render(doorway_scene(), T, K, w, h)
    assert int(pixels_jit(depth, T, K, CFG).mask.sum()) > 40
    assert_matches_reference(depth, T, K, cfg=FrontierConfig(max_pixels=40), g_min=0.0)


def test_slots_sorted_padded_and_masked():
    w, h = 160, 120
    K = intrinsics(w, h)
    cfg = FrontierConfig(max_clusters=4)
    # An open area with scattered boxes: many more candidate clusters than slots.
    boxes = floor_and_ceiling(-20, -20, 20, 20) + [
        ((2.0 + i, -1.5 + 1.1 * j, 0.0), (2.3 + i, -1.2 + 1.1 * j, 0.6))
        for i in range(2) for j in range(3)]
    T = pose(0.0, 0.0, 0.0)
    depth = render(boxes, T, K, w, h)
    got, _ = assert_matches_reference(depth, T, K, cfg=cfg, g_min=0.0)
    assert got.pix.shape == (4, 2) and got.pos.shape == (4, 3) and got.valid.shape == (4,)
    n = int(got.valid.sum())
    assert n >= 2 and np.all(got.valid[:n]) and not got.valid[n:].any()
    assert np.all(np.diff(got.gain[:n]) <= 0)
    for x in (got.pix, got.pos, got.heading, got.gain):
        assert np.all(x[n:] == 0)
    # Centres are frontier pixels back-projected onto the floor.
    assert np.all(np.abs(got.pos[:n, 2]) < cfg.floor_tol)
    u, v, front = camera.project(jnp.asarray(got.pos[:n]), T, K)
    np.testing.assert_allclose(np.asarray(u), got.pix[:n, 0], atol=1e-2)
    np.testing.assert_allclose(np.asarray(v), got.pix[:n, 1], atol=1e-2)
    assert np.asarray(front).all()


def test_vmap_over_frames_matches_single_frames():
    w, h = 80, 60
    K = intrinsics(w, h)
    scenes = [random_scene(np.random.default_rng(s)) for s in (21, 22)]
    Ts = np.stack([T for _, T in scenes])
    depths = np.stack([render(b, T, K, w, h) for b, T in scenes])
    rgbs = np.zeros((2, h, w, 3), np.uint8)
    g = np.array([0.5, 0.0], np.float32)  # one g_min per frame, as a manager would pass
    batch = jax.vmap(lambda r, d, T, g: detect(r, d, T, K, CFG, g))(rgbs, depths, Ts, g)
    for i in range(2):
        single = run(depths[i], Ts[i], K, g_min=float(g[i]))
        for got, want in zip(jax.tree.leaves(batch), jax.tree.leaves(single)):
            np.testing.assert_allclose(np.asarray(got)[i], want, rtol=1e-5, atol=1e-5)


def test_camera_round_trip():
    rng = np.random.default_rng(3)
    K = intrinsics(64, 48)
    T = pose(1.0, 2.0, 0.7)
    depth = rng.uniform(0.5, 5.0, (48, 64)).astype(np.float32)
    world = camera.to_world(camera.backproject(depth, K), T)
    u, v, front = camera.project(world, T, K)
    vv, uu = np.mgrid[0:48, 0:64]
    np.testing.assert_allclose(np.asarray(u), uu, atol=1e-3)
    np.testing.assert_allclose(np.asarray(v), vv, atol=1e-3)
    assert np.asarray(front).all()
    np.testing.assert_allclose(float(camera.yaw_of(T)), 0.7, atol=1e-6)
    # The centre pixel's ray is the optical axis; an image row above the centre is higher up.
    centre = camera.to_world(camera.pixel_rays(31.5, 23.5, K), T) - T[:3, 3]
    np.testing.assert_allclose(np.asarray(centre), [np.cos(0.7), np.sin(0.7), 0.0], atol=1e-6)
    assert float(camera.to_world(camera.pixel_rays(32, 0, K), T)[2]) > CAM_Z
