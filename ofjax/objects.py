"""Object hypotheses and their viewpoints (appendix Algorithm InsertViewpointIfAny).

The segmenter gives 3D centroids of target-object detections. They are merged into a fixed set of
X object hypotheses (the paper's object set X; the public code merges within 0.5 m, here a running
mean per slot instead of DBSCAN). Each hypothesis still worth visiting gets one viewpoint frontier
placed r_sep before the object, facing it; reaching it triggers VerifyAndSetTarget. A rejected
hypothesis stays in its slot so that later detections of the same thing are absorbed by it instead
of opening a new hypothesis (and a new viewpoint) at the same place.

Single episode; vmap outside. Distances in metres, angles in radians.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

# Direction used when the robot stands exactly on the object's xy (no direction to face).
_FALLBACK_DIR = (1.0, 0.0)


@struct.dataclass
class ObjectSet:
    """X object-hypothesis slots.

    Attributes:
      pos: (X, 3) float32 running-mean centroid of the absorbed detections, world frame [m].
      count: (X,) int32 number of detections absorbed.
      valid: (X,) bool slot in use.
      rejected: (X,) bool hypothesis discarded (verification failed or its viewpoint was dropped);
        it still absorbs detections near it but never gets a viewpoint again.
    """

    pos: jax.Array
    count: jax.Array
    valid: jax.Array
    rejected: jax.Array


def empty_objects(max_objects: int) -> ObjectSet:
    """An ObjectSet with `max_objects` free slots."""
    x = max_objects
    return ObjectSet(
        pos=jnp.zeros((x, 3), jnp.float32),
        count=jnp.zeros((x,), jnp.int32),
        valid=jnp.zeros((x,), bool),
        rejected=jnp.zeros((x,), bool),
    )


def _absorb_one(objects: ObjectSet, det: jax.Array, det_ok: jax.Array, r_merge) -> ObjectSet:
    """Merge one centroid det (3,) into the nearest hypothesis within r_merge, else a free slot.

    Nearest by 3D distance; ties go to the lowest slot. With no hypothesis near and no free slot
    the detection is ignored (the set is full of other objects).
    """
    dist = jnp.linalg.norm(objects.pos - det, axis=-1)
    dist = jnp.where(objects.valid, dist, jnp.inf)
    near = jnp.argmin(dist)
    merge = det_ok & (dist[near] < r_merge)
    free = jnp.argmin(objects.valid)  # first False; only used when some slot is free
    open_new = det_ok & ~merge & ~jnp.all(objects.valid)
    slot = jnp.where(merge, near, free)
    n = jnp.where(merge, objects.count[slot], 0)
    mean = (objects.pos[slot] * n + det) / (n + 1)
    # Masked writes (not scatters): elementwise under vmap, cheap to compile.
    m = (jnp.arange(objects.valid.shape[0]) == slot) & (merge | open_new)
    return objects.replace(
        pos=jnp.where(m[:, None], mean, objects.pos),
        count=jnp.where(m, n + 1, objects.count),
        valid=objects.valid | m,
        rejected=objects.rejected & ~(m & open_new),
    )


def absorb(objects: ObjectSet, det_pos: jax.Array, det_valid: jax.Array, r_merge) -> ObjectSet:
    """Merge detections into the hypotheses, one after another in detection order.

    Args:
      objects: the current set.
      det_pos: (M, 3) detected target centroids, world frame [m].
      det_valid: (M,) bool which rows are detections.
      r_merge: scalar merge radius [m] (traced).
    """

    def body(objs, det):
        pos, ok = det
        return _absorb_one(objs, pos, ok, r_merge), None

    objects, _ = jax.lax.scan(body, objects, (det_pos.astype(jnp.float32), det_valid))
    return objects


def viewpoint_pose(obj_pos: jax.Array, robot_pos: jax.Array, r_sep) -> tuple[jax.Array, jax.Array]:
    """Viewpoint r_sep before the object on the robot's side, facing it.

    f_z is the unit xy direction from the robot to the object (the paper's f_z, kept level because
    the robot moves in the plane); the viewpoint is x_i - r_sep f_z and its heading atan2(f_z).

    Args:
      obj_pos: (3,) object centroid [m]. robot_pos: (3,) robot position [m] (xy used).
      r_sep: scalar separation [m].
    Returns:
      (pos (3,) [m], heading () [rad]).
    """
    delta = obj_pos[:2] - robot_pos[:2]
    norm = jnp.linalg.norm(delta)
    f_z = jnp.where(norm > 1e-6, delta / jnp.maximum(norm, 1e-6), jnp.asarray(_FALLBACK_DIR))
    pos = obj_pos - r_sep * jnp.concatenate([f_z, jnp.zeros((1,))])
    return pos, jnp.arctan2(f_z[1], f_z[0])


def reject(objects: ObjectSet, slot: jax.Array, do: jax.Array) -> ObjectSet:
    """Mark hypothesis `slot` rejected when `do` (a no-op otherwise)."""
    m = (jnp.arange(objects.rejected.shape[0]) == slot) & do
    return objects.replace(rejected=objects.rejected | m)


def confirmed(presence_p: jax.Array, p_presence) -> jax.Array:
    """VerifyAndSetTarget's test: the VLM presence probability strictly above p_presence."""
    return presence_p > p_presence


def verify_and_set_target(objects: ObjectSet, slot, query, dropped, presence_p, p_presence):
    """VerifyAndSetTarget for the viewpoint of hypothesis `slot`.

    Args:
      slot: () int32 the viewpoint's object slot.
      query: () bool the viewpoint was reached: the VLM is asked about the current view.
      dropped: () bool the viewpoint was dropped (stalled / unreachable): never verified.
      presence_p: () VLM presence probability; p_presence: its threshold (traced).
    Returns:
      (objects with the hypothesis rejected unless confirmed, ok () bool confirmed, target (3,)
      the hypothesis centroid x* [m], meaningful when ok).
    """
    ok = query & confirmed(presence_p, p_presence)
    objects = reject(objects, slot, dropped | (query & ~ok))
    return objects, ok, objects.pos[jnp.maximum(slot, 0)]
