"""The PointNav task in the procedural houses: episodes, observations, habitat's reward.

What a point-goal policy is trained and scored on (habitat-lab's ``Nav-v0`` PointNav task):
reach a goal point and call STOP within ``success_distance`` (0.2 m) of it, in at most
``max_steps`` (500) actions. The agent sees depth and ``pointgoal_with_gps_compass`` (rho, theta):
the goal in polar coordinates of its own frame, theta positive to the left (the task gives pose
and goal point; the policy side makes the polar form).

Reward per step (habitat-lab's defaults: ``DistanceToGoalReward`` plus the task's slack and
success terms): ``slack_reward + (d_prev - d) + success_reward * success``, with d the geodesic
DistanceToGoal to the goal point.

Episodes come from a pool made once on the host (``make_pointnav_episodes``): per house, goal
points on navigable cells with their geodesic distance fields, and starts at a geodesic distance
in [min_distance, max_distance] with a geodesic / Euclidean ratio of at least ``min_ratio``
(habitat's PointNav dataset generator rejects near-straight episodes the same way, so that an
episode needs more than "drive at the goal"). On the device, ``reset`` draws one of the
house's E episodes; state in, state out, for ONE environment (vmap outside).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sims import metrics as nav_metrics
from sims import navgrid
from sims.generator import generate_houses
from sims.house import House, stack_houses
from sims.episodes import house_seed
from sims.render import Camera, render
from sims.splits import load_split
from sims.world import MOVE_FORWARD, step_pose

STOP = 0


@dataclasses.dataclass(frozen=True)
class PointNavTaskConfig:
    """Static task settings (habitat-lab PointNav defaults where habitat has one).

    Attributes:
      camera: the depth sensor; 224 x 224 is the PointNav policy's input size (FACTS 3).
      success_distance: m, STOP within this geodesic distance of the goal succeeds.
      max_steps: actions per episode at most.
      success_reward, slack_reward: habitat's terms of the reward.
      min_distance, max_distance: m, geodesic start-to-goal distance of an episode.
      min_ratio: smallest geodesic / Euclidean start-to-goal ratio.
      episodes_per_house: E, the pool each house draws its episodes from.
      max_tries: start cells tried per episode before the episode is dropped.
    """

    camera: Camera = Camera(width=224, height=224, hfov_deg=79.0)
    success_distance: float = 0.2
    max_steps: int = 500
    success_reward: float = 2.5
    slack_reward: float = -0.01
    min_distance: float = 1.0
    max_distance: float = 30.0
    min_ratio: float = 1.1
    episodes_per_house: int = 4
    max_tries: int = 200


@dataclasses.dataclass(frozen=True)
class PointNavEpisodes:
    """A pool of E episodes for each of B houses (NumPy; row-major (B, E)).

    Attributes:
      houses: House batch (B, ...).  nav: (B, Hg, Wg) bool navigable cells.
      start_pose: (B, E, 3) [x, y, yaw] (m, m, rad).  goal: (B, E, 2) goal point xy, m.
      field: (B, E, Hg, Wg) float32 geodesic distance to the goal, m (inf: unreachable).
      d0: (B, E) float32 geodesic start-to-goal distance, m.
      res: cell side of the grids, m.
    """

    houses: House
    nav: np.ndarray
    start_pose: np.ndarray
    goal: np.ndarray
    field: np.ndarray
    d0: np.ndarray
    res: float


@functools.partial(jax.jit, static_argnums=2)
def _goal_fields(nav, goal_ij, res):
    """(N, Hg, Wg) geodesic distance to one goal cell per row; nav (N, Hg, Wg), goal_ij (N, 2)."""
    def one(nav, ij):
        src = jnp.zeros(nav.shape, bool).at[ij[0], ij[1]].set(True)
        return navgrid.geodesic(nav, src, res)

    return jax.vmap(one)(nav, goal_ij)


def _draw_cells(rng, nav, field_of, res, cfg: PointNavTaskConfig):
    """E (start cell, goal cell) pairs of one house meeting the distance rules, or ValueError."""
    cells = np.argwhere(nav)
    e = cfg.episodes_per_house
    goals = cells[rng.choice(len(cells), size=4 * e, replace=len(cells) < 4 * e)]
    fields = field_of(goals)
    pairs = []
    for g, field in zip(goals, fields):
        for _ in range(cfg.max_tries):
            s = cells[rng.integers(len(cells))]
            geo = field[s[0], s[1]]
            euclid = res * np.hypot(*(s - g))
            if cfg.min_distance <= geo <= cfg.max_distance and geo >= cfg.min_ratio * euclid:
                pairs.append((s, g, field))
                break
        if len(pairs) == e:
            return pairs
    raise ValueError(f"found {len(pairs)} of {e} PointNav episodes in a house; its free space "
                     f"is too small for min_distance={cfg.min_distance} m")


def make_pointnav_episodes(split: str, seed: int, house_indices,
                           cfg: PointNavTaskConfig = PointNavTaskConfig()) -> PointNavEpisodes:
    """The episode pool of the given houses of a split; the same arguments give the same pool.

    House k is the split's house ``house_seed(split, seed, k)``, so PointNav training draws
    houses from a split without touching its ObjectNav episodes; held-out houses are other k.
    """
    ks = [int(k) for k in house_indices]
    lay = load_split(split).layout
    houses = generate_houses([house_seed(split, seed, k) for k in ks], lay.spec, split)
    batch = stack_houses(houses)
    res = lay.nav.resolution
    nav = np.asarray(jax.jit(jax.vmap(lambda h: navgrid.navigable(h, lay.nav)))(
        jax.tree.map(jnp.asarray, batch)))
    starts, goals, fields = [], [], []
    for b, k in enumerate(ks):
        # stream 2 of the house's seed: PointNav draws share nothing with ObjectNav's (stream 1)
        rng = np.random.default_rng(np.random.SeedSequence([house_seed(split, seed, k), 2]))
        field_of = lambda g, b=b: np.asarray(  # noqa: E731
            _goal_fields(np.repeat(nav[b][None], len(g), 0), g.astype(np.int32), res))
        pairs = _draw_cells(rng, nav[b], field_of, res, cfg)
        ij = np.array([[s, g] for s, g, _ in pairs])  # (E, 2, 2) [start, goal] cells
        xy = batch.bounds[b, :2] + (ij[..., ::-1] + 0.5) * res  # cell [i, j] -> (x, y)
        yaw = rng.uniform(-np.pi, np.pi, len(pairs))
        starts.append(np.concatenate([xy[:, 0], yaw[:, None]], -1))
        goals.append(xy[:, 1])
        fields.append(np.stack([f for _, _, f in pairs]))
    field = np.stack(fields).astype(np.float32)
    start = np.stack(starts).astype(np.float32)
    at = jax.vmap(jax.vmap(navgrid.distance_at, (0, 0, None, None)), (0, 0, 0, None))
    d0 = np.asarray(at(field, start[..., :2], batch.bounds[:, :2], res), np.float32)
    return PointNavEpisodes(houses=batch, nav=nav, start_pose=start,
                            goal=np.stack(goals).astype(np.float32), field=field, d0=d0, res=res)


@struct.dataclass
class TaskState:
    """One environment's state.

    Attributes:
      pose: (3,) [x, y, yaw].  episode: () int32 index into the house's pool.
      t: () int32 actions taken this episode.  metrics: habitat metric accumulators.
      key: PRNG key of the episode draws.
    """

    pose: jax.Array
    episode: jax.Array
    t: jax.Array
    metrics: nav_metrics.NavMetrics
    key: jax.Array


@struct.dataclass
class HousePool:
    """One house's slice of a ``PointNavEpisodes`` as device arrays (vmap over houses).

    house: House.  start_pose (E, 3), goal (E, 2), field (E, Hg, Wg).
    """

    house: House
    start_pose: jax.Array
    goal: jax.Array
    field: jax.Array

    @classmethod
    def from_episodes(cls, eps: PointNavEpisodes) -> HousePool:
        """The batched pool (leading axis B) of all houses."""
        return cls(house=jax.tree.map(jnp.asarray, eps.houses),
                   start_pose=jnp.asarray(eps.start_pose), goal=jnp.asarray(eps.goal),
                   field=jnp.asarray(eps.field))


def dtg(pool: HousePool, episode, xy, res: float):
    """() geodesic DistanceToGoal of position xy (2,) in pool episode ``episode``, m."""
    return navgrid.distance_at(pool.field[episode], xy, pool.house.bounds[:2], res)


def start(pool: HousePool, episode, key, res: float) -> TaskState:
    """Pool episode ``episode`` (() int) at its start."""
    pose = pool.start_pose[episode]
    return TaskState(pose=pose, episode=jnp.asarray(episode, jnp.int32), t=jnp.int32(0),
                     metrics=nav_metrics.init(pose[:2], dtg(pool, episode, pose[:2], res)),
                     key=key)


def reset(pool: HousePool, key, res: float) -> TaskState:
    """A fresh episode drawn uniformly from the house's pool."""
    key, sub = jax.random.split(key)
    return start(pool, jax.random.randint(sub, (), 0, pool.start_pose.shape[0]), key, res)


def observe(pool: HousePool, s: TaskState, cfg: PointNavTaskConfig) -> dict:
    """{"depth": (H, W) float32 m (0: nothing within range), "pose": (3,), "goal": (2,) xy m}.

    Pose and goal together are habitat's GPS + compass + point goal; the policy side turns them
    into its own goal encoding (``policies.pointnav.pointgoal``)."""
    frame = render(pool.house, s.pose, cfg.camera)
    return {"depth": frame.depth, "pose": s.pose, "goal": pool.goal[s.episode]}


def step(model, pool: HousePool, s: TaskState, action, cfg: PointNavTaskConfig, res: float):
    """One action: (next state, reward (), done (), info {success, spl, blocked}).

    A finished episode (STOP or the step limit) is replaced by a fresh one in the returned state
    (auto-reset), so a batch never idles; ``info`` scores the episode that just ended.
    """
    pose, blocked = step_pose(model, s.pose, action)
    stop = action == STOP
    d_prev = s.metrics.dtg
    metrics = nav_metrics.update(s.metrics, pose[:2], dtg(pool, s.episode, pose[:2], res), stop)
    scored = nav_metrics.finalize(metrics, cfg.success_distance)
    success = stop & (scored["success"] > 0)
    # The physics may let the agent reach a pose with no free grid cell near enough for
    # ``navgrid.distance_at`` (the grid also asks for centres inside a room), where
    # DistanceToGoal is inf: moving there or back is clipped to -1 / +1, and a step from inf
    # to inf (nan) makes no progress.
    diff = d_prev - metrics.dtg
    progress = jnp.clip(jnp.where(jnp.isnan(diff), 0.0, diff), -1.0, 1.0)
    reward = cfg.slack_reward + progress + cfg.success_reward * success
    t = s.t + 1
    done = stop | (t >= cfg.max_steps)
    info = {"success": success, "spl": jnp.where(done, scored["spl"], 0.0), "blocked": blocked,
            "forward": action == MOVE_FORWARD}
    nxt = TaskState(pose=pose, episode=s.episode, t=t, metrics=metrics, key=s.key)
    fresh = reset(pool, s.key, res)
    nxt = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, nxt)
    return nxt, reward.astype(jnp.float32), done, info
