"""Point-goal controller from the agent's own depth: occupancy grid, shortest path, four actions.

One episode, pure functions over ``PlannerState``; jit with ``cfg`` static and vmap outside.

Grid: ``cfg.map_size`` square cells of ``cfg.resolution`` m, centred on the episode's start (the
agent knows nothing else). World (x, y) of cell [i, j] is ``origin + ((j + 0.5) res, (i + 0.5)
res)``: rows follow y, columns follow x (as ``sims/navgrid``). A cell is an obstacle once a depth
point with world z in [z_min, z_max] falls in it, or a forward step into it was blocked. Unknown
cells count as free (optimistic planning); obstacles are inflated by ``inflation_radius``; the
agent's own cell is never blocked, so it can always leave it.

Path graph (the tests' scipy reference builds the same one): nodes are free cells; 4-neighbour
edges cost ``res``; a diagonal edge costs ``res * sqrt(2)`` and exists only when both cells it
passes between are free too (no corner cutting). The distance field to the goal cell is found by
Jacobi relaxation from upper bounds, warm-started from the cached field (see ``refresh_field``).

Actions (DESIGN.md): STOP 0 (never emitted here: the caller decides), MOVE_FORWARD 1, TURN_LEFT 2,
TURN_RIGHT 3. ``IDLE_ACTION`` (TURN_LEFT, a look-around) is returned when there is nothing to do:
arrived (and aligned) or no path.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from flax import struct

import sparse_batch

MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = 1, 2, 3
IDLE_ACTION = TURN_LEFT
NO_ACTION = -1  # ``last_action`` before the first step

# (di, dj) of the 8 neighbours; the first four are axial.
_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1))


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Static controller settings (shapes, loop bounds): pass as a static jit argument."""

    resolution: float = 0.1  # m per cell
    map_size: int = 192  # N: cells per side (19.2 m at 0.1 m)
    z_min: float = 0.1  # m: world z band whose points are obstacles (the floor is z = 0)
    z_max: float = 1.0
    inflation_radius: float = 0.25  # m: agent radius 0.18 + margin for cell quantisation
    depth_max: float = 5.0  # m: points beyond are ignored (0 means no return)
    pixel_stride: int = 4  # project every n-th pixel in both image axes
    max_iters: int = 48  # relaxation sweeps per ``act`` at most (rounded up to whole iterations)
    # Sweeps per iteration of the relaxation loop: each iteration pays a fixed cost (the loop's
    # predicate; under sparse_batch the gather and scatter of the episodes still relaxing) that
    # several sweeps share, at the price of up to sweeps_per_iter - 1 sweeps past the stop.
    sweeps_per_iter: int = 2
    # Under vmap over at least this many episodes, sweep only the episodes still relaxing
    # (sparse_batch.while_loop); smaller batches sweep every episode until the slowest is done
    # (a smaller program; beyond any batch: the benchmarks' reference path).
    sparse_min_batch: int = 32
    # ... gathered into the smallest of the blocks batch, 1/2, ..., 1/2^(levels - 1) of it
    # (sparse_batch.tiers): most episodes stop after a few sweeps, a few need the whole
    # budget, so the episodes still sweeping fall through every size; halving blocks hold at
    # most twice them (blocks of 1/8: up to 8x), and a sweep is small code to repeat per level.
    sparse_levels: int = 6
    sparse_ratio: int = 2
    # W: cells per side of the window around the goal cell that is relaxed first; the whole map
    # is swept only where that does not prove the agent's value (``refresh_field``). 0: off.
    window: int = 128
    turn_tolerance: float = math.radians(15.0)  # half of the 30 deg turn
    stop_radius: float = 0.25  # m: arrived within this of the goal
    lookahead: float = 0.4  # m: waypoint distance along the path
    snap_radius: float = 1.0  # m: a goal on an obstacle moves to the nearest free cell this near
    bump_distance: float = 0.3  # m: a blocked forward step marks obstacles this far ahead
    bump_halfwidth: float = 0.1  # m: ... and this far to either side

    def __post_init__(self):
        if self.sweeps_per_iter < 1:
            raise ValueError(f"sweeps_per_iter must be >= 1, got {self.sweeps_per_iter}")
        if self.window < 0:
            raise ValueError(f"window must be >= 0 (0: off), got {self.window}")


@struct.dataclass
class PlannerState:
    """Per-episode controller memory.

    Attributes:
      origin: (2,) float32 world (x, y) of the grid corner, m.
      obstacle: (N, N) bool obstacle evidence (depth hits in the z band, bumps).
      last_pose: (3,) float32 pose (x, y, yaw) at the last ``act``.
      last_action: () int32 action returned by the last ``act`` (``NO_ACTION`` at start).
      dist: (N, N) float32 cached distance field to ``dist_goal``, m (inf: not reached); every
        finite value is the length of a real path on ``dist_blocked``'s graph.
      dist_blocked: (N, N) bool blocked cells the cache was computed on.
      dist_goal: (2,) int32 goal cell [i, j] of the cache ((-1, -1): none).
      dist_exact: () float32 E: every cell whose true distance is <= E holds it exactly.
    """

    origin: jax.Array
    obstacle: jax.Array
    last_pose: jax.Array
    last_action: jax.Array
    dist: jax.Array
    dist_blocked: jax.Array
    dist_goal: jax.Array
    dist_exact: jax.Array


def init(start_pose, cfg: PlannerConfig) -> PlannerState:
    """Empty map centred on ``start_pose`` (3,) (x, y, yaw)."""
    n = cfg.map_size
    start_pose = jnp.asarray(start_pose, jnp.float32)
    return PlannerState(
        origin=start_pose[:2] - 0.5 * n * cfg.resolution,
        obstacle=jnp.zeros((n, n), bool),
        last_pose=start_pose,
        last_action=jnp.int32(NO_ACTION),
        dist=jnp.full((n, n), jnp.inf, jnp.float32),
        dist_blocked=jnp.zeros((n, n), bool),
        dist_goal=jnp.full((2,), -1, jnp.int32),
        dist_exact=jnp.float32(0.0),
    )


def world_to_cell(xy, origin, cfg: PlannerConfig):
    """(..., 2) world xy -> (..., 2) int32 [i, j] (unclipped: may lie outside the grid)."""
    ji = jnp.floor((xy - origin) / cfg.resolution).astype(jnp.int32)
    return ji[..., ::-1]


def cell_to_world(ij, origin, cfg: PlannerConfig):
    """(..., 2) [i, j] -> (..., 2) float32 world xy of the cell centre."""
    return origin + (ij[..., ::-1].astype(jnp.float32) + 0.5) * cfg.resolution


def project_depth(depth, T_wc, K, cfg: PlannerConfig):
    """Strided depth pixels -> world points.

    Args:
      depth: (H, W) z-depth, m (0: no return).  T_wc: (4, 4) camera-to-world.  K: (3, 3).
    Returns:
      points: (P, 3) world, m, P = ceil(H/s) ceil(W/s); valid: (P,) bool (0 < depth <= max).
    """
    s = cfg.pixel_stride
    d = depth[::s, ::s]
    u = (jnp.arange(0, depth.shape[1], s) + 0.5 - K[0, 2]) / K[0, 0]
    v = (jnp.arange(0, depth.shape[0], s) + 0.5 - K[1, 2]) / K[1, 1]
    x, y = u[None, :] * d, v[:, None] * d
    # Written out rather than as a (P, 3) @ (3, 3) matmul: ~20x faster on CPU under vmap.
    points = jnp.stack([T_wc[r, 0] * x + T_wc[r, 1] * y + T_wc[r, 2] * d + T_wc[r, 3]
                        for r in range(3)], -1).reshape(-1, 3)
    valid = ((d > 0.0) & (d <= cfg.depth_max)).reshape(-1)
    return points, valid


def mark_cells(obstacle, xy, valid, origin, cfg: PlannerConfig):
    """Sets the cells holding the valid (P, 2) points ``xy``; points off the grid are dropped."""
    n = cfg.map_size
    ij = world_to_cell(xy, origin, cfg)
    inside = jnp.all((ij >= 0) & (ij < n), axis=-1)
    flat = jnp.where(valid & inside, ij[:, 0] * n + ij[:, 1], n * n)
    return obstacle.reshape(-1).at[flat].set(True, mode="drop").reshape(n, n)


def bump_points(pose, cfg: PlannerConfig):
    """(3, 2) world xy just ahead of ``pose``: where a blocked forward step must have hit."""
    f = jnp.stack([jnp.cos(pose[2]), jnp.sin(pose[2])])
    left = jnp.stack([-f[1], f[0]])
    side = jnp.array([-1.0, 0.0, 1.0])[:, None] * cfg.bump_halfwidth
    return pose[:2] + cfg.bump_distance * f + side * left


def update_map(state: PlannerState, depth, T_wc, K, pose, cfg: PlannerConfig) -> PlannerState:
    """Adds one frame's obstacle evidence, and a bump mark if the last forward step was blocked.

    Args:
      depth: (H, W) z-depth, m.  T_wc: (4, 4).  K: (3, 3).  pose: (3,) current (x, y, yaw).
    """
    points, valid = project_depth(depth, T_wc, K, cfg)
    valid &= (points[:, 2] >= cfg.z_min) & (points[:, 2] <= cfg.z_max)
    obstacle = mark_cells(state.obstacle, points[:, :2], valid, state.origin, cfg)
    # No sliding: a blocked step leaves the pose exactly unchanged, so a tiny threshold suffices.
    bumped = (state.last_action == MOVE_FORWARD) & (
        jnp.linalg.norm(pose[:2] - state.last_pose[:2]) < 1e-3)
    obstacle = mark_cells(obstacle, bump_points(pose, cfg), jnp.full((3,), bumped),
                          state.origin, cfg)
    return state.replace(obstacle=obstacle)


def _shift(a, di, dj, fill):
    """b[i, j] = a[i + di, j + dj], ``fill`` outside (di, dj in {-1, 0, 1} or a static offset)."""
    r = max(abs(di), abs(dj))
    p = jnp.pad(a, r, constant_values=fill)
    n0, n1 = a.shape
    return p[r + di:r + di + n0, r + dj:r + dj + n1]


def inflate(obstacle, cfg: PlannerConfig):
    """(N, N) bool: cells whose centre lies within ``inflation_radius`` of an obstacle cell's."""
    r = cfg.inflation_radius / cfg.resolution
    k = int(math.floor(r))
    out = obstacle
    for di in range(-k, k + 1):
        for dj in range(-k, k + 1):
            if (di, dj) != (0, 0) and di * di + dj * dj <= r * r:
                out = out | _shift(obstacle, di, dj, False)
    return out


def diagonal_ok(free):
    """(4, N, N) bool: for each diagonal neighbour in ``_NEIGHBOURS[4:]``, whether the edge from
    it into the cell avoids corner cutting (both cells beside the diagonal are free)."""
    return jnp.stack([_shift(free, di, 0, False) & _shift(free, 0, dj, False)
                      for di, dj in _NEIGHBOURS[4:]])


def relax(dist, free, diag, cfg: PlannerConfig):
    """One Jacobi sweep: dist <- min(dist, min over graph neighbours (dist_nb + edge))."""
    p = jnp.pad(dist, 1, constant_values=jnp.inf)
    n0, n1 = dist.shape

    def nb(di, dj):
        return p[1 + di:1 + di + n0, 1 + dj:1 + dj + n1]

    # Min first, add once per group: exact in floating point and ~2x faster on CPU.
    axial = functools.reduce(jnp.minimum, [nb(di, dj) for di, dj in _NEIGHBOURS[:4]])
    diagonal = functools.reduce(jnp.minimum, [jnp.where(ok, nb(di, dj), jnp.inf)
                                              for ok, (di, dj) in zip(diag, _NEIGHBOURS[4:])])
    best = jnp.minimum(axial + cfg.resolution, diagonal + cfg.resolution * math.sqrt(2.0))
    return jnp.where(free, jnp.minimum(dist, best), jnp.inf)


def distance_field(blocked, goal_ij, cfg: PlannerConfig):
    """(N, N) float32 exact distance field to ``goal_ij`` on ``blocked`` (relaxed to convergence).

    For one-off queries (e.g. reachability of a far point); ``act`` uses the cheaper cached path.
    """
    free = ~blocked
    diag = diagonal_ok(free)
    start = jnp.full(blocked.shape, jnp.inf, jnp.float32).at[goal_ij[0], goal_ij[1]].set(0.0)

    def body(c):
        d, _ = c
        new = relax(d, free, diag, cfg)
        return new, jnp.any(new < d)

    return jax.lax.while_loop(lambda c: c[1], body, (start, jnp.bool_(True)))[0]


def warm_start(state: PlannerState, blocked, goal_ij, cfg: PlannerConfig):
    """Initial upper bounds and exactness radius E for the field on ``blocked`` to ``goal_ij``.

    Invariant: every cell whose true distance is <= E holds it exactly. A new goal restarts from
    the goal alone (E = 0). Otherwise the graph changed by newly blocked cells B and newly freed
    cells F (the agent's exempt cell moves):
    - a cached value below m = min over B of the cached value was realised by a path of smaller
      values, so it avoids B and stays a valid upper bound; larger values are dropped;
    - a path through F first enters it from a cell whose old distance is at least
      min(cached, E), so no path shorter than L = min over F of (min neighbour bound + res) uses F;
    hence E' = min(E, m, L) - eps.
    Returns (dist (N, N), E ()).
    """
    cold = jnp.any(goal_ij != state.dist_goal)
    m = jnp.min(jnp.where(blocked & ~state.dist_blocked, state.dist, jnp.inf))
    lower = jnp.minimum(state.dist, state.dist_exact)
    freed = ~blocked & state.dist_blocked
    # min over freed cells of their neighbours' bounds, read as the neighbours of freed cells:
    # shifting one bool map is cheaper than eight float ones
    beside = functools.reduce(jnp.logical_or, [_shift(freed, di, dj, False)
                                               for di, dj in _NEIGHBOURS])
    reach = jnp.min(jnp.where(beside, lower, jnp.inf))
    warm = jnp.where((state.dist < m) & ~blocked, state.dist, jnp.inf)
    warm_e = jnp.minimum(state.dist_exact, jnp.minimum(m, reach + cfg.resolution) - 1e-3)
    fresh = jnp.full_like(state.dist, jnp.inf).at[goal_ij[0], goal_ij[1]].set(0.0)
    return jnp.where(cold, fresh, warm), jnp.where(cold, 0.0, warm_e)


def _window(goal_ij, n: int, w: int):
    """(origin (2,) int32, r ()): the W x W window around ``goal_ij`` (clipped into the N x N
    map) and its reach r, the fewest cells from the goal to a window edge that is not the
    map's (inf when the window is the map). Every path of length <= r res from the goal stays
    in the window: each edge moves one cell at most and costs res at least."""
    origin = jnp.clip(goal_ij - w // 2, 0, n - w)
    lo = jnp.where(origin > 0, goal_ij - origin, jnp.inf)
    hi = jnp.where(origin + w < n, origin + w - 1 - goal_ij, jnp.inf)
    return origin, jnp.minimum(jnp.min(lo), jnp.min(hi))


def _relax_loop(dist, exact, iters, free, agent_ij, agent_in, active, cap,
                cfg: PlannerConfig):
    """Jacobi sweeps of ``dist`` on ``free`` until dist[agent] <= E (never where ``agent_in``
    is False: the agent lies outside these cells), a sweep changes nothing, E reaches ``cap``
    (m) or the sweep budget ends. Returns (dist, E, iters, changed)."""
    def cond(consts, c):
        _, agent_ij, agent_in, active, cap = consts
        d, e, it, changed = c
        proven = agent_in & (d[agent_ij[0], agent_ij[1]] <= e)
        return active & changed & ~proven & (e < cap) & (it < cfg.max_iters)

    def body(consts, c):
        free, cap = consts[0], consts[-1]
        d, e, it, _ = c
        # diagonal_ok per iteration rather than as a constant: one bool map to gather into
        # each smaller block instead of five (chosen when the loop gathered its constants
        # every iteration; now it does so once per block size, and a constant is untried).
        diag = diagonal_ok(free)
        for _ in range(cfg.sweeps_per_iter):
            d, prev = relax(d, free, diag, cfg), d
        # Only the last sweep decides convergence: a fixed point changes nothing.
        k = cfg.sweeps_per_iter
        return d, jnp.minimum(e + k * cfg.resolution, cap), it + k, jnp.any(d < prev)

    # Under vmap only the episodes still relaxing are swept (sparse_batch): the batch no longer
    # pays its slowest episode's sweeps (a new goal: up to max_iters) in every episode.
    return sparse_batch.while_loop(cond, body, (dist, exact, iters, jnp.bool_(True)),
                                   (free, agent_ij, agent_in, active, cap),
                                   min_batch=cfg.sparse_min_batch, levels=cfg.sparse_levels,
                                   ratio=cfg.sparse_ratio)


def refresh_field(state: PlannerState, blocked, goal_ij, agent_ij, active, cfg: PlannerConfig):
    """Relaxes the cached field until the agent's value is exact, it converges, or the budget ends.

    After each sweep E grows by one axial edge (a cell at true distance <= E + res has its
    shortest-path predecessor within E), so the loop stops once dist[agent] <= E; a sweep that
    changes nothing means the whole field is exact (E = inf), which is how ``unreachable`` is
    proven. Far cells may stay upper bounds; later calls continue from them.

    The sweeps run on the ``cfg.window`` cells around the goal first (the map is N^2, most of
    it far from goal and agent): with reach r (``_window``) every path of length <= r res from
    the goal lies inside, so there E grows as on the map, one edge per sweep, up to r res. Only
    where that does not prove the agent's value (the agent outside or farther) is the whole
    map swept, from the window's result, so an agent's value is proven after as many sweeps
    as without the window, most of them W^2 cells instead of N^2. Sweeps of either kind only
    lower values to lengths of real paths, so every finite value stays one.

    Args:
      blocked: (N, N) bool.  goal_ij, agent_ij: (2,) int32 cells.  active: () bool, False
      keeps the cache as it was (no goal cell: a field to it would mean nothing).
    Returns:
      (state with the new cache, sweeps used () int32, converged () bool).
    """
    with jax.named_scope("warm_start"):
        dist, exact = warm_start(state, blocked, goal_ij, cfg)
        # fused into warm_start's own pass over the map: no second one to keep an old cache
        dist = jnp.where(active, dist, state.dist)
        exact = jnp.where(active, exact, state.dist_exact)
    iters, n, w = jnp.int32(0), cfg.map_size, cfg.window
    if 0 < w < n:
        with jax.named_scope("relax_window"):
            origin, reach = _window(goal_ij, n, w)
            local = agent_ij - origin
            inside = jnp.all((local >= 0) & (local < w))
            d_w, exact, iters, _ = _relax_loop(
                jax.lax.dynamic_slice(dist, origin, (w, w)), exact, iters,
                jax.lax.dynamic_slice(~blocked, origin, (w, w)), jnp.clip(local, 0, w - 1),
                inside, active, reach * cfg.resolution, cfg)
            dist = jax.lax.dynamic_update_slice(dist, d_w, origin)
    with jax.named_scope("relax"):
        dist, exact, iters, changed = _relax_loop(dist, exact, iters, ~blocked, agent_ij,
                                                  jnp.bool_(True), active,
                                                  jnp.float32(jnp.inf), cfg)
    # A window loop that proved the agent's value leaves the map loop nothing to do: its first
    # test fails, and ``changed`` stays True (no sweep proved convergence).
    converged = ~changed
    state = state.replace(dist=dist, dist_blocked=jnp.where(active, blocked, state.dist_blocked),
                          dist_goal=jnp.where(active, goal_ij, state.dist_goal),
                          dist_exact=jnp.where(converged, jnp.inf, exact))
    return state, iters, converged


def snap_goal(blocked, goal_xy, origin, cfg: PlannerConfig):
    """Nearest free cell to ``goal_xy`` within ``snap_radius`` (the goal's own cell when free).

    The goal is clipped into the grid first. Returns (goal_ij (2,) int32, ok () bool).
    """
    n, s = cfg.map_size, int(round(cfg.snap_radius / cfg.resolution))
    g = jnp.clip(world_to_cell(goal_xy, origin, cfg), 0, n - 1)
    win = jax.lax.dynamic_slice(jnp.pad(blocked, s, constant_values=True), (g[0], g[1]),
                                (2 * s + 1, 2 * s + 1))
    off = jnp.stack(jnp.meshgrid(jnp.arange(-s, s + 1), jnp.arange(-s, s + 1), indexing="ij"), -1)
    cells = g + off
    d2 = jnp.sum((cell_to_world(cells, origin, cfg) - goal_xy) ** 2, -1)
    d2 = jnp.where(win | (jnp.sum(off ** 2, -1) > s * s), jnp.inf, d2)
    k = jnp.argmin(d2)
    return cells.reshape(-1, 2)[k], jnp.isfinite(d2.reshape(-1)[k])


def descend(dist, blocked, agent_ij, cfg: PlannerConfig):
    """Follows the field's shortest-path predecessors from the agent for ~``lookahead``.

    Returns the waypoint cell (2,) int32 (the goal cell if reached sooner, the agent's cell if the
    agent has no finite neighbour). Reads only the cells the walk can reach (a window of the
    map around the agent): a copy of the whole N^2 map per step would cost more than the walk.
    """
    steps_n = int(round(cfg.lookahead / cfg.resolution))
    diag_cost = cfg.resolution * math.sqrt(2.0)
    steps = jnp.array(_NEIGHBOURS, jnp.int32)
    cost = jnp.array([cfg.resolution] * 4 + [diag_cost] * 4, jnp.float32)
    # the walk stays within steps_n cells of the agent and reads one cell beyond
    size = min(2 * steps_n + 3, cfg.map_size)
    origin = jnp.clip(agent_ij - (steps_n + 1), 0, cfg.map_size - size)
    # padded by one: cells off the map read as inf / not free, as beyond the map's edge
    dp = jnp.pad(jax.lax.dynamic_slice(dist, origin, (size, size)), 1,
                 constant_values=jnp.inf)
    fp = jnp.pad(jax.lax.dynamic_slice(~blocked, origin, (size, size)), 1,
                 constant_values=False)

    def step(_, ij):
        loc = ij - origin
        d3 = jax.lax.dynamic_slice(dp, (loc[0], loc[1]), (3, 3))
        f3 = jax.lax.dynamic_slice(fp, (loc[0], loc[1]), (3, 3))
        nb = d3[steps[:, 0] + 1, steps[:, 1] + 1]
        corner_ok = f3[steps[:, 0] + 1, 1] & f3[1, steps[:, 1] + 1]
        val = jnp.where(corner_ok, nb + cost, jnp.inf)
        k = jnp.argmin(val)
        better = nb[k] < d3[1, 1]
        return jnp.where(better & jnp.isfinite(val[k]), ij + steps[k], ij)

    return jax.lax.fori_loop(0, steps_n, step, agent_ij)


def wrap_angle(a):
    """Angle to (-pi, pi]."""
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


def steer(error, tolerance):
    """MOVE_FORWARD within ``tolerance``, else the turn that reduces the heading ``error``
    (rad)."""
    turn = jnp.where(error > 0.0, TURN_LEFT, TURN_RIGHT)
    return jnp.where(jnp.abs(error) < tolerance, MOVE_FORWARD, turn)


def act(state: PlannerState, pose, goal_xy, goal_yaw, use_yaw, cfg: PlannerConfig,
        live=True):
    """One controller step toward ``goal_xy`` (2,) m, then (if ``use_yaw``) ``goal_yaw`` rad.

    ``live``: () bool, False for an episode whose step is computed only to be thrown away (a
    finished one in a batch stepped as a whole): its field is not relaxed, so that under vmap
    the relaxation's sparse loop leaves it out.

    Returns:
      state, action () int32 (never STOP), info dict: ``arrived`` () bool (within
      ``stop_radius`` of the goal, or of its snapped free cell when it lay on an obstacle),
      ``aligned`` () bool (arrived and, if ``use_yaw``, yaw within tolerance: nothing left to do),
      ``unreachable`` () bool (proven: no free cell near the goal or no path on the map),
      ``path_dist`` () float32 m from the agent's cell to the goal cell (inf: none known),
      ``iters`` () int32 relaxation sweeps spent.
    """
    pose = jnp.asarray(pose, jnp.float32)
    goal_xy = jnp.asarray(goal_xy, jnp.float32)
    n = cfg.map_size
    agent_ij = jnp.clip(world_to_cell(pose[:2], state.origin, cfg), 0, n - 1)
    with jax.named_scope("inflate"):
        blocked = inflate(state.obstacle, cfg).at[agent_ij[0], agent_ij[1]].set(False)
    goal_ij, goal_ok = snap_goal(blocked, goal_xy, state.origin, cfg)
    # without a goal cell the cache stays as it was
    state, iters, converged = refresh_field(state, blocked, goal_ij, agent_ij, goal_ok & live,
                                            cfg)
    path_dist = jnp.where(goal_ok, state.dist[agent_ij[0], agent_ij[1]], jnp.inf)

    snapped = jnp.any(goal_ij != world_to_cell(goal_xy, state.origin, cfg))
    goal_pt = jnp.where(snapped, cell_to_world(goal_ij, state.origin, cfg), goal_xy)
    arrived = goal_ok & ((jnp.linalg.norm(goal_xy - pose[:2]) <= cfg.stop_radius)
                         | (snapped & (path_dist <= cfg.stop_radius)))
    unreachable = ~arrived & (~goal_ok | (jnp.isinf(path_dist) & converged))

    with jax.named_scope("descend"):
        way = descend(state.dist, blocked, agent_ij, cfg)
    target = jnp.where(jnp.all(way == goal_ij), goal_pt, cell_to_world(way, state.origin, cfg))
    delta = target - pose[:2]
    path_err = wrap_angle(jnp.arctan2(delta[1], delta[0]) - pose[2])
    yaw_err = wrap_angle(goal_yaw - pose[2])
    aligned = arrived & (~use_yaw | (jnp.abs(yaw_err) < cfg.turn_tolerance))
    action = steer(jnp.where(arrived, yaw_err, path_err), cfg.turn_tolerance)
    # A yaw error within tolerance yields MOVE_FORWARD from steer: idle instead.
    action = jnp.where(aligned | unreachable | (~arrived & jnp.isinf(path_dist)), IDLE_ACTION,
                       action)
    action = action.astype(jnp.int32)
    state = state.replace(last_pose=pose, last_action=action)
    info = dict(arrived=arrived, aligned=aligned, unreachable=unreachable,
                path_dist=path_dist, iters=iters)
    return state, action, info
