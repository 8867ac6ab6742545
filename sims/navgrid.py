"""Navigable grid, geodesic distance fields and object view points of one house (jnp, on device).

Everything here is written for ONE house; batch with ``jax.vmap`` outside. The grid has a fixed
shape (``NavGridConfig.shape``) so that houses of one ``HouseSpec`` stack. Grid frame: the origin
is the house corner ``house.bounds[:2]``; cell [i, j] (row i, column j) has its centre at
``x = origin[0] + (j + 0.5) res``, ``y = origin[1] + (i + 0.5) res``.

The navigation graph (the one every distance in sims is measured on, and the one the tests rebuild
for scipy's Dijkstra):
  * nodes: navigable cells;
  * edges: the 8 neighbours of a cell; an orthogonal edge costs ``res``, a diagonal edge costs
    ``res * sqrt(2)`` and exists only when both orthogonal cells it passes between are navigable
    (no corner cutting);
  * undirected, so a field from a set of sources is also the distance from any cell to that set.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from sims.house import House, box_bounds
from sims.raycast import cast_rays

# Neighbour offsets (di, dj) of the 8-connected grid: 4 orthogonal, then 4 diagonal.
_OFFSETS = ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1))


@dataclasses.dataclass(frozen=True)
class NavGridConfig:
    """Static grid settings (they decide shapes and loop bounds, so they are never traced).

    Attributes:
      resolution: cell side, m.
      shape: (Hg, Wg) cells; fixed so that grids of different houses batch.
      agent_radius, agent_height, agent_clearance: m; the agent's capsule (``sims.mjcf``): this
        radius about a vertical axis from agent_clearance + agent_radius to agent_height -
        agent_radius, so it spans (agent_clearance, agent_height). A cell is navigable where
        the capsule at its centre touches no box.
      view_radius: m; view points lie within this xy distance of the object's footprint.
      camera_height: m; height of the visibility rays' origin.
      view_window: cells; side of the square around each object searched for view points. It
        must cover the footprint plus ``view_radius`` on every side (52 cells = 5.2 m: objects up
        to 3.2 m wide at 0.1 m resolution; the generator's widest, a counter, is 2.8 m).
    """

    resolution: float = 0.1
    shape: tuple[int, int] = (160, 160)
    agent_radius: float = 0.18
    agent_height: float = 0.88
    agent_clearance: float = 0.05
    view_radius: float = 1.0
    camera_height: float = 0.88
    view_window: int = 52


def cell_centers(origin, shape, res):
    """World (x, y) of every cell centre.

    Args:
      origin: (2,) world (x, y) of the grid corner, m.  shape: (Hg, Wg).  res: cell side, m.
    Returns:
      (Hg, Wg, 2) float32 centres, m.
    """
    return _centers(origin, jnp.arange(shape[0]), jnp.arange(shape[1]), res)


def _centers(origin, rows, cols, res):
    """(len(rows), len(cols), 2) world (x, y) centres of the given row and column indices."""
    x = origin[0] + (cols + 0.5) * res
    y = origin[1] + (rows + 0.5) * res
    xx, yy = jnp.meshgrid(x, y)
    return jnp.stack([xx, yy], axis=-1).astype(jnp.float32)


def world_to_cell(xy, origin, res):
    """Cell [i, j] (row, column) containing world points; may lie outside the grid.

    Args:
      xy: (..., 2) world (x, y), m.  origin: (2,) grid corner, m.  res: cell side, m.
    Returns:
      (..., 2) int32 [i, j].
    """
    j = jnp.floor((xy[..., 0] - origin[0]) / res)
    i = jnp.floor((xy[..., 1] - origin[1]) / res)
    return jnp.stack([i, j], axis=-1).astype(jnp.int32)


def rect_distance(p, rect):
    """xy distance from points to axis-aligned rectangles (0 inside), broadcasting.

    Args:
      p: (..., 2) points, m.  rect: (..., 4) [xmin, ymin, xmax, ymax], m.
    Returns:
      (...) float32 distance, m.
    """
    dx = jnp.maximum(jnp.maximum(rect[..., 0] - p[..., 0], p[..., 0] - rect[..., 2]), 0.0)
    dy = jnp.maximum(jnp.maximum(rect[..., 1] - p[..., 1], p[..., 1] - rect[..., 3]), 0.0)
    return jnp.sqrt(dx * dx + dy * dy)


def axis_gap(house: House, cfg: NavGridConfig):
    """(G,) float32 z gap, m, between each box's z-range and the axis of the agent's capsule
    (0 where they overlap)."""
    lo, hi = box_bounds(house)
    z0, z1 = cfg.agent_clearance + cfg.agent_radius, cfg.agent_height - cfg.agent_radius
    return jnp.maximum(jnp.maximum(lo[:, 2] - z1, z0 - hi[:, 2]), 0.0)


def blocking_boxes(house: House, cfg: NavGridConfig):
    """(G,) bool: valid boxes the agent's capsule can touch, those whose z-range overlaps
    (agent_clearance, agent_height) (not the floor slab or the ceiling)."""
    return house.box_valid & (axis_gap(house, cfg) < cfg.agent_radius)


def navigable(house: House, cfg: NavGridConfig):
    """(Hg, Wg) bool: cell centre inside a valid room where the agent's capsule touches no box:
    for every blocking box, hypot(xy distance to its footprint, ``axis_gap``) > agent_radius.
    That is ``sims.world.collides``'s test, so the physics lets the agent stand at exactly the
    navigable cell centres. Beside a low box (a shower tray) the capsule's rounded end lets the
    agent come closer than agent_radius, here as in the physics."""
    c = cell_centers(house.bounds[:2], cfg.shape, cfg.resolution)[:, :, None, :]
    r = house.room_rect
    in_room = ((c[..., 0] >= r[:, 0]) & (c[..., 0] <= r[:, 2])
               & (c[..., 1] >= r[:, 1]) & (c[..., 1] <= r[:, 3]) & house.room_valid)
    lo, hi = box_bounds(house)
    footprint = jnp.concatenate([lo[:, :2], hi[:, :2]], axis=-1)  # (G, 4)
    blocking, gap = blocking_boxes(house, cfg), axis_gap(house, cfg)
    cell = c[:, :, 0, :]

    # One box at a time: as a min over an (Hg, Wg, G) array of distances, this was one
    # reduction fusion that took 14 s of GPU compile for 64 hm3d-like houses on an H100 (0.4 s
    # as this loop, the same grids; BENCHMARKS.md).
    def clear_of(g, free):
        touches = jnp.hypot(rect_distance(cell, footprint[g]), gap[g]) <= cfg.agent_radius
        return free & ~(blocking[g] & touches)

    return jax.lax.fori_loop(0, footprint.shape[0], clear_of, jnp.any(in_room, axis=-1))


def shift(a, di, dj, fill):
    """b[i, j] = a[i + di, j + dj], ``fill`` where that index leaves the grid."""
    h, w = a.shape
    p = jnp.pad(a, 1, constant_values=fill)
    return p[1 + di:1 + di + h, 1 + dj:1 + dj + w]


def _edges(nav):
    """(8, Hg, Wg) bool edge masks (order ``_OFFSETS``): edge k leaves [i, j] to its k-th
    neighbour when both ends are navigable and, for a diagonal, both cells it cuts past are."""
    masks = []
    for di, dj in _OFFSETS:
        e = nav & shift(nav, di, dj, False)
        if di and dj:  # no corner cutting
            e = e & shift(nav, di, 0, False) & shift(nav, 0, dj, False)
        masks.append(e)
    return jnp.stack(masks)


def min_plus_scan(x, c):
    """Left-to-right relaxation along the last axis: x_j <- min(x_j, x_{j-1} + c_j) in sequence.

    ``c_j`` is the cost of the edge (j-1 -> j), inf where there is none. Each element is the map
    f_j(y) = min(y + c_j, x_j); maps compose associatively, so one ``associative_scan`` does the
    whole sequential sweep in log depth.
    """
    def compose(e1, e2):  # e1 earlier, e2 later
        return e1[0] + e2[0], jnp.minimum(e1[1] + e2[0], e2[1])

    return jax.lax.associative_scan(compose, (c, x), axis=-1)[1]


def _down_sweep(d, e, res):
    """One top-to-bottom Gauss-Seidel sweep: row i takes its N, NW, NE neighbours from the
    already updated row i-1, then relaxes along itself both ways.

    d: (Hg, Wg) distances.  e: (8, Hg, Wg) edge masks in ``_OFFSETS`` order.
    """
    inf = jnp.float32(jnp.inf)
    diag = res * 2.0 ** 0.5
    c_w = jnp.where(e[2], res, inf)  # edge j-1 <-> j of each row
    c_e = jnp.where(e[3], res, inf)  # edge j <-> j+1

    def row(prev, xs):
        x, n, nw, ne, cw, ce = xs
        from_nw = jnp.concatenate([inf[None], prev[:-1]])  # prev[j - 1]
        from_ne = jnp.concatenate([prev[1:], inf[None]])  # prev[j + 1]
        x = jnp.minimum(x, jnp.where(n, prev + res, inf))
        x = jnp.minimum(x, jnp.where(nw, from_nw + diag, inf))
        x = jnp.minimum(x, jnp.where(ne, from_ne + diag, inf))
        x = min_plus_scan(x, cw)
        x = min_plus_scan(x[::-1], ce[::-1])[::-1]
        return x, x

    init = jnp.full(d.shape[1:], inf)
    return jax.lax.scan(row, init, (d, e[0], e[4], e[5], c_w, c_e))[1]


def geodesic(nav, sources, res, max_iters=None):
    """Multi-source shortest-path distance on the navigation graph (see the module docstring).

    A Gauss-Seidel relaxation in ``lax.while_loop``: each round is a top-to-bottom and a
    bottom-to-top raster sweep (every row relaxed along itself both ways), and rounds repeat until
    one changes nothing (the fixed point of the relaxation is the exact shortest-path distance)
    or ``max_iters`` rounds have run. A round follows a path through any number of cells, so the
    round count grows with how often shortest paths turn back vertically, not with their length.

    Args:
      nav: (Hg, Wg) bool navigable cells.  sources: (Hg, Wg) bool; non-navigable sources ignored.
      res: cell side, m.  max_iters: round bound (static); None means Hg * Wg (always enough).
    Returns:
      (Hg, Wg) float32 distance to the nearest source, m; inf where unreachable or not navigable.
    """
    h, w = nav.shape
    e = _edges(nav)
    # bottom-to-top is top-to-bottom on the flipped grid, where S, SW, SE act as N, NW, NE
    e_up = e[jnp.asarray([1, 0, 2, 3, 6, 7, 4, 5])][:, ::-1]
    d0 = jnp.where(sources & nav, 0.0, jnp.inf).astype(jnp.float32)
    bound = h * w if max_iters is None else max_iters

    def body(state):
        d, _, it = state
        new = _down_sweep(d, e, res)
        new = _down_sweep(new[::-1], e_up, res)[::-1]
        return new, jnp.any(new < d), it + 1

    def cond(state):
        return state[1] & (state[2] < bound)

    d, _, _ = jax.lax.while_loop(cond, body, (d0, jnp.bool_(True), jnp.int32(0)))
    return jnp.where(nav, d, jnp.inf)


def distance_at(field, xy, origin, res):
    """Distance field value at a continuous position (the DistanceToGoal lookup).

    The position's own cell and its 8 neighbours each offer ``field[cell] + |xy - centre|``;
    the minimum is returned. At a cell centre this is the field value itself, and a position whose
    own cell is not navigable (the agent's centre may sit up to half a cell closer to a wall than
    any navigable centre) still gets a finite distance through a navigable neighbour. Where all 9
    are inf (the physics lets the agent stand where the grid has no free cell within one cell:
    in a gap between boxes narrower than a cell, say), the 5x5 block is asked the same way, as
    habitat snaps an off-mesh position to the navmesh.

    Args:
      field: (Hg, Wg) float32 distance field, m.  xy: (2,) world position, m.
      origin: (2,) grid corner, m.  res: cell side, m.
    Returns:
      () float32 distance, m; inf when no cell of the 5x5 block has a finite value.
    """
    ij = world_to_cell(xy, origin, res)
    padded = jnp.pad(field, 2, constant_values=jnp.inf)

    def block(r):  # min over the (2r + 1)^2 cells around ij
        cells = jax.lax.dynamic_slice(padded, (ij[0] + 2 - r, ij[1] + 2 - r), (2 * r + 1,) * 2)
        offs = jnp.arange(-r, r + 1)
        c = _centers(origin, ij[0] + offs, ij[1] + offs, res)
        return jnp.min(cells + jnp.linalg.norm(c - xy, axis=-1))

    d = block(1)
    d = jnp.where(jnp.isfinite(d), d, block(2))
    ok = (ij[0] >= 0) & (ij[0] < field.shape[0]) & (ij[1] >= 0) & (ij[1] < field.shape[1])
    return jnp.where(ok, d, jnp.inf)


def probe_points(aabb):
    """(5, 3) points of an object's box that visibility rays aim at: the centre, and four points at
    three-quarter height offset by a quarter extent diagonally (objects made of several parts
    may leave their centre in empty space)."""
    lo, hi = aabb[:3], aabb[3:]
    mid, ext = 0.5 * (lo + hi), hi - lo
    sx = jnp.asarray([0.0, -0.25, 0.25, -0.25, 0.25])
    sy = jnp.asarray([0.0, -0.25, -0.25, 0.25, 0.25])
    z = jnp.asarray([0.5, 0.75, 0.75, 0.75, 0.75])
    return jnp.stack([mid[0] + sx * ext[0], mid[1] + sy * ext[1], lo[2] + z * ext[2]], axis=-1)


def visibility(house: House, nav, cfg: NavGridConfig):
    """Fraction of probe rays that see each object, on navigable cells near it.

    From (cell centre, camera_height) a ray is cast towards each of the object's probe points
    (``probe_points``); it sees the object when its first hit is a box with instance id o + 1.
    Only navigable cells within ``view_radius`` of the object's xy footprint are tested, in a
    ``view_window``-cell square centred on the object.

    Args:
      house: one House.  nav: (Hg, Wg) bool from ``navigable``.  cfg: NavGridConfig.
    Returns:
      (O, Hg, Wg) float32 in [0, 1]; 0 off the candidate cells and for invalid objects.
    """
    house = jax.tree.map(jnp.asarray, house)  # NumPy houses index with traced ids below
    lo, hi = box_bounds(house)
    origin, res, w = house.bounds[:2], cfg.resolution, cfg.view_window
    hg, wg = cfg.shape
    nav_pad = jnp.pad(nav, w)

    def one(aabb, inst, valid):
        centre = world_to_cell(0.5 * (aabb[:2] + aabb[3:5]), origin, res)
        # keep the window inside the padded grid so slicing never clamps (and shifts) it
        i0 = jnp.clip(centre[0] - w // 2, -w, hg)
        j0 = jnp.clip(centre[1] - w // 2, -w, wg)
        c = _centers(origin, i0 + jnp.arange(w), j0 + jnp.arange(w), res)  # (w, w, 2)
        foot = jnp.stack([aabb[0], aabb[1], aabb[3], aabb[4]])
        cand = (jax.lax.dynamic_slice(nav_pad, (i0 + w, j0 + w), (w, w))
                & (rect_distance(c, foot) <= cfg.view_radius) & valid)
        eye = jnp.concatenate([c, jnp.full((w, w, 1), cfg.camera_height, jnp.float32)], -1)
        eye = jnp.broadcast_to(eye.reshape(-1, 1, 3), (w * w, 5, 3)).reshape(-1, 3)
        to = jnp.broadcast_to(probe_points(aabb), (w * w, 5, 3)).reshape(-1, 3) - eye
        dirs = to / jnp.maximum(jnp.linalg.norm(to, axis=-1, keepdims=True), 1e-6)
        _, box = cast_rays(lo, hi, house.box_valid, eye, dirs)
        seen = (box >= 0) & (house.box_inst[jnp.maximum(box, 0)] == inst)
        frac = jnp.where(cand, seen.reshape(w, w, 5).mean(-1), 0.0)
        full = jnp.zeros((hg + 2 * w, wg + 2 * w), jnp.float32)
        full = jax.lax.dynamic_update_slice(full, frac, (i0 + w, j0 + w))
        return full[w:w + hg, w:w + wg]

    inst = jnp.arange(1, house.obj_valid.shape[0] + 1, dtype=jnp.int32)
    # A few objects at a time: all O at once holds O x (w^2 rays x G boxes) slab tests (GBs).
    return jax.lax.map(lambda a: one(*a), (house.obj_aabb, inst, house.obj_valid),
                       batch_size=4)


def view_points(house: House, nav, cfg: NavGridConfig):
    """(O, Hg, Wg) bool: navigable cells within view_radius of object o from which it is seen."""
    return visibility(house, nav, cfg) > 0.0
