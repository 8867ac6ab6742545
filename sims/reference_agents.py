"""Reference agents that read the simulator's ground truth: the floor and ceiling an ObjectNav
benchmark's results are read against.

- ``gt_path_action``: a shortest-path follower (the part habitat's ShortestPathFollower plays)
  on the episode's DistanceToGoal field, then STOP once within the success distance. It checks
  the episodes, their view points and the metrics: its success rate should be about 1 and its
  SPL close to 1 (it takes 30 deg turns and 0.25 m steps, not the geodesic's straight lines).
  The episode loop's ``gt_semantics`` takes it once a goal instance has been in view.
- ``random_action``: a uniformly random habitat action (STOP included), the floor.

Both are pure functions of one episode (vmap outside), written with the simulator's action
set (``sims.world``).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from sims.navgrid import distance_at
from sims.world import (FORWARD_STEP, MOVE_FORWARD, STOP, TURN_ANGLE, TURN_LEFT, TURN_RIGHT,
                        collides)

# the headings one or more turns reach, relative to the current yaw: 0, +30, ..., +180, ..., -30
_TURNS = int(round(2 * np.pi / TURN_ANGLE))


def gt_path_action(model, goal_field, grid_origin, res: float, pose, success_distance: float,
                   collide=collides):
    """The next action of a greedy follower of the goal's geodesic distance field.

    STOP where the DistanceToGoal at the agent is within ``success_distance``; otherwise of
    the ``_TURNS`` headings the turns reach, the one whose forward step the physics allows and
    lands where the field is lowest: MOVE_FORWARD if that is the current heading, else the turn
    toward it (left for up to 180 deg, right beyond). The grid calls a cell free where the
    agent's capsule at its centre touches nothing, and geodesic paths run along the edge of the
    free cells, so a step toward the field's descent alone would graze walls between centres:
    each heading's step is probed as ``sims.world.step_pose`` probes it.

    Args:
      model: the episode's mjx.Model (``sims.world``).
      goal_field: (Hg, Wg) float32 DistanceToGoal field, m.  grid_origin: (2,) m.  res: m.
      pose: (3,) [x, y, yaw] (m, m, rad).  success_distance: m.
      collide: the collision test ``step_pose`` uses.
    Returns:
      () int32 habitat action.
    """
    here = distance_at(goal_field, pose[:2], grid_origin, res)
    yaws = pose[2] + TURN_ANGLE * jnp.arange(_TURNS)
    headings = jnp.stack([jnp.cos(yaws), jnp.sin(yaws), jnp.zeros_like(yaws)], -1)
    poses = jnp.concatenate([pose[None, :2], jnp.zeros((1, 1))], -1)  # (1, 3) with z = 0
    ahead = poses + FORWARD_STEP * headings
    probes = jnp.concatenate([ahead, poses + 0.5 * FORWARD_STEP * headings])  # as step_pose
    hit = jax.vmap(collide, in_axes=(None, 0))(model, probes).reshape(2, _TURNS).any(0)
    value = jax.vmap(lambda xy: distance_at(goal_field, xy, grid_origin, res))(ahead[:, :2])
    value = jnp.where(hit, jnp.inf, value)
    best = jnp.argmin(value)
    turn = jnp.where(best <= _TURNS // 2, TURN_LEFT, TURN_RIGHT)
    move = jnp.where(best == 0, MOVE_FORWARD, turn)
    return jnp.where(here <= success_distance, STOP, move).astype(jnp.int32)


def random_action(key):
    """() int32 uniform over STOP, MOVE_FORWARD, TURN_LEFT and TURN_RIGHT."""
    return jax.random.randint(key, (), 0, 4, jnp.int32)
