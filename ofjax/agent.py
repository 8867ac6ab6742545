"""The OpenFrontier agent for one episode: perception, VLM answers and the frontier manager.

The agent is split at the two places where a VLM is asked something, so that the caller decides
how the asking happens (a simulated backend inside one compiled loop, or an asynchronous server):

  frontiers = perceive(obs, state, cfg, params)            # every keyframe (6 steps)
  probs     = VLM(set-of-marks image of frontiers, goal)   # caller
  masks     = segmenter(rgb, goal)                          # caller
  presence  = VLM(rgb, goal)                                # caller (used only when verifying)
  state     = update(state, obs, frontiers, probs, masks, presence, controller flags, ...)
  goal      = goal(state, pose) -> point-goal controller

Only RGB-D, the camera pose T_wc and the intrinsics K come in, as on a robot. The frontier
detector is either geometric (``ofjax.frontiers``: depth edges against the floor) or learned
(``ofjax.learned_frontiers``: FrontierNet, whose variables the caller passes to ``perceive``);
both give the same fixed-shape ``Frontiers``, so nothing after ``perceive`` knows which ran.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from ofjax import learned_frontiers
from ofjax import manager as mgr
from ofjax.camera import yaw_of
from ofjax.frontiernet import FrontierNetConfig
from ofjax.frontiers import FrontierConfig, Frontiers, detect
from ofjax.targets import mask_centroids

DETECTORS = ("geometric", "learned")


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Static agent settings.

    Attributes:
      frontiers: the frontier detector, "geometric" or "learned" (FrontierNet).
      frontier: geometric detector settings (K = 11 slots).
      frontiernet: the network's settings (from its weights folder's config.json): input size,
        encoder, decoding.
      learned: the learned detector's post-processing (K = 11 slots).
      manager: frontier / cleared / object slot capacities.
      max_masks: M, target masks per frame from the segmenter.
      min_mask_pixels: smaller masks are ignored (too few depth points for a centroid).
    """

    frontiers: str = "geometric"
    frontier: FrontierConfig = FrontierConfig()
    frontiernet: FrontierNetConfig = FrontierNetConfig()
    learned: learned_frontiers.LearnedFrontierConfig = learned_frontiers.LearnedFrontierConfig()
    manager: mgr.ManagerConfig = mgr.ManagerConfig()
    max_masks: int = 4
    min_mask_pixels: int = 4

    def __post_init__(self):
        if self.frontiers not in DETECTORS:
            raise ValueError(f"unknown frontier detector {self.frontiers!r}: expected one of "
                             f"{', '.join(DETECTORS)}")


@struct.dataclass
class AgentState:
    """Attributes: manager (ManagerState); som_queries () int32 set-of-marks queries asked."""

    manager: mgr.ManagerState
    som_queries: jax.Array


def init(cfg: AgentConfig) -> AgentState:
    return AgentState(manager=mgr.init_state(cfg.manager), som_queries=jnp.int32(0))


def robot_pose(T_wc):
    """(3,) [x, y, yaw] of the robot under a level camera at T_wc."""
    return jnp.stack([T_wc[0, 3], T_wc[1, 3], yaw_of(T_wc)])


def perceive(rgb, depth, T_wc, K, state: AgentState, cfg: AgentConfig,
             params: mgr.ManagerParams, net=None) -> Frontiers:
    """Visual frontiers of a keyframe, filtered with the current (possibly relaxed) g_min.

    Args:
      rgb: (H, W, 3) uint8.  depth: (H, W) z-depth, m (0 = no return).
      T_wc: (4, 4) camera-to-world.  K: (3, 3) intrinsics.
      net: FrontierNet variables {"params", "batch_stats"} (``frontiernet_convert.load_params``)
        for ``cfg.frontiers == "learned"``, a traced argument; unused by the geometric detector.
    Returns:
      Frontiers with K slots, pix in the frame's pixels. Under vmap over episodes the network
      runs on the batch of frames, at most ``cfg.learned.network_frames`` at once.
    """
    # Both detectors filter with the manager's threshold, so its relaxation works on either.
    g_min = params.g_min * state.manager.g_min_scale
    if cfg.frontiers == "geometric":
        return detect(rgb, depth, T_wc, K, cfg.frontier, g_min)
    if net is None:
        raise ValueError("the learned frontier detector needs the FrontierNet variables (net)")
    fr = learned_frontiers.detect(net, rgb[None], depth[None], T_wc[None], K, cfg.frontiernet,
                                  cfg.learned, g_min)
    return jax.tree.map(lambda x: x[0], fr)


def update(state: AgentState, T_wc, K, depth, frontiers: Frontiers, probs, keyframe,
           labels, presence_p, arrived, unreachable, cfg: AgentConfig,
           params: mgr.ManagerParams):
    """One agent step of Algorithm 1 after the observation at T_wc.

    Args:
      frontiers, probs: this step's proposals and their VLM probabilities (K,) (ignored unless
        ``keyframe``).
      labels: (H, W) int32 target mask labels from the segmenter (0 = none).
      presence_p: () VLM presence probability on the current view (used only when verifying).
      arrived, unreachable: () bool flags of the controller's last step.
    Returns:
      (state, ok): ok is False when no frontier could be selected this step.
    """
    obj_pos, obj_valid = mask_centroids(labels, depth, T_wc, K, cfg.max_masks,
                                        cfg.min_mask_pixels)
    keyframe = jnp.asarray(keyframe, bool)
    inputs = mgr.StepInputs(
        robot_pose=robot_pose(T_wc), keyframe=keyframe, prop_pos=frontiers.pos,
        prop_heading=frontiers.heading, prop_gain=frontiers.gain, prop_prob=probs,
        prop_valid=frontiers.valid & keyframe, obj_pos=obj_pos, obj_valid=obj_valid,
        presence_p=presence_p, arrived=arrived, unreachable=unreachable)
    live = ~state.manager.done
    m, ok = mgr.manager_step(state.manager, inputs, params)
    asked = live & keyframe & frontiers.valid.any()
    return AgentState(manager=m, som_queries=state.som_queries + asked.astype(jnp.int32)), ok


def goal(state: AgentState, T_wc):
    """The controller's goal: (goal_xy (2,), goal_yaw (), use_yaw ()) — see manager.goal."""
    return mgr.goal(state.manager, robot_pose(T_wc))


def wants_keyframe(state: AgentState, T_wc, t, params: mgr.ManagerParams):
    """() bool: detect and ask the VLM now: every ``params.keyframe_interval`` steps (step t,
    the paper's prediction interval), and when the robot has turned to face an emergency
    rotation frontier."""
    return ((t % params.keyframe_interval) == 0) | mgr.facing_rotation(state.manager,
                                                                     robot_pose(T_wc), params)


def wants_presence(state: AgentState, T_wc, arrived, unreachable, params: mgr.ManagerParams):
    """() bool: this step's ``update`` verifies a target hypothesis, so it reads presence_p (the
    presence question needs asking only then)."""
    return mgr.wants_presence(state.manager, robot_pose(T_wc), arrived, unreachable, params)


def wants_stop(state: AgentState):
    """() bool: the manager finished (target reached within r_goal, or no frontiers left)."""
    return state.manager.done
