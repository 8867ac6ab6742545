"""Simulated VLM and segmentation backends, computed in JAX from the simulator's ground truth.

They live outside ``ofjax`` on purpose: the method only sees their answers (a probability per
frontier label, a presence probability, target masks), exactly what a real VLM and an
open-vocabulary segmenter would return, so the whole episode loop stays one compiled program.

- ``oracle``: a frontier's probability grows with the geodesic progress it offers toward the
  nearest goal view point (it knows where the goal is).
- ``semantic``: the prior of the goal category given the type of the room that lies behind the
  frontier, with calibrated logit noise (it knows what kind of room lies there, not where the
  object is). The prior is the generator's own placement prior.
- ``constant``: 0.5 for every frontier (pure exploration).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from experiments.vlm_kinds import VLM_KINDS  # noqa: F401 (re-exported: the runner, tests)
from sims import vocabulary
from sims.furniture import GROUPS
from sims.house import CATEGORIES, ROOM_TYPES, House
from sims.navgrid import distance_at
from sims.render import visible_instances
from sims.splits import load_split
from sims.trirender import TriMesh

# Categories a segmenter prompted with the key may return by mistake (look-alikes).
LOOKALIKES = {
    "chair": ("sofa", "desk"),
    "bed": ("sofa",),
    "plant": ("shelf",),
    "toilet": ("sink", "bathtub"),
    "tv_monitor": ("cabinet", "shelf"),
    "sofa": ("bed", "chair", "seating"),
    "table": ("desk", "counter"),
    "picture": ("tv_monitor",),
    "cabinet": ("chest_of_drawers", "shelf"),
    "cushion": ("sofa",),
    "chest_of_drawers": ("cabinet",),
    "sink": ("toilet", "counter"),
    "stool": ("chair",),
    "towel": ("clothes",),
    "shower": ("bathtub",),
    "bathtub": ("shower", "sink"),
    "counter": ("table", "cabinet"),
    "fireplace": ("cabinet",),
    "gym_equipment": ("table",),
    "seating": ("sofa", "chair"),
    "clothes": ("towel",),
}


@functools.lru_cache(maxsize=None)
def room_category_prior(split: str = "hm3d-like", samples: int = 64) -> np.ndarray:
    """P(at least one instance of category c in a room of type r), (R_types, C) float32.

    Derived from the generator itself: each furniture group of ``sims.furniture.GROUPS`` is
    sampled to learn which categories it yields, then 1 - prod(1 - p_group P(c | group)) over
    a room type's groups in the split's room priors. This is what a well-calibrated VLM would
    believe about room semantics (placement failures in small rooms make it slightly optimistic).
    """
    priors = load_split(split).room_priors
    yields = {}
    for k, (name, make) in enumerate(sorted(GROUPS.items())):
        rng = np.random.default_rng([0, k])
        counts = np.zeros(len(CATEGORIES))
        for _ in range(samples):
            for cat in {c for c, _ in make(rng)}:
                counts[CATEGORIES.index(cat)] += 1
        yields[name] = counts / samples
    prior = np.zeros((len(ROOM_TYPES), len(CATEGORIES)), np.float64)
    for r, room in enumerate(ROOM_TYPES):
        absent = np.ones(len(CATEGORIES))
        for group, p, _ in priors[room]:
            absent *= 1.0 - p * yields[group]
        prior[r] = 1.0 - absent
    return prior.astype(np.float32)


@functools.lru_cache(maxsize=None)
def lookalike_matrix() -> np.ndarray:
    """(C, C) bool: may the segmenter prompted with category g return category c.

    An open-vocabulary name is built from its base category's template (``sims.vocabulary``),
    so it looks like that base, like the base's other variants, and like the base's
    look-alikes ("loveseat" like "sofa", "armchair" and "bed")."""
    base = np.array([CATEGORIES.index(vocabulary.base_of(c)) for c in CATEGORIES])
    pairs = np.zeros((len(CATEGORIES), len(CATEGORIES)), bool)
    for goal, others in LOOKALIKES.items():
        for other in others:
            pairs[CATEGORIES.index(goal), CATEGORIES.index(other)] = True
    m = pairs[base[:, None], base[None, :]] | (base[:, None] == base[None, :])
    np.fill_diagonal(m, False)
    return m


@struct.dataclass
class EpisodeTruth:
    """Ground truth a simulated backend may read, for one episode.

    Attributes:
      house: the episode's House (unbatched).
      goal_field: (Hg, Wg) float32 geodesic distance to the nearest goal view point, m.
      grid_origin: (2,) world (x, y) of the grid corner, m.
      goal: () int32 goal category index (into CATEGORIES): the noun the segmenter is given.
      goal_mask: (O,) bool the instances that satisfy the goal (``sims.goals``): all of the
        category's for a plain goal, e.g. only those in a bathroom for "plant in the bathroom".
      goal_room: () int32 the ROOM_TYPES index an in_room goal names, -1 otherwise.
      vlm_kind: () int32 index into VLM_KINDS of the simulated VLM answering this episode
        (traced, so one compiled program runs a backend comparison side by side).
      driver: () int32 index into ``experiments.methods.DRIVERS``: who chooses the episode's
        actions (0: the method's agent; a reference agent of ``sims.reference_agents``).
      mesh: None for a procedural house (the camera sees ``house``'s boxes); for a mesh scene
        (``sims.mesh_scene``) the TriMesh the camera sees, while ``house`` holds its collision
        boxes, rooms and objects. Its presence is static: it picks the renderer at trace time.
        It has no episode axis: a batch's episodes share it (``loop.TRUTH_AXES``).
    """

    house: House
    goal_field: jax.Array
    grid_origin: jax.Array
    goal: jax.Array
    goal_mask: jax.Array
    goal_room: jax.Array
    vlm_kind: jax.Array
    driver: jax.Array
    mesh: TriMesh | None = None


@dataclasses.dataclass(frozen=True)
class SimVLM:
    """A simulated VLM answering the paper's two queries; ``EpisodeTruth.vlm_kind`` picks which of
    ``VLM_KINDS`` answers the frontier query.

    Attributes:
      progress_scale: oracle's softness, m of geodesic progress per logit unit.
      noise_logit: semantic's logit noise std (calibration noise).
      lookahead: m beyond a frontier at which the semantic backend reads the room type.
      presence_error: probability that the presence answer is flipped (all kinds).
      presence_pixels: fraction of the image a goal instance must cover to count as present.
      grid_res: m per cell of ``goal_field``.
      split: whose room priors the semantic backend believes (``room_category_prior``).
      other_room_prior: semantic's belief that an in_room goal lies in a room of another type.
    """

    progress_scale: float = 0.5
    noise_logit: float = 0.75
    lookahead: float = 0.75
    presence_error: float = 0.0
    presence_pixels: float = 0.002
    grid_res: float = 0.1
    split: str = "hm3d-like"
    other_room_prior: float = 0.02

    def frontier_probs(self, key, truth: EpisodeTruth, robot_xy, pos, heading, valid):
        """Probability per frontier slot that moving there leads to the goal.

        Args: key PRNG key; robot_xy (2,); pos (K, 3); heading (K,) rad; valid (K,) bool.
        Returns: (K,) float32 in [0, 1], 0.5 on invalid slots (the paper's "unseen" value).
        """
        answers = jnp.stack([self._oracle(truth, robot_xy, pos),
                             self._semantic(key, truth, pos, heading),
                             jnp.full(pos.shape[:1], 0.5)])  # in VLM_KINDS order
        p = answers[truth.vlm_kind]
        return jnp.where(valid, p, 0.5).astype(jnp.float32)

    def _oracle(self, truth: EpisodeTruth, robot_xy, pos):
        at = lambda xy: distance_at(truth.goal_field, xy, truth.grid_origin, self.grid_res)  # noqa: E731
        d_front = jax.vmap(at)(pos[:, :2])
        progress = jnp.where(jnp.isfinite(d_front), at(robot_xy) - d_front, -10.0)
        return jax.nn.sigmoid(progress / self.progress_scale)

    def _semantic(self, key, truth: EpisodeTruth, pos, heading):
        ahead = pos[:, :2] + self.lookahead * jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)
        room = jax.vmap(lambda xy: room_at(truth.house, xy))(ahead)
        prior = jnp.asarray(room_category_prior(self.split))
        room_type = truth.house.room_type[room]
        prior = prior[room_type, truth.goal]
        # "plant in the bathroom": a reader of the goal text believes only bathrooms hold it
        named = (truth.goal_room < 0) | (room_type == truth.goal_room)
        prior = jnp.where(named, prior, self.other_room_prior)
        logit = jnp.log(prior + 1e-3) - jnp.log1p(-prior + 1e-3)
        noise = self.noise_logit * jax.random.normal(key, logit.shape)
        return jnp.where(room >= 0, jax.nn.sigmoid(logit + noise), 0.5)

    def presence(self, key, truth: EpisodeTruth, inst, depth):
        """Probability that a goal instance is in view within 5 m (the verification query): an
        instance of the category that breaks the goal's relation (a plant in the kitchen when
        the goal is "plant in the bathroom") does not count.

        Args: inst (H, W) int32 instance ids; depth (H, W) m.
        Returns: () float32, near 1 when present, near 0 when absent.
        """
        is_goal = jnp.concatenate([jnp.zeros(1, bool), truth.goal_mask & truth.house.obj_valid])
        hit = is_goal[inst] & (depth > 0.0) & (depth <= 5.0)
        present = jnp.mean(hit) >= self.presence_pixels
        flip = jax.random.uniform(key) < self.presence_error
        return jnp.where(present != flip, 0.95, 0.05).astype(jnp.float32)


@dataclasses.dataclass(frozen=True)
class SimSegmenter:
    """An open-vocabulary segmenter (image + goal text -> instance masks) from the semantic channel.

    Noise model: each visible goal instance is missed with ``p_miss`` per frame; each visible
    look-alike instance is returned as the goal with ``p_confuse`` per frame, so false
    positives reach the VLM verification step.

    Attributes:
      max_masks: M, masks per frame (label image values 1..M).
      p_miss, p_confuse: per-frame, per-instance probabilities.
    """

    max_masks: int = 4
    p_miss: float = 0.1
    p_confuse: float = 0.02

    def __call__(self, key, truth: EpisodeTruth, inst):
        """Label image of target masks: (H, W) int32, 0 = background, m in 1..M = mask m."""
        house = truth.house
        n_obj = house.obj_category.shape[0]
        visible = visible_instances(inst, n_obj) & house.obj_valid
        is_goal = house.obj_category == truth.goal
        looks = jnp.asarray(lookalike_matrix())[truth.goal]
        looks = looks[house.obj_category]
        k_miss, k_conf = jax.random.split(key)
        keep = jax.random.uniform(k_miss, (n_obj,)) >= self.p_miss
        conf = jax.random.uniform(k_conf, (n_obj,)) < self.p_confuse
        detected = visible & ((is_goal & keep) | (looks & conf))
        rank = jnp.cumsum(detected) * detected  # 1..n for detected objects, 0 otherwise
        rank = jnp.where(rank <= self.max_masks, rank, 0)
        table = jnp.concatenate([jnp.zeros(1, jnp.int32), rank.astype(jnp.int32)])
        return table[inst]


def room_at(house: House, xy):
    """Index of the valid room whose rectangle holds ``xy`` (2,), -1 outside every room."""
    r = house.room_rect
    inside = (house.room_valid & (xy[0] >= r[:, 0]) & (xy[0] <= r[:, 2])
              & (xy[1] >= r[:, 1]) & (xy[1] <= r[:, 3]))
    return jnp.where(inside.any(), jnp.argmax(inside), -1)
