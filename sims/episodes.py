"""ObjectNav episodes, generated deterministically from (split, seed, house index).

House k of a split is ``generate_house(house_seed(split, seed, k))``. Per house, on device and
batched over houses with vmap: the navigable grid and the view points of every object. Then,
with a NumPy generator seeded from the same triple, each episode draws
  * a goal: a category uniformly among the split's goal categories present in the house (a
    valid object of that category with at least one view point), with probability
    ``context`` given a relation ("plant in the bathroom", ``sims.goals``), which fixes the
    goal instances;
  * (on device, batched) the DistanceToGoal field to those instances' view points;
  * a start: a uniformly random navigable cell centre whose geodesic distance to the goal's
    view points is finite and >= ``min_start_distance``, resampled up to ``max_tries`` times,
    and a uniform yaw in [-pi, pi).
An episode with no category or no acceptable start is infeasible: it stays in the record with
``feasible=False`` (and d0 = inf) so that it is counted, and evaluation excludes it.

Habitat's dataset fields per episode: ``d0`` (its ``info.geodesic_distance``), the closest goal
instance (the one whose own view points are geodesically nearest to the start) and the Euclidean
distance from the start (on the floor, z = 0) to that instance's box centre.
"""
from __future__ import annotations

import dataclasses
import functools
import time
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from sims import goals, navgrid, vocabulary
from sims.generator import generate_houses
from sims.house import CATEGORIES, House, HouseSpec, stack_houses
from sims.splits import load_split


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Static episode-generation settings.

    Attributes:
      episodes_per_house: E, episodes drawn per house.
      min_start_distance: m, smallest geodesic start-to-goal distance.
      context: probability that an episode's goal carries a relation ("plant in the bathroom",
        ``sims.goals``); 0 gives the benchmarks' category-only goals.
      max_tries: start cells drawn before an episode is declared infeasible.
      house_batch: houses per device call (the last call is padded): one compilation for any
        number of houses from house_batch on (fewer go in one call of their size), and bounded
        device memory (the view-point rays of a house hold ~0.2 GB of hit distances). None:
        8 on a CPU, 64 on an accelerator (the episodes do not depend on it).
      field_batch: episodes per geodesic-field call (the last call padded likewise). None:
        E * house_batch on a CPU, 1,024 on an accelerator, where a call's relaxation sweeps are
        a long chain of small kernels whose launches a larger batch shares: 2,000 hm3d-like
        episodes' fields take 2.3 s in calls of 1,024 against 3.4 s in calls of 256 (H200).
      nav: grid settings.  house: house capacities. None (the default) takes each from the
        split's layout (``for_split``): a split's houses decide the grid and the capacities.
    """

    episodes_per_house: int = 4
    min_start_distance: float = 1.0
    context: float = 0.0
    max_tries: int = 64
    house_batch: int | None = None
    field_batch: int | None = None
    nav: navgrid.NavGridConfig | None = None
    house: HouseSpec | None = None

    def for_split(self, split: str) -> EpisodeConfig:
        """This config with ``nav`` and ``house`` filled in from the split's layout where None,
        and ``house_batch`` and ``field_batch`` from the backend."""
        lay = load_split(split).layout
        cpu = jax.default_backend() == "cpu"
        batch = self.house_batch or (8 if cpu else 64)
        fields = self.field_batch or (self.episodes_per_house * batch if cpu else 1024)
        return dataclasses.replace(self, nav=self.nav or lay.nav, house=self.house or lay.spec,
                                   house_batch=batch, field_batch=fields)


@dataclasses.dataclass(frozen=True)
class Episodes:
    """Episodes of B houses, N = B * E rows (house-major). NumPy arrays.

    Attributes:
      house_index: (N,) int32 row of the episode's house in ``houses``.
      category: (N,) int32 task category id: index into the split's goal categories, -1
        without a category.
      object_category: (N,) int32 the same category as an index into ``CATEGORIES`` (what
        ``House.obj_category`` holds), -1 without a category. Equal to ``category`` for
        hm3d-like, whose goals are the first CATEGORIES.
      goal: N ``sims.goals.Goal`` (category + relation), None without a category.
      goal_mask: (N, O) bool the instances that satisfy the goal and have a view point (all
        False when infeasible): the ones success, d0 and the goal field count.
      start_pose: (N, 3) float32 (x, y, yaw), m and rad; zeros when infeasible.
      d0: (N,) float32 geodesic start-to-goal distance (DistanceToGoal at reset), m; inf when
        infeasible.
      euclidean: (N,) float32 start (z = 0) to the closest instance's box centre, m.
      closest_object: (N,) int32 object index of the closest goal instance, -1 when infeasible.
      feasible: (N,) bool.
      episode_id, scene_id, goal_text: N strings each ("12", "val/house_00003", "chair" or
        "plant in the bathroom").
      split: the split's name.
      houses: House with a leading axis B.  house_ids: (B,) int64 the house indices k.
      nav: (B, Hg, Wg) bool navigable cells.  view_points: (B, O, Hg, Wg) bool.
      goal_field: (N, Hg, Wg) float32 DistanceToGoal field of each episode's goal instances, m.
    """

    house_index: np.ndarray
    category: np.ndarray
    object_category: np.ndarray
    start_pose: np.ndarray
    d0: np.ndarray
    euclidean: np.ndarray
    closest_object: np.ndarray
    feasible: np.ndarray
    episode_id: list
    scene_id: list
    goal_text: list
    goal: list
    goal_mask: np.ndarray
    split: str
    houses: House
    house_ids: np.ndarray
    nav: np.ndarray
    view_points: np.ndarray
    goal_field: np.ndarray

    @property
    def num_infeasible(self) -> int:
        """Episodes excluded from evaluation (no goal category or no valid start)."""
        return int((~self.feasible).sum())


def house_seed(split: str, seed: int, index: int) -> int:
    """Stable 32-bit house seed from (split, seed, index): crc32 of the split name, never Python's
    per-process salted ``hash``."""
    ss = np.random.SeedSequence([zlib.crc32(split.encode()), seed, index])
    return int(ss.generate_state(1)[0])


def scene_name(index: int) -> str:
    """Scene name of house ``index``, e.g. "house_00003" (the basename of its scene id)."""
    return f"house_{index:05d}"


def scene_id(split: str, index: int) -> str:
    """Scene id of house ``index`` of a split, e.g. "val/house_00003"."""
    return f"{split}/{scene_name(index)}"


def goal_field(nav, goal_view_points, res):
    """DistanceToGoal field: geodesic distance (m) to the nearest view point of any goal
    instance (``goal_view_points`` (Hg, Wg) bool); (Hg, Wg) float32, inf where unreachable.
    See ``navgrid.geodesic``."""
    return navgrid.geodesic(nav, goal_view_points, res)


@functools.partial(jax.jit, static_argnums=1)
def _house_grids(houses: House, cfg: navgrid.NavGridConfig):
    """nav (B, Hg, Wg) and view points (B, O, Hg, Wg) of a batch of houses."""
    def one(house):
        nav = navgrid.navigable(house, cfg)
        return nav, navgrid.view_points(house, nav, cfg)

    return jax.vmap(one)(jax.tree.map(jnp.asarray, houses))


@functools.partial(jax.jit, static_argnums=2)
def _geodesic_fields(nav, sources, res):
    """(N, Hg, Wg) float32 geodesic distance to each grid's sources (``navgrid.geodesic``).

    nav, sources: (N, Hg, Wg) bool. The goal fields and the start-to-instance distances both go
    through this one program: its relaxation loop is most of episode generation's compile."""
    return jax.vmap(lambda n, src: navgrid.geodesic(n, src, res))(nav, sources)


@jax.jit
def _goal_sources(vp, goal_mask):
    """(N, Hg, Wg) the view points of each episode's goal instances; vp (N, O, Hg, Wg),
    goal_mask (N, O) bool."""
    return jnp.any(vp & goal_mask[:, :, None, None], axis=1)


def _episode_fields(nav, vp, goal_mask, res):
    """(N, Hg, Wg) DistanceToGoal field of each episode: to the view points of its goal instances
    (``goal_field``). nav: (N, Hg, Wg); vp: (N, O, Hg, Wg); goal_mask: (N, O) bool."""
    return _geodesic_fields(nav, _goal_sources(vp, goal_mask), res)


@jax.jit
def _start_sources(nav, start_cell):
    """(N, Hg, Wg) bool each grid's start cell alone; start_cell (N, 2) int32 [i, j]."""
    rows = jnp.arange(nav.shape[1])[None, :, None] == start_cell[:, 0, None, None]
    cols = jnp.arange(nav.shape[2])[None, None, :] == start_cell[:, 1, None, None]
    return rows & cols


@jax.jit
def _nearest_view_point(vp, d):
    """(N, O) the least of the distances d (N, Hg, Wg) over each object's view points vp
    (N, O, Hg, Wg); inf for an object without one."""
    return jnp.min(jnp.where(vp, d[:, None], jnp.inf), axis=(2, 3))


def _instance_distances(nav, vp, start_cell, res):
    """(N, O) geodesic distance from each start cell to each object's nearest view point.

    nav: (N, Hg, Wg); vp: (N, O, Hg, Wg); start_cell: (N, 2) int32 [i, j].
    """
    return _nearest_view_point(vp, _geodesic_fields(nav, _start_sources(nav, start_cell), res))


def _chunked(fn, args, size):
    """fn over the leading axis of the pytree ``args`` in calls of exactly ``size`` rows (the last
    call padded by repeating its last row); NumPy outputs concatenated and trimmed to the input.
    Fewer than ``size`` rows go in one call of their own size: a compilation is cheaper than
    computing padding rows (the geodesic fields are most of episode generation's time)."""
    n = jax.tree.leaves(args)[0].shape[0]
    size = min(size, n)
    outs = []
    for s in range(0, n, size):
        idx = np.minimum(np.arange(s, s + size), n - 1)
        outs.append(jax.tree.map(np.asarray, fn(*jax.tree.map(lambda a: a[idx], args))))
    return jax.tree.map(lambda *o: np.concatenate(o)[:n], *outs)


def _stopwatch(timings: dict | None):
    """A ``lap(name)`` that adds the seconds since the previous lap to ``timings[name]``
    (nothing when ``timings`` is None)."""
    last = [time.perf_counter()]

    def lap(name):
        now = time.perf_counter()
        if timings is not None:
            timings[name] = timings.get(name, 0.0) + now - last[0]
        last[0] = now

    return lap


def _draw_goal(rng, house: House, reachable, goal_ids, context: float, synonym: bool):
    """One episode's (task id, Goal, goal mask (O,)) for one house, or (-1, None, None).

    The category is uniform among the split's goal categories with a reachable instance (one
    with a view point). With probability ``context`` the goal gets a relation: uniform among
    those that pick a strict subset of the category's reachable instances (any that picks one
    when none does). With ``synonym`` the goal names its category by one of its synonyms
    (uniform)."""
    present = [t for t, c in enumerate(goal_ids)
               if (reachable & (house.obj_category == c)).any()]
    if not present:
        return -1, None, None
    task = int(rng.choice(present))
    goal = goals.Goal(goal_ids[task])
    if rng.random() < context:
        n_all = (goals.satisfies(house, goal) & reachable).sum()
        options = goals.context_goals(house, goal.category, reachable)
        strict = [g for g in options if (goals.satisfies(house, g) & reachable).sum() < n_all]
        options = strict or options
        if options:
            goal = options[int(rng.integers(len(options)))]
    if synonym:
        words = vocabulary.synonyms(CATEGORIES[goal.category])
        goal = dataclasses.replace(goal, name=words[int(rng.integers(len(words)))])
    return task, goal, goals.satisfies(house, goal) & reachable


def _draw_start(rng, nav, field, cfg: EpisodeConfig):
    """(flat start cell, yaw, feasible) of one episode from its goal field."""
    cells = np.flatnonzero(nav)
    flat = field.ravel()
    for _ in range(cfg.max_tries):
        cell = int(rng.choice(cells))
        if np.isfinite(flat[cell]) and flat[cell] >= cfg.min_start_distance:
            return cell, float(rng.uniform(-np.pi, np.pi)), True
    return -1, 0.0, False


def _closest_goals(batch: House, nav, vp, row, goal_mask, ij, xy, ok, cfg: EpisodeConfig):
    """Per episode: the goal instance whose own view points are geodesically nearest to the
    start cell ij (N, 2), and the Euclidean distance from the start xy (N, 2) (on the floor,
    z = 0) to its box centre.

    Returns:
      closest: (N,) int32 object index, -1 when infeasible.  euclid: (N,) float32 m, inf then.
    """
    inst_d = _chunked(lambda *a: _instance_distances(*a, cfg.nav.resolution),
                      (nav[row], vp[row], ij), cfg.field_batch)
    goal = goal_mask & ok[:, None]
    closest = np.where(ok, np.argmin(np.where(goal, inst_d, np.inf), axis=1), -1)
    aabb = batch.obj_aabb[row, np.maximum(closest, 0)]
    centre = 0.5 * (aabb[:, :3] + aabb[:, 3:])
    start = np.concatenate([xy, np.zeros((len(row), 1))], -1)
    euclid = np.where(ok, np.linalg.norm(centre - start, axis=-1), np.inf)
    return closest.astype(np.int32), euclid.astype(np.float32)


def make_episodes(split: str, seed: int, house_indices, cfg: EpisodeConfig = EpisodeConfig(),
                  houses: list[House] | None = None, timings: dict | None = None) -> Episodes:
    """Episodes of the given houses of a split; the same arguments give identical episodes.

    Args:
      split: split name (``sims/splits``: its goal categories and room priors; part of every
        seed and scene id).  seed: int.
      house_indices: sequence of house indices k.
      cfg: EpisodeConfig.
      houses: the houses themselves (one per index); None generates house k from
        ``house_seed(split, seed, k)``. Tests pass hand-made houses here.
      timings: a dict that receives each stage's wall time, s (houses, grids, goals, fields,
        starts, closest), for ``experiments.bench.bench_episodes``.
    Returns:
      Episodes with N = len(house_indices) * cfg.episodes_per_house rows.
    """
    definition = load_split(split)
    goal_ids = definition.goal_ids
    cfg = cfg.for_split(split)
    ks = [int(k) for k in house_indices]
    lap = _stopwatch(timings)
    if houses is None:
        houses = generate_houses([house_seed(split, seed, k) for k in ks], cfg.house, split)
    batch = stack_houses(houses)
    lap("houses")
    nav, vp = _chunked(lambda h: _house_grids(h, cfg.nav), (batch,), cfg.house_batch)
    lap("grids")
    res, wg, e = cfg.nav.resolution, cfg.nav.shape[1], cfg.episodes_per_house

    # Stream 1 of each house's seed triple: episodes never share draws with the house itself.
    rngs = [np.random.default_rng(np.random.SeedSequence([zlib.crc32(split.encode()), seed, k, 1]))
            for k in ks]
    row = np.repeat(np.arange(len(ks)), e)
    drawn = [_draw_goal(rngs[b], houses[b], vp[b].any(axis=(1, 2)) & houses[b].obj_valid,
                        goal_ids, cfg.context, definition.synonym_goals) for b in row]
    task = np.array([t for t, _, _ in drawn], np.int32)
    no_goal = np.zeros(batch.obj_valid.shape[1], bool)
    mask = np.stack([m if m is not None else no_goal for _, _, m in drawn])
    lap("goals")
    fields = _chunked(lambda *a: _episode_fields(*a, res), (nav[row], vp[row], mask),
                      cfg.field_batch)
    lap("fields")
    starts = [_draw_start(rngs[b], nav[b], fields[n], cfg) if task[n] >= 0 else (-1, 0.0, False)
              for n, b in enumerate(row)]
    cell, yaw, ok = (np.array(x) for x in zip(*starts))
    ij = np.stack([np.maximum(cell, 0) // wg, np.maximum(cell, 0) % wg], -1).astype(np.int32)
    xy = batch.bounds[row, :2] + (ij[:, ::-1] + 0.5) * res  # cell [i, j] -> (x, y)
    start = np.where(ok[:, None], np.concatenate([xy, yaw[:, None]], -1), 0.0)
    n = len(row)
    d0 = np.where(ok, fields[np.arange(n), ij[:, 0], ij[:, 1]], np.inf)

    lap("starts")
    obj_cat = np.where(task >= 0, np.asarray(goal_ids)[np.maximum(task, 0)], -1)
    closest, euclid = _closest_goals(batch, nav, vp, row, mask, ij, xy, ok, cfg)
    lap("closest")
    return Episodes(
        house_index=row.astype(np.int32), category=task, object_category=obj_cat.astype(np.int32),
        start_pose=start.astype(np.float32), d0=d0.astype(np.float32),
        euclidean=euclid, closest_object=closest, feasible=ok.astype(bool),
        episode_id=[str(ks[row[i]] * e + i % e) for i in range(n)],
        scene_id=[scene_id(split, ks[row[i]]) for i in range(n)],
        goal_text=[g.text if g is not None else "" for _, g, _ in drawn],
        goal=[g for _, g, _ in drawn], goal_mask=mask & ok[:, None], split=split,
        houses=batch, house_ids=np.asarray(ks, np.int64), nav=nav, view_points=vp,
        goal_field=fields)
