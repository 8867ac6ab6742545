"""OpenFrontier's step for one episode, written once: what to ask this frame, then (answers in)
the manager's update, the goal and the point-goal controller's action.

Everything that runs the method calls these: the batched episode loop (``experiments.eval.loop``,
which puts them under its vmap-aware conds), the on-robot ``Navigator`` (host-stepped, a VLM
server's answers between the halves) and ``OpenFrontierAgent`` (``init`` / ``act`` on an
observation, for the ObjectNav env and ``ofjax run --agent``):

  keyframe, wanted = asks(nav, T_wc, t, params)             # detect and ask the VLM? verify?
  frontiers        = detect(keyframe, rgb, depth, ...)      # ofjax.agent.perceive on keyframes
  probs, masks, presence = the VLM and the segmenter        # the caller's
  nav, action, out = decide(nav, pose, depth, T_wc, K, frontiers, probs, keyframe, masks,
                            presence, params, cfg)
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

import sparse_batch
from ofjax import agent as ofa
from ofjax import manager as mgr
from policies import mapping_planner as planner
from policies import pointnav_controller

STOP = 0
CONTROLLERS = ("map", "pointnav")
# Keyframe frames the geometric detector takes at once under vmap (``detect``).
DETECT_GROUP = 128


@dataclasses.dataclass(frozen=True)
class NavConfig:
    """Static settings of the method and its controller.

    Attributes:
      agent: detector, manager capacities (``ofjax.agent.AgentConfig``).
      controller: "map" (``policies.mapping_planner``) or "pointnav" (the learned policy,
        ``policies.pointnav_controller``, whose weights come with each call).
      planner, pointnav: the two controllers' settings.
    """

    agent: ofa.AgentConfig = ofa.AgentConfig()
    controller: str = "map"
    planner: planner.PlannerConfig = planner.PlannerConfig()
    pointnav: pointnav_controller.ControllerConfig = pointnav_controller.ControllerConfig()

    def __post_init__(self):
        if self.controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {self.controller!r}: expected one of "
                             f"{', '.join(CONTROLLERS)}")


@struct.dataclass
class NavState:
    """The method's state for one episode.

    Attributes:
      agent: the OpenFrontier agent (frontier manager, targets).
      ctrl: the controller's state (PlannerState or ControllerState).
      arrived, unreachable: () bool flags of the controller's last step.
      t: () int32 frames decided since the start.
    """

    agent: ofa.AgentState
    ctrl: planner.PlannerState | pointnav_controller.ControllerState
    arrived: jax.Array
    unreachable: jax.Array
    t: jax.Array


def init(pose, cfg: NavConfig) -> NavState:
    """The state at the start pose (3,) [x, y, yaw] (the map controller's grid centres on it)."""
    return NavState(
        agent=ofa.init(cfg.agent),
        ctrl=(pointnav_controller.init(cfg.pointnav) if cfg.controller == "pointnav"
              else planner.init(pose, cfg.planner)),
        arrived=jnp.bool_(False), unreachable=jnp.bool_(False), t=jnp.int32(0))


def asks(agent: ofa.AgentState, T_wc, t, arrived, unreachable, params: mgr.ManagerParams):
    """(keyframe () bool: detect and ask the set-of-marks question; wanted () bool: this
    frame's update verifies a target, so it reads the presence answer)."""
    return (ofa.wants_keyframe(agent, T_wc, t, params),
            ofa.wants_presence(agent, T_wc, arrived, unreachable, params))


def detect(keyframe, rgb, depth, T_wc, K, agent: ofa.AgentState, params: mgr.ManagerParams,
           net, cfg: ofa.AgentConfig, min_batch: int, group: int = DETECT_GROUP):
    """``ofjax.agent.perceive``'s frontiers on a keyframe, an empty set otherwise.

    Under vmap over at least ``min_batch`` episodes the detector runs on the keyframes only,
    ``group`` at a time (FrontierNet: the frames its network sees at once). Episodes that
    start together keyframe together, every sixth step all of them, and the steps between
    hold only the few that face an emergency rotation: blocks sized to the batch would mostly
    compute rows that are thrown away, where a loop over groups wastes at most a group's rows
    a step and holds one copy of the detector (the 2,000-episode loop 6.6 s on an H100
    against 7.9 s in blocks of the batch and a quarter of it; BENCHMARKS.md)."""
    if cfg.frontiers == "learned":
        group = cfg.learned.network_frames

    def run(rgb, depth, T_wc, K, agent, params, net):
        return ofa.perceive(rgb, depth, T_wc, K, agent, cfg, params, net)
    with jax.named_scope("detect"):
        return sparse_batch.cond(keyframe, run, rgb, depth, T_wc, K, agent, params, net,
                                 min_batch=min_batch, group=group)


def decide(agent: ofa.AgentState, ctrl, arrived, unreachable, pose, depth, T_wc, K, proposals,
           probs, merge, labels, presence, params: mgr.ManagerParams, cfg: NavConfig,
           controller_params=None, key=None, live=True):
    """The method's decision after one frame's answers are in.

    Args:
      agent, ctrl, arrived, unreachable: the state before this frame.
      pose: (3,) [x, y, yaw] the agent's pose (habitat's GPS + compass; on a robot its
        odometry, ``ofjax.agent.robot_pose(T_wc)``).  depth: (H, W) z-depth, m.
      T_wc: (4, 4) camera-to-world.  K: (3, 3) intrinsics.
      proposals, probs, merge: frontiers with their VLM probabilities (K,), merged iff
        ``merge``.  labels: (H, W) int32 target masks.  presence: () VLM presence probability.
      params: the manager's thresholds.  controller_params: the pointnav policy's weights.
      key: PRNG key of a sampling pointnav controller.  live: False: the map controller
        relaxes nothing (a step whose result is thrown away).
    Returns:
      (agent, ctrl, action () int32, info dict: arrived, unreachable, iters (the map
      controller's relaxation sweeps), goal_xy (2,), goal_yaw (), use_yaw (), stop ()).
    """
    with jax.named_scope("agent"):
        agent, _ = ofa.update(agent, T_wc, K, depth, proposals, probs, merge, labels, presence,
                              arrived, unreachable, cfg.agent, params)
        goal_xy, goal_yaw, use_yaw = ofa.goal(agent, T_wc)
    with jax.named_scope("controller"):
        if cfg.controller == "pointnav":
            ctrl, action, info = pointnav_controller.act(
                controller_params, ctrl, depth, pose, goal_xy, goal_yaw, use_yaw, cfg.pointnav,
                key)
        else:
            ctrl = planner.update_map(ctrl, depth, T_wc, K, pose, cfg.planner)
            ctrl, action, info = planner.act(ctrl, pose, goal_xy, goal_yaw, use_yaw,
                                             cfg.planner, live=live)
    stop = ofa.wants_stop(agent)
    action = jnp.where(stop, STOP, action).astype(jnp.int32)
    out = dict(arrived=info["arrived"], unreachable=info["unreachable"],
               iters=info.get("iters", jnp.int32(0)), goal_xy=goal_xy, goal_yaw=goal_yaw,
               use_yaw=use_yaw, stop=stop)
    return agent, ctrl, action, out
