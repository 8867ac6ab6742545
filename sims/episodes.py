"""ObjectNav episodes, generated deterministically from (split, seed, house index).

House k of a split is ``generate_house(house_seed(split, seed, k))``. Per house, on device and
batched over houses with vmap: the navigable grid, the view points of every object and one
DistanceToGoal field per goal category. Then, on the host with a NumPy generator seeded from the
same triple, each episode draws
  * a goal category uniformly among the split's goal categories present in the house (a valid
    object of that category with at least one view point);
  * a start: a uniformly random navigable cell centre whose geodesic distance to the category's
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
import zlib

import jax
import jax.numpy as jnp
import numpy as np

from sims import navgrid
from sims.generator import generate_houses
from sims.house import CATEGORIES, House, HouseSpec, stack_houses
from sims.splits import load_split


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Static episode-generation settings.

    Attributes:
      episodes_per_house: E, episodes drawn per house.
      min_start_distance: m, smallest geodesic start-to-goal distance.
      max_tries: start cells drawn before an episode is declared infeasible.
      house_batch: houses per device call (the last call is padded): one compilation for any
        number of houses, and bounded device memory (the view-point rays of a house hold
        ~0.2 GB of hit distances).
      nav: grid settings.  house: house capacities. None (the default) takes each from the
        split's layout (``for_split``): a split's houses decide the grid and the capacities.
    """

    episodes_per_house: int = 4
    min_start_distance: float = 1.0
    max_tries: int = 64
    house_batch: int = 8
    nav: navgrid.NavGridConfig | None = None
    house: HouseSpec | None = None

    def for_split(self, split: str) -> EpisodeConfig:
        """This config with ``nav`` and ``house`` filled in from the split's layout where None."""
        lay = load_split(split).layout
        return dataclasses.replace(self, nav=self.nav or lay.nav, house=self.house or lay.spec)


@dataclasses.dataclass(frozen=True)
class Episodes:
    """Episodes of B houses, N = B * E rows (house-major). NumPy arrays.

    Attributes:
      house_index: (N,) int32 row of the episode's house in ``houses``.
      category: (N,) int32 task category id: index into the split's goal categories (and into
        ``goal_fields``), -1 without a category.
      object_category: (N,) int32 the same category as an index into ``CATEGORIES`` (what
        ``House.obj_category`` holds), -1 without a category. Equal to ``category`` for
        hm3d-like, whose goals are the first CATEGORIES.
      start_pose: (N, 3) float32 (x, y, yaw), m and rad; zeros when infeasible.
      d0: (N,) float32 geodesic start-to-goal distance (DistanceToGoal at reset), m; inf when
        infeasible.
      euclidean: (N,) float32 start (z = 0) to the closest instance's box centre, m.
      closest_object: (N,) int32 object index of the closest goal instance, -1 when infeasible.
      feasible: (N,) bool.
      episode_id, scene_id, goal_text: N strings each ("12", "val/house_00003", "chair").
      split: the split's name.
      houses: House with a leading axis B.  house_ids: (B,) int64 the house indices k.
      nav: (B, Hg, Wg) bool navigable cells.  view_points: (B, O, Hg, Wg) bool.
      goal_fields: (B, C, Hg, Wg) float32 DistanceToGoal field per goal category (C of the
        split), m.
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
    split: str
    houses: House
    house_ids: np.ndarray
    nav: np.ndarray
    view_points: np.ndarray
    goal_fields: np.ndarray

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


def category_view_mask(vp, obj_category, obj_valid, category):
    """(Hg, Wg) bool: view points of any valid instance of ``category``. vp: (O, Hg, Wg)."""
    of_cat = (obj_category == category) & obj_valid
    return jnp.any(vp & of_cat[:, None, None], axis=0)


def goal_field(nav, vp_mask_of_category, res):
    """DistanceToGoal field: geodesic distance (m) to the nearest view point of any instance of
    the category; (Hg, Wg) float32, inf where unreachable. See ``navgrid.geodesic``."""
    return navgrid.geodesic(nav, vp_mask_of_category, res)


@functools.partial(jax.jit, static_argnums=(1, 2))
def _house_fields(houses: House, cfg: navgrid.NavGridConfig, goal_ids: tuple[int, ...]):
    """nav (B, Hg, Wg), view points (B, O, Hg, Wg), goal fields (B, C, Hg, Wg) for the
    CATEGORIES indices ``goal_ids`` (C,)."""
    def one(house):
        nav = navgrid.navigable(house, cfg)
        vp = navgrid.view_points(house, nav, cfg)
        masks = jax.vmap(category_view_mask, in_axes=(None, None, None, 0))(
            vp, house.obj_category, house.obj_valid, jnp.asarray(goal_ids))
        fields = jax.vmap(goal_field, in_axes=(None, 0, None))(nav, masks, cfg.resolution)
        return nav, vp, fields

    return jax.vmap(one)(jax.tree.map(jnp.asarray, houses))


@functools.partial(jax.jit, static_argnums=3)
def _instance_distances(nav, vp, start_cell, res):
    """(N, O) geodesic distance from each start cell to each object's nearest view point.

    nav: (N, Hg, Wg); vp: (N, O, Hg, Wg); start_cell: (N, 2) int32 [i, j].
    """
    def one(nav, vp, ij):
        src = jnp.zeros(nav.shape, bool).at[ij[0], ij[1]].set(True)
        d = navgrid.geodesic(nav, src, res)
        return jnp.min(jnp.where(vp, d, jnp.inf), axis=(1, 2))

    return jax.vmap(one)(nav, vp, start_cell)


def _chunked(fn, args, size):
    """fn over the leading axis of the pytree ``args`` in calls of exactly ``size`` rows (the last
    call padded by repeating its last row); NumPy outputs concatenated and trimmed to the input."""
    n = jax.tree.leaves(args)[0].shape[0]
    outs = []
    for s in range(0, n, size):
        idx = np.minimum(np.arange(s, s + size), n - 1)
        outs.append(jax.tree.map(np.asarray, fn(*jax.tree.map(lambda a: a[idx], args))))
    return jax.tree.map(lambda *o: np.concatenate(o)[:n], *outs)


def _present(house: House, vp, goal_ids) -> list[int]:
    """Task ids of the goal categories with a valid instance that has at least one view point."""
    has_vp = vp.any(axis=(1, 2)) & house.obj_valid
    return [k for k, c in enumerate(goal_ids) if (has_vp & (house.obj_category == c)).any()]


def _draw(rng, present, nav, fields, cfg: EpisodeConfig):
    """One episode's (category, flat start cell, yaw, feasible) for one house."""
    if not present:
        return -1, -1, 0.0, False
    c = int(rng.choice(present))
    cells = np.flatnonzero(nav)
    for _ in range(cfg.max_tries):
        cell = int(rng.choice(cells))
        d = fields[c].ravel()[cell]
        if np.isfinite(d) and d >= cfg.min_start_distance:
            return c, cell, float(rng.uniform(-np.pi, np.pi)), True
    return c, -1, 0.0, False


def _closest_goals(batch: House, nav, vp, row, cat, ij, xy, ok, cfg: EpisodeConfig):
    """Per episode: the goal instance whose own view points are geodesically nearest to the
    start cell ij (N, 2), and the Euclidean distance from the start xy (N, 2) (on the floor,
    z = 0) to its box centre.

    Returns:
      closest: (N,) int32 object index, -1 when infeasible.  euclid: (N,) float32 m, inf then.
    """
    inst_d = _chunked(lambda *a: _instance_distances(*a, cfg.nav.resolution),
                      (nav[row], vp[row], ij), cfg.house_batch * cfg.episodes_per_house)
    goal = (batch.obj_category[row] == cat[:, None]) & batch.obj_valid[row] & ok[:, None]
    closest = np.where(ok, np.argmin(np.where(goal, inst_d, np.inf), axis=1), -1)
    aabb = batch.obj_aabb[row, np.maximum(closest, 0)]
    centre = 0.5 * (aabb[:, :3] + aabb[:, 3:])
    start = np.concatenate([xy, np.zeros((len(row), 1))], -1)
    euclid = np.where(ok, np.linalg.norm(centre - start, axis=-1), np.inf)
    return closest.astype(np.int32), euclid.astype(np.float32)


def make_episodes(split: str, seed: int, house_indices, cfg: EpisodeConfig = EpisodeConfig(),
                  houses: list[House] | None = None) -> Episodes:
    """Episodes of the given houses of a split; the same arguments give identical episodes.

    Args:
      split: split name (``sims/splits``: its goal categories and room priors; part of every
        seed and scene id).  seed: int.
      house_indices: sequence of house indices k.
      cfg: EpisodeConfig.
      houses: the houses themselves (one per index); None generates house k from
        ``house_seed(split, seed, k)``. Tests pass hand-made houses here.
    Returns:
      Episodes with N = len(house_indices) * cfg.episodes_per_house rows.
    """
    goal_ids = load_split(split).goal_ids
    cfg = cfg.for_split(split)
    ks = [int(k) for k in house_indices]
    if houses is None:
        houses = generate_houses([house_seed(split, seed, k) for k in ks], cfg.house, split)
    batch = stack_houses(houses)
    nav, vp, fields = _chunked(lambda h: _house_fields(h, cfg.nav, goal_ids), (batch,),
                               cfg.house_batch)
    res, wg, e = cfg.nav.resolution, cfg.nav.shape[1], cfg.episodes_per_house

    rows = []  # (house row, category, flat cell, yaw, feasible)
    for b, k in enumerate(ks):
        # stream 1 of the house's seed triple: episodes never share draws with the house itself
        rng = np.random.default_rng(np.random.SeedSequence(
            [zlib.crc32(split.encode()), seed, k, 1]))
        present = _present(houses[b], vp[b], goal_ids)
        rows += [(b, *_draw(rng, present, nav[b], fields[b], cfg)) for _ in range(e)]
    row, cat, cell, yaw, ok = (np.array(x) for x in zip(*rows))
    ij = np.stack([np.maximum(cell, 0) // wg, np.maximum(cell, 0) % wg], -1).astype(np.int32)
    xy = batch.bounds[row, :2] + (ij[:, ::-1] + 0.5) * res  # cell [i, j] -> (x, y)
    start = np.where(ok[:, None], np.concatenate([xy, yaw[:, None]], -1), 0.0)
    d0 = np.where(ok, fields[row, np.maximum(cat, 0), ij[:, 0], ij[:, 1]], np.inf)

    obj_cat = np.where(cat >= 0, np.asarray(goal_ids)[np.maximum(cat, 0)], -1)
    closest, euclid = _closest_goals(batch, nav, vp, row, obj_cat, ij, xy, ok, cfg)
    n = len(row)
    return Episodes(
        house_index=row.astype(np.int32), category=cat.astype(np.int32),
        object_category=obj_cat.astype(np.int32),
        start_pose=start.astype(np.float32), d0=d0.astype(np.float32),
        euclidean=euclid, closest_object=closest, feasible=ok.astype(bool),
        episode_id=[str(ks[row[i]] * e + i % e) for i in range(n)],
        scene_id=[scene_id(split, ks[row[i]]) for i in range(n)],
        goal_text=[CATEGORIES[c] if c >= 0 else "" for c in obj_cat], split=split,
        houses=batch, house_ids=np.asarray(ks, np.int64), nav=nav, view_points=vp,
        goal_fields=fields)
