"""Tests of policies/mapping_planner: scipy/NumPy references and a closed loop in a box world."""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from policies import mapping_planner as mp
from sims.raycast import cast_rays

SMALL = mp.PlannerConfig(map_size=40)


# ----------------------------------------------------------------------------- references


def dijkstra_field(blocked, goal, res):
    """The documented graph: 4-neighbours cost res, diagonals res*sqrt2 without corner cutting."""
    n = blocked.shape[0]
    free = ~blocked
    rows, cols, w = [], [], []
    for di, dj in mp._NEIGHBOURS:
        for i in range(n):
            for j in range(n):
                a, b = i + di, j + dj
                if not (0 <= a < n and 0 <= b < n and free[i, j] and free[a, b]):
                    continue
                if di and dj and not (free[a, j] and free[i, b]):
                    continue
                rows.append(a * n + b)
                cols.append(i * n + j)
                w.append(res * (math.sqrt(2.0) if di and dj else 1.0))
    g = coo_matrix((w, (rows, cols)), shape=(n * n, n * n)).tocsr()
    return dijkstra(g, indices=goal[0] * n + goal[1]).reshape(n, n)


def numpy_marks(state, depth, T_wc, K, pose, cfg, tol=1e-4):
    """update_map in float64 NumPy. Returns (marked (N, N), ambiguous (N, N)): a cell is
    ambiguous when a point within ``tol`` of a cell edge or of the z band's ends lands there."""
    n, res, s = cfg.map_size, cfg.resolution, cfg.pixel_stride
    origin = np.asarray(state.origin, np.float64)
    v, u = np.meshgrid(np.arange(depth.shape[0])[::s], np.arange(depth.shape[1])[::s],
                       indexing="ij")
    d = np.asarray(depth, np.float64)[::s, ::s]
    cam = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0] * d, (v + 0.5 - K[1, 2]) / K[1, 1] * d, d], -1)
    pts = cam.reshape(-1, 3) @ np.asarray(T_wc, np.float64)[:3, :3].T + T_wc[:3, 3]
    ok = (d.reshape(-1) > 0) & (d.reshape(-1) <= cfg.depth_max)
    near_z = ok & ((np.abs(pts[:, 2] - cfg.z_min) < tol) | (np.abs(pts[:, 2] - cfg.z_max) < tol))
    ok &= (pts[:, 2] >= cfg.z_min) & (pts[:, 2] <= cfg.z_max)
    xy = pts[:, :2]
    if state.last_action == mp.MOVE_FORWARD and np.hypot(*(pose[:2] - state.last_pose[:2])) < 1e-3:
        f = np.array([math.cos(pose[2]), math.sin(pose[2])])
        left = np.array([-f[1], f[0]])
        bump = [pose[:2] + cfg.bump_distance * f + k * cfg.bump_halfwidth * left
                for k in (-1, 0, 1)]
        xy = np.concatenate([xy, np.array(bump)])
        ok = np.concatenate([ok, np.ones(3, bool)])
        near_z = np.concatenate([near_z, np.zeros(3, bool)])
    q = (xy - origin) / res
    near_edge = np.any(np.abs(q - np.round(q)) < tol / res, axis=1)
    ij = np.floor(q).astype(int)[:, ::-1]
    inside = np.all((ij >= 0) & (ij < n), axis=1)
    marked = np.asarray(state.obstacle).copy()
    ambiguous = np.zeros((n, n), bool)
    sel = ok & inside
    marked[ij[sel, 0], ij[sel, 1]] = True
    amb = (ok | near_z) & (near_edge | near_z)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            a, b = ij[amb, 0] + di, ij[amb, 1] + dj
            keep = (a >= 0) & (a < n) & (b >= 0) & (b < n)
            ambiguous[a[keep], b[keep]] = True
    return marked, ambiguous


# ----------------------------------------------------------------------------- box world


def box(x0, y0, x1, y1, z1=2.5):
    return (x0, y0, 0.0), (x1, y1, z1)


# Two 4 x 4 m rooms side by side; the shared wall at x = 4 has a 1 m door at y in [1.5, 2.5].
WORLD = [box(-0.1, -0.1, 8.1, 0.0), box(-0.1, 4.0, 8.1, 4.1), box(-0.1, 0.0, 0.0, 4.0),
         box(8.0, 0.0, 8.1, 4.0), box(3.95, 0.0, 4.05, 1.5), box(3.95, 2.5, 4.05, 4.0),
         box(1.5, 2.8, 2.6, 3.6, 0.75),  # table
         box(2.8, 0.5, 3.3, 1.2, 0.9),  # cabinet
         box(5.0, 1.0, 5.6, 1.6, 0.5),  # low box
         box(6.4, 2.6, 7.4, 3.2, 0.8)]  # sofa
LO = jnp.array([b[0] for b in WORLD] + [(-1.0, -1.0, -0.1)], jnp.float32)  # + the floor
HI = jnp.array([b[1] for b in WORLD] + [(9.0, 5.0, 0.0)], jnp.float32)
W, H, HFOV, CAM_Z, RADIUS = 64, 48, math.radians(79.0), 0.88, 0.18


def intrinsics():
    f = W / (2.0 * math.tan(HFOV / 2.0))
    return jnp.array([[f, 0.0, W / 2.0], [0.0, f, H / 2.0], [0.0, 0.0, 1.0]], jnp.float32)


def camera_pose(pose):
    """T_wc of the level camera (DESIGN.md): rotation columns [right, down, forward]."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    zero = jnp.zeros_like(c)
    rot = jnp.stack([jnp.stack([s, -c, zero]), jnp.array([0.0, 0.0, -1.0]),
                     jnp.stack([c, s, zero])], axis=1)
    t = jnp.stack([pose[0], pose[1], CAM_Z])
    return jnp.eye(4).at[:3, :3].set(rot).at[:3, 3].set(t)


def render_depth(pose, K):
    """(H, W) z-depth of the box world, 0 beyond 5 m."""
    v, u = jnp.meshgrid(jnp.arange(H), jnp.arange(W), indexing="ij")
    ray_c = jnp.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1],
                       jnp.ones((H, W))], -1).reshape(-1, 3)
    norm = jnp.linalg.norm(ray_c, axis=-1)
    T = camera_pose(pose)
    dirs = (ray_c / norm[:, None]) @ T[:3, :3].T
    t, _ = cast_rays(LO, HI, jnp.ones(LO.shape[0], bool), jnp.broadcast_to(T[:3, 3], dirs.shape),
                     dirs)
    z = t / norm
    return jnp.where(z <= 5.0, z, 0.0).reshape(H, W)


def collides(xy):
    """Agent disc (radius 0.18) against the xy footprints of every box above the floor."""
    lo, hi = LO[:-1, :2], HI[:-1, :2]
    gap = jnp.linalg.norm(jnp.maximum(jnp.maximum(lo - xy, xy - hi), 0.0), axis=-1)
    return jnp.any(gap < RADIUS)


def move(pose, action):
    """Kinematics without sliding: a blocked forward step leaves the pose unchanged."""
    fwd = pose[:2] + 0.25 * jnp.stack([jnp.cos(pose[2]), jnp.sin(pose[2])])
    blocked = (action == mp.MOVE_FORWARD) & collides(fwd)
    xy = jnp.where((action == mp.MOVE_FORWARD) & ~blocked, fwd, pose[:2])
    dyaw = jnp.where(action == mp.TURN_LEFT, 1.0, jnp.where(action == mp.TURN_RIGHT, -1.0, 0.0))
    yaw = mp.wrap_angle(pose[2] + dyaw * math.radians(30.0))
    return jnp.concatenate([xy, yaw[None]]), blocked


def episode(start, goal, cfg, steps):
    """Closed loop of one episode; returns per-step arrived, bumps and poses."""
    K = intrinsics()

    def step(carry, _):
        state, pose = carry
        state = mp.update_map(state, render_depth(pose, K), camera_pose(pose), K, pose, cfg)
        state, action, info = mp.act(state, pose, goal, 0.0, False, cfg)
        new_pose, bumped = move(pose, action)
        return (state, new_pose), (info["arrived"], bumped, pose)

    _, out = jax.lax.scan(step, (mp.init(start, cfg), start), None, length=steps)
    return out


# ----------------------------------------------------------------------------- tests


def random_blocked(rng, n, density=0.25):
    raw = rng.random((n, n)) < density * 0.2
    return np.asarray(mp.inflate(jnp.asarray(raw), dataclasses.replace(SMALL, map_size=n)))


def test_distance_field_matches_dijkstra():
    rng = np.random.default_rng(0)
    field = jax.jit(mp.distance_field, static_argnums=2)
    for _ in range(4):
        blocked = random_blocked(rng, SMALL.map_size)
        goal = np.argwhere(~blocked)[rng.integers((~blocked).sum())]
        ours = np.asarray(field(jnp.asarray(blocked), jnp.asarray(goal, jnp.int32), SMALL))
        ref = dijkstra_field(blocked, goal, SMALL.resolution)
        np.testing.assert_array_equal(np.isinf(ours), np.isinf(ref))
        fin = np.isfinite(ref)
        np.testing.assert_allclose(ours[fin], ref[fin], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("sweeps_per_iter,window", [(1, 0), (3, 0), (2, 16)])
def test_cached_field_exact_at_agent_as_map_grows(sweeps_per_iter, window):
    """Warm starts (new obstacles, the agent's exempt cell moving) give the exact agent value,
    also when an iteration of the relaxation holds several sweeps, and with the window around
    the goal relaxed first; every cell within the exactness radius E holds its distance."""
    rng = np.random.default_rng(1)
    cfg = dataclasses.replace(SMALL, sweeps_per_iter=sweeps_per_iter, window=window)
    n = SMALL.map_size
    refresh = jax.jit(mp.refresh_field, static_argnums=5)
    state = mp.init(jnp.zeros(3), cfg)
    goal = np.array([n // 2, n // 2])
    obstacle = np.zeros((n, n), bool)
    for k in range(12):
        obstacle |= rng.random((n, n)) < 0.01
        agent = rng.integers(0, n, 2)
        if window and k % 3 == 2:  # a new goal, at times by the map's edge or corner
            goal = rng.integers(0, n, 2) if k != 8 else np.array([1, n - 2])
        blocked = np.array(mp.inflate(jnp.asarray(obstacle), cfg))
        blocked[agent[0], agent[1]] = False
        blocked[goal[0], goal[1]] = False
        state, _, converged = refresh(state, jnp.asarray(blocked), jnp.asarray(goal, jnp.int32),
                                      jnp.asarray(agent, jnp.int32), jnp.bool_(True), cfg)
        ref = dijkstra_field(blocked, goal, cfg.resolution)
        np.testing.assert_allclose(state.dist[agent[0], agent[1]], ref[agent[0], agent[1]],
                                   rtol=1e-5, atol=1e-5)
        d = np.asarray(state.dist)
        assert np.all(d[np.isfinite(d)] >= ref[np.isfinite(d)] - 1e-4), "not an upper bound"
        within = ref <= float(state.dist_exact)
        np.testing.assert_allclose(d[within], ref[within], rtol=1e-5, atol=1e-5)
        if converged:
            np.testing.assert_allclose(d, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("goal", [(20, 20), (2, 3), (37, 20)])
def test_window_then_map_proves_far_agents(goal):
    """A goal's window too small for the path (W = 10 on a 40-cell map): the map loop finishes
    what the window began, and the agent's value is exact with or without the window."""
    rng = np.random.default_rng(2)
    cfg = dataclasses.replace(SMALL, window=10, max_iters=200)
    blocked = np.array(random_blocked(rng, SMALL.map_size, 0.3))
    goal = np.asarray(goal)
    blocked[goal[0], goal[1]] = False
    ref = dijkstra_field(blocked, goal, cfg.resolution)
    reach = np.argwhere(np.isfinite(ref))
    agent = reach[np.argmax(ref[tuple(reach.T)])]  # the farthest reachable cell
    state, iters, _ = jax.jit(mp.refresh_field, static_argnums=5)(
        mp.init(jnp.zeros(3), cfg), jnp.asarray(blocked), jnp.asarray(goal, jnp.int32),
        jnp.asarray(agent, jnp.int32), jnp.bool_(True), cfg)
    np.testing.assert_allclose(state.dist[agent[0], agent[1]], ref[agent[0], agent[1]],
                               rtol=1e-5, atol=1e-5)
    origin, r = mp._window(jnp.asarray(goal, jnp.int32), SMALL.map_size, 10)
    assert np.all(np.asarray(origin) >= 0) and np.all(np.asarray(origin) <= 30)
    # every path of length <= r res from the goal stays in the window
    o = np.asarray(origin)
    cheb = np.max(np.abs(np.indices(blocked.shape) - goal[:, None, None]), axis=0)
    inside = np.zeros_like(blocked)
    inside[o[0]:o[0] + 10, o[1]:o[1] + 10] = True
    assert np.all(inside[cheb <= float(r)])
    # one edge (<= res sqrt 2) per sweep: the window's sweeps counted, none skipped
    assert int(iters) >= ref[agent[0], agent[1]] / (cfg.resolution * math.sqrt(2.0)) - 1


def test_window_must_not_be_negative():
    with pytest.raises(ValueError, match="window"):
        mp.PlannerConfig(window=-1)


def test_sweeps_per_iter_must_be_positive():
    with pytest.raises(ValueError, match="sweeps_per_iter"):
        mp.PlannerConfig(sweeps_per_iter=0)


@pytest.mark.parametrize("seed", range(3))
def test_update_map_matches_numpy(seed):
    rng = np.random.default_rng(seed)
    cfg = dataclasses.replace(mp.PlannerConfig(map_size=64), pixel_stride=2)
    K = intrinsics()
    upd = jax.jit(mp.update_map, static_argnums=5)
    start = jnp.asarray([rng.uniform(-2, 2), rng.uniform(-2, 2), 0.0], jnp.float32)
    state = mp.init(start, cfg)
    for k in range(3):
        pose = np.array([*(start[:2] + rng.uniform(-1, 1, 2)), rng.uniform(-np.pi, np.pi)],
                        np.float32)
        if k == 2:  # a blocked forward step: same pose as last time, last action forward
            state = state.replace(last_pose=jnp.asarray(pose), last_action=jnp.int32(1))
        T = camera_pose(jnp.asarray(pose))
        T = T.at[:3, 3].add(jnp.asarray(rng.uniform(-0.3, 0.3, 3), jnp.float32))
        depth = rng.uniform(0.0, 6.0, (H, W)).astype(np.float32)
        depth[rng.random((H, W)) < 0.2] = 0.0
        marked, ambiguous = numpy_marks(state, depth, np.asarray(T), np.asarray(K), pose, cfg)
        state = upd(state, jnp.asarray(depth), T, K, jnp.asarray(pose), cfg)
        ours = np.asarray(state.obstacle)
        assert marked.sum() > 50
        assert not np.any((ours != marked) & ~ambiguous)
        state = state.replace(obstacle=jnp.asarray(marked))


def test_action_rules():
    cfg = SMALL
    state = mp.init(jnp.zeros(3), cfg)
    act = jax.jit(mp.act, static_argnums=5)
    cases = [((1.5, 0.0), 0.0, False, mp.MOVE_FORWARD, False),
             ((0.0, 1.5), 0.0, False, mp.TURN_LEFT, False),
             ((0.0, -1.5), 0.0, False, mp.TURN_RIGHT, False),
             ((0.1, 0.0), 0.0, False, mp.IDLE_ACTION, True),
             ((0.1, 0.0), -1.2, True, mp.TURN_RIGHT, True),
             ((0.1, 0.0), 0.1, True, mp.IDLE_ACTION, True)]
    for goal, yaw, use_yaw, want, arrived in cases:
        _, action, info = act(state, jnp.zeros(3), jnp.asarray(goal), yaw, use_yaw, cfg)
        assert int(action) == want and bool(info["arrived"]) == arrived, (goal, yaw, use_yaw)
    # A goal inside a solid block snaps to the nearest free cell; one deep inside is unreachable.
    wall = state.obstacle.at[:, 25:].set(True)
    _, _, info = act(state.replace(obstacle=wall), jnp.zeros(3), jnp.asarray([0.8, 0.0]), 0.0,
                     False, cfg)
    assert not info["unreachable"] and np.isfinite(info["path_dist"])
    _, action, info = act(state.replace(obstacle=wall), jnp.zeros(3), jnp.asarray([1.9, 0.0]),
                          0.0, False, cfg)
    assert info["unreachable"] and int(action) == mp.IDLE_ACTION


def test_closed_loop_through_door_batched():
    cfg = mp.PlannerConfig(map_size=192)
    starts = jnp.array([[1.0, 1.0, 0.0], [0.8, 3.2, -1.0], [2.0, 2.0, 3.0], [3.0, 3.6, 1.5],
                        [1.0, 2.0, 1.57], [3.5, 0.4, 2.0], [0.5, 0.5, -2.5], [2.5, 1.8, 0.5]])
    goals = jnp.array([[7.0, 1.0], [6.0, 3.6], [7.5, 2.0], [5.2, 0.5], [7.5, 3.6], [6.0, 2.2],
                       [6.8, 0.5], [5.5, 3.5]])
    steps = 120
    run = jax.jit(jax.vmap(lambda s, g: episode(s, g, cfg, steps)))
    arrived, bumped, poses = run(starts, goals)
    assert run._cache_size() == 1
    arrived, bumped = np.asarray(arrived), np.asarray(bumped)
    assert arrived.any(axis=1).all(), f"not arrived: {np.flatnonzero(~arrived.any(axis=1))}"
    assert bumped.sum(axis=1).max() <= 3, bumped.sum(axis=1)


def numpy_descend(dist, blocked, agent, cfg):
    """descend's walk on the whole map in NumPy (inf / not free beyond the edge)."""
    n = dist.shape[0]
    ij = np.array(agent)
    for _ in range(int(round(cfg.lookahead / cfg.resolution))):
        def d(a, b):
            return dist[a, b] if 0 <= a < n and 0 <= b < n else np.inf

        def free(a, b):
            return 0 <= a < n and 0 <= b < n and not blocked[a, b]
        vals = []
        for k, (di, dj) in enumerate(mp._NEIGHBOURS):
            a, b = ij[0] + di, ij[1] + dj
            ok = free(ij[0] + di, ij[1]) and free(ij[0], ij[1] + dj)
            c = cfg.resolution * (math.sqrt(2.0) if k >= 4 else 1.0)
            vals.append(np.float32(d(a, b)) + np.float32(c) if ok else np.inf)
        k = int(np.argmin(vals))
        a, b = ij[0] + mp._NEIGHBOURS[k][0], ij[1] + mp._NEIGHBOURS[k][1]
        if d(a, b) < d(*ij) and np.isfinite(vals[k]):
            ij = np.array([a, b])
    return ij


def test_descend_matches_numpy_walk_also_at_the_map_edge():
    rng = np.random.default_rng(5)
    fn = jax.jit(mp.descend, static_argnums=3)
    n = SMALL.map_size
    for t in range(12):
        blocked = np.array(random_blocked(rng, n))
        goal = np.argwhere(~blocked)[rng.integers((~blocked).sum())]
        field = dijkstra_field(blocked, goal, SMALL.resolution).astype(np.float32)
        agent = rng.integers(0, n, 2) if t % 3 else np.array([0, rng.integers(n)])[::t % 2 * 2 - 1]
        blocked[agent[0], agent[1]] = False
        got = np.asarray(fn(jnp.asarray(field), jnp.asarray(blocked),
                            jnp.asarray(agent, jnp.int32), SMALL))
        np.testing.assert_array_equal(got, numpy_descend(field, blocked, agent, SMALL))


def test_inactive_refresh_keeps_the_cache():
    """No goal cell (active False): the cache comes back as it was, though the map changed."""
    rng = np.random.default_rng(7)
    n = SMALL.map_size
    refresh = jax.jit(mp.refresh_field, static_argnums=5)
    blocked = np.array(random_blocked(rng, n))
    goal, agent = np.argwhere(~blocked)[:2]
    args = (jnp.asarray(goal, jnp.int32), jnp.asarray(agent, jnp.int32))
    state, _, _ = refresh(mp.init(jnp.zeros(3), SMALL), jnp.asarray(blocked), *args,
                          jnp.bool_(True), SMALL)
    more = blocked | (rng.random((n, n)) < 0.05)
    after, iters, converged = refresh(state, jnp.asarray(more), *args, jnp.bool_(False), SMALL)
    for a, b in zip(jax.tree.leaves(after), jax.tree.leaves(state)):
        np.testing.assert_array_equal(a, b)
    assert int(iters) == 0 and not bool(converged)


def test_act_of_a_finished_episode_relaxes_nothing():
    """live False (a finished episode stepped with its batch): the field cache stays and no
    sweep is spent, where the same call live relaxes it."""
    cfg = SMALL
    state = mp.init(jnp.zeros(3), cfg)
    act = jax.jit(mp.act, static_argnums=5)
    goal = jnp.asarray([1.5, 0.5])
    live, _, info = act(state, jnp.zeros(3), goal, 0.0, False, cfg, True)
    assert int(info["iters"]) > 0 and np.isfinite(info["path_dist"])
    dead, _, info = act(state, jnp.zeros(3), goal, 0.0, False, cfg, False)
    assert int(info["iters"]) == 0
    for name in ("dist", "dist_exact", "dist_goal", "dist_blocked"):
        np.testing.assert_array_equal(getattr(dead, name), getattr(state, name))
