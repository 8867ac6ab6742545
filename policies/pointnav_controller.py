"""The learned point-goal controller: the PointNav policy (``policies.pointnav``) behind the
same goal interface as the map-based one (``policies.mapping_planner``).

One episode, pure functions; vmap outside. Each step the policy sees the frame's depth and the
goal in polar form from the agent's pose (GPS + compass), with its recurrent state; as VLFM does,
the state is reset when the goal moves by more than ``goal_reset_distance`` (a new frontier is a
new point-goal episode). The policy's STOP means "arrived"; so does being within
``stop_radius`` of the goal. Once arrived, the controller turns to ``goal_yaw`` if asked, then
idles (a look-around turn), exactly as the map-based controller does; the agent, not the
controller, decides when the episode's STOP is called.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from policies import pointnav
from policies.mapping_planner import IDLE_ACTION, steer, wrap_angle

STOP = 0


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Static settings.

    Attributes:
      policy: the network's settings (from its weights folder's config.json).
      goal_reset_distance: m, a goal moved by more than this starts a new recurrent episode
        (VLFM's 0.1 m).
      stop_radius: m, arrived within this of the goal even if the policy keeps going.
      turn_tolerance: rad, half of the 30 deg turn (as the map-based controller).
      sample: draw each action from the policy's distribution (as habitat-baselines evaluates
        a PointNav policy) instead of its argmax (as VLFM drives with it).
    """

    policy: pointnav.PointNavConfig = pointnav.PointNavConfig()
    goal_reset_distance: float = 0.1
    stop_radius: float = 0.25
    turn_tolerance: float = math.radians(15.0)
    sample: bool = False


@struct.dataclass
class ControllerState:
    """hidden: (2 L, H) recurrent state.  prev_action: () int32 action executed last step.
    goal: (2,) goal of the last step, m.  started: () bool a step has been taken."""

    hidden: jnp.ndarray
    prev_action: jnp.ndarray
    goal: jnp.ndarray
    started: jnp.ndarray


def init(cfg: ControllerConfig) -> ControllerState:
    return ControllerState(hidden=pointnav.initial_state(1, cfg.policy)[0],
                           prev_action=jnp.int32(0), goal=jnp.zeros(2, jnp.float32),
                           started=jnp.bool_(False))


def act(weights, state: ControllerState, depth, pose, goal_xy, goal_yaw, use_yaw,
        cfg: ControllerConfig, key=None):
    """One step toward ``goal_xy`` (2,) m, then (if ``use_yaw``) ``goal_yaw`` rad.

    Args:
      weights: the policy's params.  depth: (H, W) z-depth, m (0: no return); H, W at least
        the policy's input size.  pose: (3,) [x, y, yaw].  key: PRNG key of this step's
        draw (``cfg.sample`` only).
    Returns:
      state, action () int32 (never STOP), info dict as ``mapping_planner.act``'s: ``arrived``,
      ``aligned``, ``unreachable`` (always False: a policy cannot prove it), ``policy_stop``.
    """
    pose = jnp.asarray(pose, jnp.float32)
    goal_xy = jnp.asarray(goal_xy, jnp.float32)
    same_goal = jnp.linalg.norm(goal_xy - state.goal) <= cfg.goal_reset_distance
    mask = (state.started & same_goal).astype(jnp.float32)
    logits, _, hidden = pointnav.step(
        weights, pointnav.preprocess_depth(depth, cfg.policy)[None],
        pointnav.pointgoal(pose, goal_xy)[None], state.prev_action[None], mask[None],
        state.hidden[None], cfg.policy)
    if cfg.sample:
        if key is None:
            raise ValueError("ControllerConfig.sample needs a key for each step")
        chosen = jax.random.categorical(key, logits[0]).astype(jnp.int32)
    else:
        chosen = jnp.argmax(logits[0]).astype(jnp.int32)
    policy_stop = chosen == STOP
    arrived = policy_stop | (jnp.linalg.norm(goal_xy - pose[:2]) <= cfg.stop_radius)
    yaw_err = wrap_angle(goal_yaw - pose[2])
    aligned = arrived & (~use_yaw | (jnp.abs(yaw_err) < cfg.turn_tolerance))
    action = jnp.where(arrived, steer(yaw_err, cfg.turn_tolerance), chosen)
    action = jnp.where(aligned, IDLE_ACTION, action).astype(jnp.int32)
    state = ControllerState(hidden=hidden[0], prev_action=action, goal=goal_xy,
                            started=jnp.bool_(True))
    info = dict(arrived=arrived, aligned=aligned, unreachable=jnp.bool_(False),
                policy_stop=policy_stop)
    return state, action, info
