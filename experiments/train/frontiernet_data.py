"""FrontierNet training data: keyframes of exploration walks, labelled from the exact geometry.

Generated on the fly on the device, never stored: one jitted call advances B walkers (one
keyframe each) and returns a fixed-shape batch, so training needs no dataset files and never
sees the same keyframe twice. Batched over walkers with vmap, no Python loop over episodes.

Houses: house k of the split is ``generate_house(house_seed(split, seed, k))`` (as ObjectNav and
PointNav draw them); a ``HouseSet`` holds a range of them on the device with their navigable
grids. Training sets start at ``first_house`` below ``training.EVAL_HOUSE_OFFSET``, evaluation
sets at it.

Walks (``reset``, ``keyframes``): a walker draws a house, a goal cell uniformly among its
navigable cells and a start cell uniformly among those at least ``min_start_distance`` away
along the navigation graph (else any reachable cell, else any navigable one), with a uniform
yaw. It then follows the goal's geodesic field: of the 12 headings 30 deg apart whose forward
step is free (``world.collides`` at its end and midpoint, as a step tests), the one whose end
has the smallest field value (``navgrid.distance_at``) plus 0.05 m per 30 deg turn decides
MOVE_FORWARD (the current heading) or the turn towards it; once at the goal every free heading
scores 0, so it goes straight on and turns the least at obstacles; with probability
``random_action`` it takes a uniform random action instead. So walks cross rooms and doors the
way an explorer's do, with jitter. Each walk lasts ``trajectory_keyframes`` keyframes, one
every ``keyframe_every`` steps (FrontierNet runs every 6 poses); its observed-cell grid starts
empty and accumulates each keyframe's seen cells (``sims.frontier_labels``): the agent has
observed what its keyframes showed.

Batch (per keyframe, S = the network's input size): rgbd (S, S, 4) the network's input
(``ofjax.frontiernet.preprocess`` of the rendered RGB-D), df (S, S) the distance target y and
gain (S, S) int32 the gain class (``sims.frontier_labels``), both computed on the rendered
frame and sampled at the frame pixel nearest to each crop pixel's centre
(``ofjax.frontiernet.crop_to_frame``), and valid () whether the row counts (all rows here;
evaluation masks rows beyond its keyframe count). Frontier pixels are exactly those of class
>= 1.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from experiments.train import training
from ofjax import frontiernet as fnet
from sims import frontier_labels as fl
from sims import navgrid
from sims.episodes import house_seed
from sims.generator import generate_houses
from sims.house import House, stack_houses
from sims.render import Camera, intrinsics, render
from sims.splits import load_split
from sims.world import (FORWARD_STEP, MOVE_FORWARD, TURN_ANGLE, TURN_LEFT, TURN_RIGHT, collides,
                        step_pose)

# Heading offsets tried by the walker, in turns of TURN_ANGLE; straight ahead first wins ties.
_OFFSETS = np.array([0, 1, -1, 2, -2, 3, -3, 4, -4, 5, -5, 6])
_ARRIVED = 0.25  # m: a walker this close to its goal (geodesically) wanders on
_TURN_COST = 0.05  # m of field per turn: a heading must gain this much to be turned to


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Static settings of the walks and their labels.

    Attributes:
      split, seed: where the houses come from.
      camera: the sensor (the loop's default 160 x 120, HFOV 79, range 5 m).
      keyframe_every: steps between keyframes (the paper's detection interval).
      trajectory_keyframes: keyframes per walk before the walker starts a new one.
      random_action: probability of a uniformly random action instead of the walker's own.
      min_start_distance: m; the walk's start is at least this far from its goal, if it can be.
      labels: label settings (``sims.frontier_labels``).
    """

    split: str = "hm3d-like"
    seed: int = 0
    camera: Camera = Camera(width=160, height=120)
    keyframe_every: int = 6
    trajectory_keyframes: int = 20
    random_action: float = 0.2
    min_start_distance: float = 3.0
    labels: fl.LabelConfig = fl.LabelConfig()


@struct.dataclass
class HouseSet:
    """H houses on the device.

    Attributes:
      houses: House with leading axis H.  nav: (H, Hg, Wg) bool navigable cells.
      res: cell side of the grids, m (static).
    """

    houses: House
    nav: jax.Array
    res: float = struct.field(pytree_node=False)

    @property
    def size(self) -> int:
        return self.nav.shape[0]


def make_house_set(cfg: DataConfig, first: int, count: int) -> HouseSet:
    """Houses first .. first + count - 1 of the split, with their navigable grids."""
    lay = load_split(cfg.split).layout
    seeds = [house_seed(cfg.split, cfg.seed, k) for k in range(first, first + count)]
    batch = jax.tree.map(jnp.asarray, stack_houses(generate_houses(seeds, lay.spec, cfg.split)))
    training.world(batch.box_pos.shape[-2])  # the template, built outside any trace
    # A few houses at a time: one holds a (cells x boxes) distance table (~35 MB).
    nav = jax.jit(lambda h: jax.lax.map(lambda x: navgrid.navigable(x, lay.nav), h,
                                        batch_size=8))(batch)
    return HouseSet(houses=batch, nav=nav, res=lay.nav.resolution)


@struct.dataclass
class Walkers:
    """B walkers (leading axis B on every field).

    Attributes:
      house: (B,) int32 index into the HouseSet.  pose: (B, 3) [x, y, yaw] (m, m, rad).
      field: (B, Hg, Wg) float32 geodesic distance to the walk's goal, m (inf: unreachable).
      observed: (B, Hg, Wg) bool cells the walk's keyframes have seen.
      key: (B, 2) PRNG keys.
    """

    house: jax.Array
    pose: jax.Array
    field: jax.Array
    observed: jax.Array
    key: jax.Array


@struct.dataclass
class Batch:
    """B labelled keyframes: rgbd (B, S, S, 4) float32 in [0, 1], df (B, S, S) float32 target
    y, gain (B, S, S) int32 class, valid (B,) bool (see the module docstring)."""

    rgbd: jax.Array
    df: jax.Array
    gain: jax.Array
    valid: jax.Array


def _cell_xy(flat, origin, shape, res):
    """World (x, y) of the centre of flat cell index ``flat`` of a grid."""
    i, j = flat // shape[1], flat % shape[1]
    return jnp.stack([origin[0] + (j + 0.5) * res, origin[1] + (i + 0.5) * res])


def _uniform_cell(key, mask):
    """A flat index drawn uniformly among the True cells of ``mask`` (Hg, Wg)."""
    return jax.random.categorical(key, jnp.where(mask.reshape(-1), 0.0, -jnp.inf))


@functools.partial(jax.jit, static_argnames="cfg")
def reset(hs: HouseSet, house, key, cfg: DataConfig) -> Walkers:
    """Fresh walks for B walkers in houses ``house`` (B,) int32 (see the module docstring)."""
    def one(h, key):
        nav = hs.nav[h]
        k_goal, k_start, k_yaw, key = jax.random.split(key, 4)
        goal = _uniform_cell(k_goal, nav)
        field = navgrid.geodesic(nav, jnp.zeros(nav.size, bool).at[goal].set(True)
                                 .reshape(nav.shape), hs.res)
        reach = jnp.isfinite(field)
        far = reach & (field >= cfg.min_start_distance)
        pick = jnp.where(jnp.any(far), far, jnp.where(jnp.any(reach), reach, nav))
        xy = _cell_xy(_uniform_cell(k_start, pick), hs.houses.bounds[h, :2], nav.shape, hs.res)
        yaw = jax.random.uniform(k_yaw, (), minval=-jnp.pi, maxval=jnp.pi)
        return Walkers(house=h, pose=jnp.concatenate([xy, yaw[None]]).astype(jnp.float32),
                       field=field, observed=jnp.zeros_like(nav), key=key)

    return jax.vmap(one)(jnp.asarray(house, jnp.int32), jax.random.split(key, len(house)))


def _action(model, field, origin, res, pose, key, cfg: DataConfig):
    """One walker's next action (see the module docstring)."""
    k_rand, k_coin = jax.random.split(key)
    yaws = pose[2] + TURN_ANGLE * _OFFSETS
    step = FORWARD_STEP * jnp.stack([jnp.cos(yaws), jnp.sin(yaws), jnp.zeros_like(yaws)], -1)
    hit = jax.vmap(lambda s: collides(model, pose + s) | collides(model, pose + 0.5 * s))(step)
    at = jax.vmap(navgrid.distance_at, (None, 0, None, None))(field, pose[:2] + step[:, :2],
                                                                origin, res)
    arrived = navgrid.distance_at(field, pose[:2], origin, res) < _ARRIVED
    score = jnp.where(hit, jnp.inf, jnp.where(arrived, 0.0, at)) + _TURN_COST * np.abs(_OFFSETS)
    best = jnp.asarray(_OFFSETS)[jnp.argmin(score)]
    action = jnp.where(best == 0, MOVE_FORWARD, jnp.where(best > 0, TURN_LEFT, TURN_RIGHT))
    random = jax.random.randint(k_rand, (), MOVE_FORWARD, TURN_RIGHT + 1)
    return jnp.where(jax.random.bernoulli(k_coin, cfg.random_action), random, action)


def crop_index(hw: tuple[int, int], net: fnet.FrontierNetConfig):
    """(rows (S,), cols (S,)) int32: the frame pixel nearest to each crop row / column centre."""
    s = jnp.arange(net.input_size, dtype=jnp.float32)
    x = fnet.crop_to_frame(jnp.stack([s, s], -1), hw, net)  # [u, v] = [k, k]: x of u, y of v
    rows = jnp.clip(jnp.floor(x[:, 1] + 0.5), 0, hw[0] - 1).astype(jnp.int32)
    cols = jnp.clip(jnp.floor(x[:, 0] + 0.5), 0, hw[1] - 1).astype(jnp.int32)
    return rows, cols


@functools.partial(jax.jit, static_argnames=("cfg", "net"))
def keyframes(hs: HouseSet, w: Walkers, cfg: DataConfig, net: fnet.FrontierNetConfig
              ) -> tuple[Walkers, Batch]:
    """Every walker's keyframe at its pose, then ``keyframe_every`` steps of walking.

    Returns the walkers after the steps and the batch of the B keyframes.
    """
    cam = cfg.camera
    house = jax.tree.map(lambda a: a[w.house], hs.houses)
    nav = hs.nav[w.house]
    origin = house.bounds[:, :2]
    frame = jax.vmap(lambda h, p: render(h, p, cam))(house, w.pose)
    labels, observed = jax.vmap(
        lambda d, p, n, o, c: fl.frame_labels(d, p, n, o, c, hs.res, cam, cfg.labels))(
        frame.depth, w.pose, nav, w.observed, origin)
    rgbd, _ = fnet.preprocess(frame.rgb, frame.depth, intrinsics(cam), net)
    rows, cols = crop_index((cam.height, cam.width), net)
    sample = lambda a: a[:, rows][:, :, cols]  # noqa: E731
    batch = Batch(rgbd=rgbd, df=sample(labels.target), gain=sample(labels.gain_class),
                  valid=jnp.ones(w.house.shape, bool))

    model, axes = training.world(house.box_pos.shape[-2]).batched_model(house)

    def walk(_, state):
        pose, key = state
        keys = jax.vmap(jax.random.split)(key)
        action = jax.vmap(lambda m, f, o, p, k: _action(m, f, o, hs.res, p, k, cfg),
                          in_axes=(axes, 0, 0, 0, 0))(model, w.field, origin, pose, keys[:, 0])
        pose, _ = jax.vmap(step_pose, in_axes=(axes, 0, 0))(model, pose, action)
        return pose, keys[:, 1]

    pose, key = jax.lax.fori_loop(0, cfg.keyframe_every, walk, (w.pose, w.key))
    return w.replace(pose=pose, observed=observed, key=key), batch
