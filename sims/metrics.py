"""Habitat ObjectNav metrics: a pure per-step JAX updater and a plain NumPy reference.

Definitions (habitat-lab's ``Success``, ``SPL``, ``SoftSPL`` measures, restated):
  * DistanceToGoal (DTG): geodesic distance from the agent to the nearest view point of any
    instance of the goal category (the caller computes it, e.g. ``navgrid.distance_at`` on
    ``episodes.goal_field``); d0 = DTG at reset.
  * L: sum over steps of the Euclidean displacement of the agent (xy; the agent never leaves the
    floor plane, so this equals habitat's 3D displacement).
  * Success = 1 iff STOP was called and DTG < success_distance (0.1 m). A timeout scores 0.
  * SPL = Success * d0 / max(d0, L).
  * SoftSPL = max(0, 1 - DTG / d0) * d0 / max(d0, L); it needs no STOP.
Habitat leaves d0 = 0 or d0 = inf undefined (0 / 0); here both give SPL = SoftSPL = 0. Episodes
exclude them anyway (finite d0 >= 1 m).

The paper's own success (``paper_success``): STOP called within ``radius`` (1.0 m) xy Euclidean
distance of the footprint of an instance of the goal category that the caller declares visible
from the stop pose.

The JAX updater is for ONE episode inside a compiled scan; vmap outside. Once STOP is called the
record freezes, so steps a batched loop runs after an episode ended do not count.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct

from sims.navgrid import rect_distance


@struct.dataclass
class NavMetrics:
    """Running metric state of one episode.

    Attributes:
      path_length: () float32 L so far, m.
      prev_pos: (2,) float32 last position, m.
      d0: () float32 DistanceToGoal at reset, m.
      dtg: () float32 DistanceToGoal after the latest step, m.
      called_stop: () bool, True once STOP was called (the record is then frozen).
      num_steps: () int32 steps counted (STOP included).
    """

    path_length: jnp.ndarray
    prev_pos: jnp.ndarray
    d0: jnp.ndarray
    dtg: jnp.ndarray
    called_stop: jnp.ndarray
    num_steps: jnp.ndarray


def init(pos, dtg0) -> NavMetrics:
    """Metric state at reset. pos: (2,) start xy, m; dtg0: () DistanceToGoal at the start, m."""
    dtg0 = jnp.asarray(dtg0, jnp.float32)
    return NavMetrics(path_length=jnp.float32(0.0), prev_pos=jnp.asarray(pos, jnp.float32),
                      d0=dtg0, dtg=dtg0, called_stop=jnp.bool_(False), num_steps=jnp.int32(0))


def update(m: NavMetrics, new_pos, dtg, stop) -> NavMetrics:
    """One step: the agent is now at new_pos (2,) with DistanceToGoal dtg; stop: () bool, the
    action just taken was STOP. A no-op once STOP has been called."""
    new_pos = jnp.asarray(new_pos, jnp.float32)
    live = ~m.called_stop
    step = jnp.linalg.norm(new_pos - m.prev_pos)
    return NavMetrics(
        path_length=jnp.where(live, m.path_length + step, m.path_length),
        prev_pos=jnp.where(live, new_pos, m.prev_pos),
        d0=m.d0,
        dtg=jnp.where(live, jnp.asarray(dtg, jnp.float32), m.dtg),
        called_stop=m.called_stop | jnp.asarray(stop, bool),
        num_steps=m.num_steps + live.astype(jnp.int32),
    )


def _path_ratio(d0, path_length):
    """d0 / max(d0, L), 0 where d0 is not a positive finite number."""
    ok = jnp.isfinite(d0) & (d0 > 0.0)
    return jnp.where(ok, d0 / jnp.maximum(jnp.where(ok, d0, 1.0), path_length), 0.0)


def finalize(m: NavMetrics, success_distance=0.1) -> dict:
    """Episode metrics (each a () float32): success, spl, soft_spl, distance_to_goal (m),
    path_length (m), num_steps. success_distance may be traced (a sweep parameter)."""
    success = (m.called_stop & (m.dtg < success_distance)).astype(jnp.float32)
    ratio = _path_ratio(m.d0, m.path_length)
    ok = jnp.isfinite(m.d0) & (m.d0 > 0.0)
    soft = jnp.where(ok, jnp.maximum(0.0, 1.0 - m.dtg / jnp.where(ok, m.d0, 1.0)), 0.0)
    return dict(success=success, spl=success * ratio, soft_spl=soft * ratio,
                distance_to_goal=m.dtg, path_length=m.path_length,
                num_steps=m.num_steps.astype(jnp.float32))


def paper_success(stop_called, pos, obj_aabb, goal_mask, visible, radius=1.0):
    """The paper's success: STOP within ``radius`` (m, xy) of a visible goal instance.

    Args:
      stop_called: () bool.  pos: (2,) stop xy, m.  obj_aabb: (O, 6) object boxes, m.
      goal_mask: (O,) bool, valid instances of the goal category.
      visible: (O,) bool, instance visible from the stop pose (oracle, given by the caller).
      radius: m, distance to the instance's xy footprint.
    Returns:
      () float32 in {0, 1}.
    """
    foot = obj_aabb[:, jnp.asarray([0, 1, 3, 4])]
    near = rect_distance(jnp.asarray(pos, jnp.float32), foot) <= radius
    return (stop_called & jnp.any(goal_mask & visible & near)).astype(jnp.float32)


def habitat_metrics_np(positions, stop_called, dtg_per_step, success_distance=0.1) -> dict:
    """Plain NumPy reference, stepping like habitat's measures (reset, then one update per step).

    Args:
      positions: (T, 2) agent xy, row 0 at reset and row t after step t, m.
      stop_called: bool, the last step (row T-1) was STOP; False for a timeout.
      dtg_per_step: (T,) DistanceToGoal at each row (row 0 is d0), m.
      success_distance: m.
    Returns:
      dict of python floats: success, spl, soft_spl, distance_to_goal, path_length, num_steps.
    """
    positions = np.asarray(positions, np.float64)
    d0 = float(dtg_per_step[0])
    agent_distance, prev = 0.0, positions[0]
    success = spl = soft_spl = 0.0
    for t in range(1, len(positions)):
        # habitat updates Success first, then SPL and SoftSPL read it
        dtg = float(dtg_per_step[t])
        is_stop = bool(stop_called) and t == len(positions) - 1
        success = 1.0 if (is_stop and dtg < success_distance) else 0.0
        agent_distance += float(np.linalg.norm(positions[t] - prev))
        prev = positions[t]
        if np.isfinite(d0) and d0 > 0.0:
            ratio = d0 / max(d0, agent_distance)
            spl = success * ratio
            soft_spl = max(0.0, 1.0 - dtg / d0) * ratio
    return dict(success=success, spl=spl, soft_spl=soft_spl,
                distance_to_goal=float(dtg_per_step[-1]), path_length=agent_distance,
                num_steps=float(len(positions) - 1))


def paper_success_np(stop_called, pos, obj_aabb, goal_mask, visible, radius=1.0) -> float:
    """NumPy reference of ``paper_success``."""
    if not stop_called:
        return 0.0
    for o in range(len(obj_aabb)):
        x0, y0, _, x1, y1, _ = obj_aabb[o]
        dx = max(x0 - pos[0], pos[0] - x1, 0.0)
        dy = max(y0 - pos[1], pos[1] - y1, 0.0)
        if goal_mask[o] and visible[o] and np.hypot(dx, dy) <= radius:
            return 1.0
    return 0.0
