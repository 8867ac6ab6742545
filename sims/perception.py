"""Simulated VLM and segmentation backends, computed in JAX from the simulator's ground truth.

They live outside ``ofjax`` on purpose: the method only sees their answers (a probability per
frontier label, a presence probability, target masks), exactly what a real VLM and an
open-vocabulary segmenter would return, so the whole episode loop stays one compiled program.

- ``oracle``: a frontier's probability grows with the geodesic progress it offers toward the
  nearest goal view point (it knows where the goal is).
- ``semantic``: what a VLM can read from the marked image: the objects in view around each
  frontier's mark (those in the room the frontier lies in, or within ``cue_radius`` of it) tell
  the room type, and the goal's prior in rooms of that type is the answer, with logit noise; a
  goal instance in view there makes it near 1, and a frontier with nothing recognisable around
  it gets 0.5. It never reads the map behind a frontier. The priors are the generator's own.
- ``constant``: 0.5 for every frontier (pure exploration).

How good each part of the simulated perception is (the VLM's quality ``q``, the segmenter's
misses, false detections and mask noise, the verification's false accepts and rejects) is a
``PerceptionParams`` of traced values per episode, so that a sweep over any of them is one
compiled program; docs/PERCEPTION.md gives each default's source.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sims import vocabulary
from sims.furniture import GROUPS
from sims.generator import ROOM_TEXTURES
from sims.house import CATEGORIES, ROOM_TYPES, House
from sims.navgrid import distance_at
from sims.render import visible_instances
from sims.splits import load_split
from sims.trirender import TriMesh
from sims.vlm_kinds import VLM_KINDS  # noqa: F401 (re-exported: the runner, tests)

# Categories a segmenter prompted with the key may return by mistake (look-alikes). Pictures
# for tv_monitor and plant: the confusions real detectors make on HM3D (tv 23% and potted plant
# 0% proposal precision beside some 22 pictures a scene, ../shared/reference/CALIBRATION.md
# section 5).
LOOKALIKES = {
    "chair": ("sofa", "desk"),
    "bed": ("sofa",),
    "plant": ("shelf", "picture"),
    "toilet": ("sink", "bathtub"),
    "tv_monitor": ("cabinet", "shelf", "picture"),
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
    It is conditional on the house holding c, so a split's ``house_presence`` does not enter:
    an episode is only ever drawn in a house that holds its goal, and the agent is told so.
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
class PerceptionParams:
    """The simulated perception's quality, for one episode (every field a traced float32 ()).

    Attributes:
      vlm_quality: q in [0, 1], how much of the simulated VLM's evidence reaches its frontier
        answers: the answer's logit is ``q * L + 2 sqrt(q (1 - q)) * quality_noise * N(0, 1)``
        for the backend's logit L, so q = 0 answers 0.5 for every frontier (exploration only),
        q = 1 the backend itself (for the oracle backend: the oracle), and between the answer
        is both weaker and noisier.
      seg_miss: per frame, the probability that the segmenter misses a visible goal instance.
      seg_false: per frame, the probability that it returns a visible look-alike instance
        (``lookalike_matrix``) as the goal: the false positives that reach verification.
      seg_mask_shift: each returned mask is shifted by up to this fraction of the image width
        (uniform per mask and axis, at most ``SimSegmenter.max_shift`` of it), so that its
        pixels spill onto what lies beside the object (the target's position errs).
      verify_false_accept: the probability that the presence query answers yes with no goal
        instance in view.
      verify_false_reject: the probability that it answers no with one in view.
      vlm_room_cue: the weight the semantic VLM gives the floor under a frontier's mark (which
        the detector found in this frame, so it is in view) beside the objects around it: the
        floor tells the room's type up to the types that share its material
        (``floor_appearance``); 0 reads objects alone.
    """

    vlm_quality: jax.Array
    seg_miss: jax.Array
    seg_false: jax.Array
    seg_mask_shift: jax.Array
    verify_false_accept: jax.Array
    verify_false_reject: jax.Array
    vlm_room_cue: jax.Array


# The defaults and where each comes from: docs/PERCEPTION.md.
PERCEPTION_DEFAULTS = dict(vlm_quality=1.0, seg_miss=0.1, seg_false=0.34, seg_mask_shift=0.0,
                           verify_false_accept=0.06, verify_false_reject=0.0,
                           vlm_room_cue=1.0)


def perception_params(**overrides) -> PerceptionParams:
    """``PERCEPTION_DEFAULTS`` with ``overrides`` (ValueError for an unknown field or a value
    outside [0, 1])."""
    fields = tuple(f.name for f in dataclasses.fields(PerceptionParams))
    bad = [k for k in overrides if k not in fields]
    if bad:
        raise ValueError(f"unknown perception field {bad[0]!r}; known fields: "
                         f"{', '.join(fields)}")
    values = {**PERCEPTION_DEFAULTS, **overrides}
    for k, v in values.items():
        if not 0.0 <= float(v) <= 1.0:
            raise ValueError(f"perception.{k} = {v} is not in [0, 1]")
    return PerceptionParams(**{k: np.float32(v) for k, v in values.items()})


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
      driver: () int32 index into ``experiments.eval.methods.DRIVERS``: who chooses the episode's
        actions (0: the method's agent; a reference agent of ``sims.reference_agents``).
      perception: the simulated perception's quality (``PerceptionParams``; traced, like
        ``vlm_kind``, so variants of it run side by side).
      mesh: None for a procedural house (the camera sees ``house``'s boxes); for a mesh scene
        (``sims.mesh_scene``) the TriMesh the camera sees, while ``house`` holds its collision
        boxes, rooms and objects. Its presence is static: it picks the renderer at trace time.
        It has no episode axis: a batch's episodes share it (``loop.TRUTH_AXES``).
      scene: () int32 which of ``mesh``'s scenes the episode is in, where ``mesh`` is a
        ``sims.bvh.BVHScenes`` of several (``objectnav.scenes_mesh``); None: its first.
    """

    house: House
    goal_field: jax.Array
    grid_origin: jax.Array
    goal: jax.Array
    goal_mask: jax.Array
    goal_room: jax.Array
    vlm_kind: jax.Array
    driver: jax.Array
    perception: PerceptionParams
    mesh: TriMesh | None = None
    scene: jax.Array | None = None


@dataclasses.dataclass(frozen=True)
class SimVLM:
    """A simulated VLM answering the paper's two queries; ``EpisodeTruth.vlm_kind`` picks which of
    ``VLM_KINDS`` answers the frontier query, ``EpisodeTruth.perception`` how well.

    Attributes:
      progress_scale: oracle's softness, m of geodesic progress per logit unit.
      noise_logit: semantic's logit noise std (calibration noise).
      cue_radius: m; semantic reads a frontier's cues from the objects in view in its room or
        within this distance of it (what lies around its mark in the image).
      cue_stride: semantic sees an object when it covers a pixel of the frame subsampled by
        this stride on both axes (about stride^2 pixels: a VLM does not name a speck).
      goal_in_view: semantic's answer for a frontier with a goal instance among its cues.
      quality_noise: logit noise std at q = 1/2 (``PerceptionParams.vlm_quality``).
      presence_pixels: fraction of the image a goal instance must cover to count as present.
      grid_res: m per cell of ``goal_field``.
      split: whose room priors the semantic backend believes (``room_category_prior``).
      other_room_prior: semantic's belief that an in_room goal lies in a room of another type.
    """

    progress_scale: float = 0.5
    noise_logit: float = 0.75
    cue_radius: float = 2.0
    cue_stride: int = 4
    goal_in_view: float = 0.95
    quality_noise: float = 1.0
    presence_pixels: float = 0.002
    grid_res: float = 0.1
    split: str = "hm3d-like"
    other_room_prior: float = 0.02

    def frontier_probs(self, key, truth: EpisodeTruth, robot_xy, pos, valid, inst):
        """Probability per frontier slot that moving there leads to the goal.

        Args: key PRNG key; robot_xy (2,); pos (K, 3) m; valid (K,) bool; inst (H, W) int32
          the frame's instance ids (the marked image's content).
        Returns: (K,) float32 in [0, 1], 0.5 on invalid slots (the paper's "unseen" value).
        """
        k_sem, k_q = jax.random.split(key)
        logits = jnp.stack([self._oracle(truth, robot_xy, pos),
                            self._semantic(k_sem, truth, pos, inst),
                            jnp.zeros(pos.shape[:1])])  # in VLM_KINDS order
        q = truth.perception.vlm_quality
        noise = jax.random.normal(k_q, pos.shape[:1])
        logit = q * logits[truth.vlm_kind] + 2.0 * jnp.sqrt(q * (1.0 - q)) * (
            self.quality_noise * noise)
        p = jnp.where(truth.vlm_kind == VLM_KINDS.index("constant"), 0.5, jax.nn.sigmoid(logit))
        return jnp.where(valid, p, 0.5).astype(jnp.float32)

    def _oracle(self, truth: EpisodeTruth, robot_xy, pos):
        at = lambda xy: distance_at(truth.goal_field, xy, truth.grid_origin, self.grid_res)  # noqa: E731
        d_front = jax.vmap(at)(pos[:, :2])
        progress = jnp.where(jnp.isfinite(d_front), at(robot_xy) - d_front, -10.0)
        return progress / self.progress_scale

    def _semantic(self, key, truth: EpisodeTruth, pos, inst):
        """(K,) logits from the objects in view around each frontier (``semantic_evidence``),
        with logit noise."""
        p = semantic_evidence(truth, pos, inst, self.split, self.cue_radius, self.cue_stride,
                              self.goal_in_view, self.other_room_prior)
        logit = jnp.log(p + 1e-3) - jnp.log1p(-p + 1e-3)
        return logit + self.noise_logit * jax.random.normal(key, logit.shape)

    def presence(self, key, truth: EpisodeTruth, inst, depth):
        """Probability that a goal instance is in view within 5 m (the verification query): an
        instance of the category that breaks the goal's relation (a plant in the kitchen when
        the goal is "plant in the bathroom") does not count. Wrong with the episode's
        ``verify_false_reject`` when one is, ``verify_false_accept`` when none is.

        Args: inst (H, W) int32 instance ids; depth (H, W) m.
        Returns: () float32, 0.95 for yes, 0.05 for no.
        """
        is_goal = jnp.concatenate([jnp.zeros(1, bool), truth.goal_mask & truth.house.obj_valid])
        hit = is_goal[inst] & (depth > 0.0) & (depth <= 5.0)
        present = jnp.mean(hit) >= self.presence_pixels
        u = jax.random.uniform(key)
        per = truth.perception
        yes = jnp.where(present, u >= per.verify_false_reject, u < per.verify_false_accept)
        return jnp.where(yes, 0.95, 0.05).astype(jnp.float32)


@functools.lru_cache(maxsize=None)
def room_type_given_category(split: str = "hm3d-like") -> np.ndarray:
    """P(room type | an instance of category c is in the room), (C, R_types) float32: the
    room types' ``room_category_prior`` column for c, normalised (room types equally likely a
    priori); a category no room holds gives zeros."""
    prior = room_category_prior(split).T.astype(np.float64)
    total = prior.sum(1, keepdims=True)
    return np.where(total > 0, prior / np.maximum(total, 1e-12), 0.0).astype(np.float32)


@functools.lru_cache(maxsize=None)
def floor_appearance() -> np.ndarray:
    """P(room type | the floor of a room of type t), (R_types, R_types) float32: uniform over
    the room types whose floors share t's material (``sims.generator.ROOM_TEXTURES``: planks
    for bedrooms, living and dining rooms, tiles for bathrooms and kitchens, carpet for
    offices and hallways), as one reads the material, not the paint, from a patch of floor."""
    floor = [ROOM_TEXTURES[t][0] for t in ROOM_TYPES]
    same = np.array([[a == b for b in floor] for a in floor], np.float32)
    return same / same.sum(1, keepdims=True)


def semantic_evidence(truth: EpisodeTruth, pos, inst, split: str, cue_radius: float,
                      stride: int, goal_in_view: float, other_room_prior: float):
    """What the marked image tells about each frontier, before noise: (K,) float32 P(goal).

    A frontier's cues are the valid objects in view (a pixel of ``inst[::stride, ::stride]``)
    that lie in the room holding the frontier or within ``cue_radius`` m of it (xy, box
    centre), and the floor under its mark with weight ``perception.vlm_room_cue`` when the
    mark lies in a room. Each object votes for the room types with
    ``room_type_given_category``, the floor with ``floor_appearance``; the answer is the
    goal's ``room_category_prior`` under the weighted mean vote (for an in_room goal,
    ``other_room_prior`` in rooms of another type), or ``goal_in_view`` when a goal instance is
    among the cues, or 0.5 without any cue.

    Args: pos (K, 3) m; inst (H, W) int32 instance ids (0 background, k + 1 object k).
    """
    house = truth.house
    n_obj = house.obj_category.shape[0]
    seen = visible_instances(inst[::stride, ::stride], n_obj) & house.obj_valid  # (O,)
    centre = 0.5 * (house.obj_aabb[:, :2] + house.obj_aabb[:, 3:5])  # (O, 2)
    room = jax.vmap(lambda xy: room_at(house, xy))(pos[:, :2])  # (K,)
    near = jnp.linalg.norm(centre[None] - pos[:, None, :2], axis=-1) <= cue_radius
    same_room = (house.obj_room[None] == room[:, None]) & (room[:, None] >= 0)
    cues = seen[None] & (near | same_room)  # (K, O)
    votes = jnp.asarray(room_type_given_category(split))[house.obj_category]  # (O, R)
    floor = jnp.asarray(floor_appearance())[house.room_type[jnp.maximum(room, 0)]]  # (K, R)
    w_floor = jnp.where(room >= 0, truth.perception.vlm_room_cue, 0.0)  # (K,)
    count = cues.sum(1) + w_floor
    p_type = (cues.astype(jnp.float32) @ votes + w_floor[:, None] * floor) / jnp.where(
        count > 0, count, 1.0)[:, None]  # (K, R)
    prior = jnp.asarray(room_category_prior(split))[:, truth.goal]  # (R,)
    types = jnp.arange(prior.shape[0])
    named = (truth.goal_room < 0) | (types == truth.goal_room)
    p = p_type @ jnp.where(named, prior, other_room_prior)
    goal_cue = jnp.any(cues & truth.goal_mask[None], axis=1)
    p = jnp.where(goal_cue, goal_in_view, p)
    return jnp.where(count > 0, p, 0.5)


@dataclasses.dataclass(frozen=True)
class SimSegmenter:
    """An open-vocabulary segmenter (image + goal text -> instance masks) from the semantic channel.

    Noise model (``EpisodeTruth.perception``): each visible goal instance is missed with
    ``seg_miss`` per frame; each visible look-alike instance is returned as the goal with
    ``seg_false`` per frame, so false positives reach the VLM verification step; each returned
    mask is shifted by up to ``seg_mask_shift`` of the image width.

    Attributes:
      max_masks: M, masks per frame (label image values 1..M).
      max_shift: the largest mask shift, as a fraction of the image width (it sizes the
        padding, so it is static; ``seg_mask_shift`` beyond it is clipped to it).
    """

    max_masks: int = 4
    max_shift: float = 0.125

    def __call__(self, key, truth: EpisodeTruth, inst):
        """Label image of target masks: (H, W) int32, 0 = background, m in 1..M = mask m."""
        house = truth.house
        per = truth.perception
        n_obj = house.obj_category.shape[0]
        visible = visible_instances(inst, n_obj) & house.obj_valid
        is_goal = house.obj_category == truth.goal
        looks = jnp.asarray(lookalike_matrix())[truth.goal]
        looks = looks[house.obj_category]
        k_miss, k_conf = jax.random.split(key)
        keep = jax.random.uniform(k_miss, (n_obj,)) >= per.seg_miss
        conf = jax.random.uniform(k_conf, (n_obj,)) < per.seg_false
        detected = visible & ((is_goal & keep) | (looks & conf))
        rank = jnp.cumsum(detected) * detected  # 1..n for detected objects, 0 otherwise
        rank = jnp.where(rank <= self.max_masks, rank, 0)
        table = jnp.concatenate([jnp.zeros(1, jnp.int32), rank.astype(jnp.int32)])
        labels = table[inst]
        # a stream of its own: the misses and false detections draw as without the shift
        return self._shift(jax.random.fold_in(key, 2), labels, per.seg_mask_shift)

    def _shift(self, key, labels, fraction):
        """Each mask m of ``labels`` moved by its own uniform integer offset of at most
        ``fraction`` of the width on each axis (pixels moved past the edge are dropped, a
        moved mask covers another's pixels only where that one has none)."""
        h, w = labels.shape
        cap = max(1, int(round(self.max_shift * w)))
        reach = jnp.clip(jnp.round(fraction * w), 0, cap)
        offsets = jnp.round(jax.random.uniform(key, (self.max_masks, 2), minval=-1.0,
                                               maxval=1.0) * reach).astype(jnp.int32)
        padded = jnp.pad(labels, cap)
        out = jnp.zeros_like(labels)
        for m in range(1, self.max_masks + 1):
            di, dj = offsets[m - 1, 0], offsets[m - 1, 1]
            moved = jax.lax.dynamic_slice(padded, (cap - di, cap - dj), (h, w)) == m
            out = jnp.where(moved & (out == 0), m, out)
        return out


def room_at(house: House, xy):
    """Index of the valid room whose rectangle holds ``xy`` (2,), -1 outside every room."""
    r = house.room_rect
    inside = (house.room_valid & (xy[0] >= r[:, 0]) & (xy[0] <= r[:, 2])
              & (xy[1] >= r[:, 1]) & (xy[1] <= r[:, 3]))
    return jnp.where(inside.any(), jnp.argmax(inside), -1)
