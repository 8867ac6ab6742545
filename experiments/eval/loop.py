"""The whole OpenFrontier episode loop as one compiled program.

Physics (MJX), sensors, detection every keyframe, simulated VLM and segmenter answers, the
frontier manager, the point-goal controller and habitat metrics all run inside `lax.scan` on the
device; the host only launches chunks of steps and sees finished episodes. Written for ONE
episode and vmapped over episodes (and, if wanted, over a grid of manager parameters).

Keyframes (detection + set-of-marks query) come every `ManagerParams.keyframe_interval` steps
(the paper's prediction interval, 6) and also whenever the agent has just turned to face an
emergency rotation frontier: such a frontier exists only to look in a new direction, which is
worthless without a detection there.
Under vmap a plain per-episode `cond` becomes a `select` that computes both branches for every
episode. The loop's sparse steps use ``sparse_batch.cond`` instead, whose batching rule runs the
branch on the episodes that take it only: detection on this step's keyframe episodes (FrontierNet
is the costliest part of a learned-detector step), and everything on the unfinished episodes (a
batch runs until its longest episode ends, most of its episodes finished long before; a run
streaming episodes through the slots has such a tail once, at its end).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from flax import struct

import sparse_batch
from sims.perception import EpisodeTruth, SimSegmenter, SimVLM
from experiments.eval.methods import DRIVERS
from ofjax import agent as ofa
from ofjax.frontiers import Frontiers
from ofjax.manager import ManagerParams
from policies import mapping_planner as planner
from policies import pointnav_controller
from robot import step as nav_step
from sims import metrics as nav_metrics
from sims import objectnav, reference_agents
from sims.navgrid import distance_at
from sims.render import Camera, Frame, intrinsics

STOP = 0
CONTROLLERS = nav_step.CONTROLLERS


@struct.dataclass
class LoopParams:
    """The traced inputs every episode step reads besides its own state.

    Attributes:
      manager: frontier-manager thresholds (a sweep gives each episode its own: vmap axis 0).
      controller: the pointnav controller's network params (shared by all episodes); None for
        the map-based controller.
      frontiers: FrontierNet variables of the learned frontier detector (shared by all
        episodes); None for the geometric detector.
    """

    manager: ManagerParams
    controller: object = None
    frontiers: object = None


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static settings of the episode loop (shapes, loop lengths, backends).

    Attributes:
      camera: sensor settings (resolution, HFOV, range).
      agent: OpenFrontier agent settings (keyframe interval = the paper's 6 steps; the
        frontier detector, whose learned weights come in ``LoopParams.frontiers``).
      controller: "map" (``policies.mapping_planner``) or "pointnav" (the learned policy,
        ``policies.pointnav_controller``; its weights come in ``LoopParams.controller``).
      planner, pointnav: the two controllers' settings.
      vlm, segmenter: simulated backends.
      max_steps: habitat's episode step limit (500).
      success_distance: habitat ObjectNav success distance (0.1 m).
      grid_res: m per cell of the DistanceToGoal field.
      chunk_steps: steps per compiled chunk (the host's progress granularity, and when a
        finished episode's slot takes the next episode: ``batches.sim_stream``).
      sparse_min_batch: under vmap over at least this many episodes, detect on the keyframe
        episodes only and skip finished episodes (``sparse_batch.cond``); smaller batches
        compute every step of every episode and keep what is needed (the same results from a
        smaller program; beyond any batch: the benchmarks' reference path).
      sparse_levels, sparse_ratio: the block sizes the skipping of finished episodes chooses
        from (the batch, 1/ratio of it, ...: ``sparse_batch.tiers``; keyframe detection runs
        in groups instead, ``detect_group``). Episodes end over hundreds of steps with ~10%
        running to the step limit; halving blocks keep a step's cost within 2x of its running
        episodes' down to 1/4 of the batch (blocks of 1/8: up to 8x), at one more copy of a
        step in the compiled program per level (measured in BENCHMARKS.md's log).
      sparse_group: > 0: the skipping of finished episodes runs the running ones this many
        at a time in a loop instead (``sparse_batch.cond``'s ``group``): one copy of a step in
        the program, whatever the batch (the block sizes above: one copy per size).
      detect_group: keyframe frames the geometric detector takes at once under vmap
        (``robot.step.detect``).
    """

    camera: Camera = Camera()
    agent: ofa.AgentConfig = ofa.AgentConfig()
    controller: str = "map"
    planner: planner.PlannerConfig = planner.PlannerConfig()
    pointnav: pointnav_controller.ControllerConfig = pointnav_controller.ControllerConfig()
    vlm: SimVLM = SimVLM()
    segmenter: SimSegmenter = SimSegmenter()
    max_steps: int = 500
    success_distance: float = 0.1
    grid_res: float = 0.1
    chunk_steps: int = 50
    sparse_min_batch: int = 32
    sparse_levels: int = 3
    sparse_ratio: int = 2
    sparse_group: int = 0
    detect_group: int = nav_step.DETECT_GROUP

    def __post_init__(self):
        if self.controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {self.controller!r}: expected one of "
                             f"{', '.join(CONTROLLERS)}")
        side = self.pointnav.policy.input_size
        if self.controller == "pointnav" and min(self.camera.width, self.camera.height) < side:
            raise ValueError(f"the pointnav controller's network takes {side}x{side} depth; the "
                             f"camera's {self.camera.width}x{self.camera.height} is smaller")

    @property
    def nav(self) -> nav_step.NavConfig:
        """The method's and its controller's settings."""
        return nav_step.NavConfig(agent=self.agent, controller=self.controller,
                                  planner=self.planner, pointnav=self.pointnav)

    @property
    def num_chunks(self) -> int:
        return -(-self.max_steps // self.chunk_steps)


@struct.dataclass
class EpisodeState:
    """One episode's loop state.

    Attributes:
      pose: (3,) agent [x, y, yaw] (m, m, rad).
      t: () int32 actions taken.
      done: () bool episode over (STOP called or step limit).
      agent: the OpenFrontier agent state.
      ctrl: the point-goal controller's state (PlannerState or ControllerState).
      arrived, unreachable: () bool flags of the controller's last step.
      metrics: habitat metric accumulators.
      paper_success: () bool STOP within 1 m of a visible goal instance (paper's variant).
      collisions: () int32 blocked forward steps.
      sweeps: () int32 the map controller's relaxation sweeps so far (its cost; 0 for the
        pointnav controller).
      goal_seen: () bool an instance of the goal has been in view (a pixel of it in a frame):
        from then on the ``gt_semantics`` reference agent drives to the goal.
      key: PRNG key of the episode's simulated-backend noise.
    """

    pose: jax.Array
    t: jax.Array
    done: jax.Array
    agent: ofa.AgentState
    ctrl: planner.PlannerState | pointnav_controller.ControllerState
    arrived: jax.Array
    unreachable: jax.Array
    metrics: nav_metrics.NavMetrics
    paper_success: jax.Array
    collisions: jax.Array
    sweeps: jax.Array
    goal_seen: jax.Array
    key: jax.Array


def reset(truth: EpisodeTruth, start_pose, key, cfg: LoopConfig) -> EpisodeState:
    """Initial state of one episode starting at ``start_pose`` (3,)."""
    d0 = distance_at(truth.goal_field, start_pose[:2], truth.grid_origin, cfg.grid_res)
    nav = nav_step.init(start_pose, cfg.nav)
    return EpisodeState(
        pose=start_pose.astype(jnp.float32), t=jnp.int32(0), done=jnp.bool_(False),
        agent=nav.agent, ctrl=nav.ctrl, arrived=nav.arrived, unreachable=nav.unreachable,
        metrics=nav_metrics.init(start_pose[:2], d0), paper_success=jnp.bool_(False),
        collisions=jnp.int32(0), sweeps=jnp.int32(0), goal_seen=jnp.bool_(False), key=key)


@struct.dataclass
class Observation:
    """What one step sees before anyone is asked anything.

    Attributes:
      frame: the rendered RGB-D-instance frame.
      T_wc: (4, 4) camera pose.  keyframe: () bool detect-and-ask step.
      frontiers: this step's frontier proposals (used on keyframes).
      presence_wanted: () bool this step verifies a target (the presence question is read).
    """

    frame: Frame
    T_wc: jax.Array
    keyframe: jax.Array
    frontiers: Frontiers
    presence_wanted: jax.Array


def _sparse(cfg: LoopConfig) -> dict:
    return dict(min_batch=cfg.sparse_min_batch, levels=cfg.sparse_levels, ratio=cfg.sparse_ratio,
                group=cfg.sparse_group)


def observe(truth: EpisodeTruth, s: EpisodeState, params: LoopParams,
            cfg: LoopConfig) -> Observation:
    """Render, detect on keyframes, and decide which questions this step asks. A finished
    episode observes nothing (all zeros: no keyframe, no question)."""
    frame, T_wc, keyframe, wanted = sparse_batch.cond(
        ~s.done, functools.partial(_look, cfg=cfg), truth, s, params, **_sparse(cfg))
    # Outside the cond over running episodes above (a finished one has no keyframe), so that
    # the program holds one copy of the detector, not one per block size of that cond.
    K = jnp.asarray(intrinsics(cfg.camera))
    fr = nav_step.detect(keyframe, frame.rgb, frame.depth, T_wc, K, s.agent, params.manager,
                         params.frontiers, cfg.agent, cfg.sparse_min_batch, cfg.detect_group)
    return Observation(frame=frame, T_wc=T_wc, keyframe=keyframe, frontiers=fr,
                       presence_wanted=wanted)


def _look(truth: EpisodeTruth, s: EpisodeState, params: LoopParams,
          cfg: LoopConfig):
    """A running episode's (frame, T_wc, keyframe, presence wanted): ``observe`` before
    detection."""
    mp = params.manager
    cam = cfg.camera
    # The named scopes label the compiled ops: experiments/bench/profile_loop.py groups time by them.
    frame, T_wc = objectnav.look(truth, s.pose, cam)
    keyframe, wanted = nav_step.asks(s.agent, T_wc, s.t, s.arrived, s.unreachable, mp)
    return frame, T_wc, keyframe, wanted


def act(model, truth: EpisodeTruth, s: EpisodeState, obs: Observation, proposals: Frontiers,
        probs, merge, labels, presence, key, params: LoopParams,
        cfg: LoopConfig) -> EpisodeState:
    """Think, move and score after the answers are in. A finished episode stays as it is.

    Args:
      proposals, probs, merge: frontiers (K slots) with their VLM probabilities (K,), merged into
        the manager iff ``merge`` (the keyframe's own, or an older keyframe's whose answer has
        just arrived).
      labels: (H, W) int32 target masks.  presence: () VLM presence probability.
      key: the episode's PRNG key after this step.
    """
    # Under vmap the finished episodes of a batch (most of them, late in a batch) do no work.
    return sparse_batch.cond(~s.done, functools.partial(_act, cfg=cfg), model, truth, s, obs,
                             proposals, probs, merge, labels, presence, key, params,
                             otherwise=s, **_sparse(cfg))


def _act(model, truth: EpisodeTruth, s: EpisodeState, obs: Observation, proposals: Frontiers,
         probs, merge, labels, presence, key, params: LoopParams,
         cfg: LoopConfig) -> EpisodeState:
    K = jnp.asarray(intrinsics(cfg.camera))
    frame, T_wc = obs.frame, obs.T_wc
    # the pointnav controller samples from a stream of its own, leaving the simulated
    # backends' draws as they were; a batch under sparse_min_batch steps its finished
    # episodes too (results dropped): the map controller relaxes no field for them
    agent_state, ctrl, action, info = nav_step.decide(
        s.agent, s.ctrl, s.arrived, s.unreachable, s.pose, frame.depth, T_wc, K, proposals,
        probs, merge, labels, presence, params.manager, cfg.nav, params.controller,
        jax.random.fold_in(key, 7), live=~s.done)
    visible, goals = objectnav.goals_in_view(truth, frame.inst)
    goal_seen = s.goal_seen | jnp.any(visible & goals)
    with jax.named_scope("reference"):
        # gt_path always, gt_semantics once a goal instance has been in view (the method's
        # agent explores until then); controllers never return STOP, so STOP is the driver's.
        # Only where a reference agent drives: a batch of methods alone skips it.
        driver = truth.driver
        ref = sparse_batch.cond(driver != DRIVERS.index("agent"),
                                functools.partial(_reference_action, cfg=cfg), model, truth,
                                s.pose, key, min_batch=cfg.sparse_min_batch, levels=1)
        own = (driver == DRIVERS.index("agent")) | (
            (driver == DRIVERS.index("gt_semantics")) & ~goal_seen)
        action = jnp.where(own, action, ref)
    stop = action == STOP
    pose, blocked, metrics, paper = objectnav.advance(model, truth, s.pose, s.metrics, action,
                                                      visible, goals, cfg.grid_res)
    t = s.t + 1
    new = EpisodeState(
        pose=pose, t=t, done=stop | (t >= cfg.max_steps), agent=agent_state, ctrl=ctrl,
        arrived=info["arrived"], unreachable=info["unreachable"], metrics=metrics,
        paper_success=jnp.asarray(paper, bool),
        collisions=s.collisions + blocked.astype(jnp.int32),
        sweeps=s.sweeps + info["iters"], goal_seen=goal_seen, key=key)
    return new


def _reference_action(model, truth: EpisodeTruth, pose, key, cfg: LoopConfig):
    """The action of the reference agent ``truth.driver`` names (``sims.reference_agents``):
    random for random_actions, else the shortest path's."""
    shortest = reference_agents.gt_path_action(model, truth.goal_field, truth.grid_origin,
                                               cfg.grid_res, pose, cfg.success_distance)
    return jnp.where(truth.driver == DRIVERS.index("random_actions"),
                     reference_agents.random_action(jax.random.fold_in(key, 11)), shortest)


def step(model, truth: EpisodeTruth, s: EpisodeState, params: LoopParams,
         cfg: LoopConfig) -> EpisodeState:
    """One agent step with the simulated backends: observe, ask, think, act, score."""
    with jax.named_scope("observe"):
        obs = observe(truth, s, params, cfg)
    key, k_vlm, k_seg, k_pres = jax.random.split(s.key, 4)
    fr = obs.frontiers
    with jax.named_scope("vlm_segmenter"):
        probs = cfg.vlm.frontier_probs(k_vlm, truth, s.pose[:2], fr.pos, fr.valid,
                                        obs.frame.inst)
        labels = cfg.segmenter(k_seg, truth, obs.frame.inst)
        presence = cfg.vlm.presence(k_pres, truth, obs.frame.inst, obs.frame.depth)
    with jax.named_scope("act"):
        return act(model, truth, s, obs, fr, probs, obs.keyframe, labels, presence, key,
                   params, cfg)


def run_chunk(model, truth: EpisodeTruth, s: EpisodeState, params: LoopParams,
              cfg: LoopConfig):
    """``cfg.chunk_steps`` steps of one episode; returns (state, poses (chunk_steps, 3))."""
    def one(s, _):
        s = step(model, truth, s, params, cfg)
        return s, s.pose

    return jax.lax.scan(one, s, None, length=cfg.chunk_steps)


# Every EpisodeTruth field has a leading episode axis except a mesh scene's TriMesh: all
# episodes of a scene share it, so it is passed once (unmapped) instead of once per episode.
TRUTH_AXES = EpisodeTruth(house=0, goal_field=0, grid_origin=0, goal=0, goal_mask=0,
                          goal_room=0, vlm_kind=0, driver=0, perception=0,
                          mesh=None, scene=0)


def batched(model_axes, cfg: LoopConfig, params_axis=None):
    """jit(vmap) of reset and run_chunk over episodes.

    Args:
      model_axes: in_axes pytree of the batched mjx.Model (from ``World.batched_model``).
      params_axis: None to share the manager's params across episodes, 0 for one set per
        episode (LoopParams.manager); the networks' weights are always shared.
    Returns:
      (reset_fn(truth, start_pose, key), chunk_fn(model, truth, state, params)).
    """
    reset_fn = jax.jit(jax.vmap(lambda tr, p, k: reset(tr, p, k, cfg),
                                in_axes=(TRUTH_AXES, 0, 0)))
    chunk_fn = jax.jit(jax.vmap(lambda m, tr, s, pa: run_chunk(m, tr, s, pa, cfg),
                                in_axes=(model_axes, TRUTH_AXES, 0, params_axes(params_axis))))
    return reset_fn, chunk_fn


def params_axes(manager_axis=None) -> LoopParams:
    """vmap in_axes of LoopParams over episodes."""
    return LoopParams(manager=manager_axis, controller=None, frontiers=None)


def finalize(s: EpisodeState, cfg: LoopConfig) -> dict:
    """Per-episode habitat metrics and loop counters (vmap over episodes)."""
    out = nav_metrics.finalize(s.metrics, cfg.success_distance)
    m = s.agent.manager
    out.update(
        paper_success=s.paper_success.astype(jnp.float32), called_stop=s.metrics.called_stop,
        has_target=m.has_target, failure=m.failure, collisions=s.collisions,
        planner_sweeps=s.sweeps,
        vlm_queries=s.agent.som_queries + m.vlm_presence_queries)
    return out
