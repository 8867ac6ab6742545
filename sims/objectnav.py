"""The ObjectNav environment for one episode: reset, observe, step, metrics (brax / gymnax style).

State in, state out; batching, slot streaming and auto-reset are the caller's (vmap outside):

  env = ObjectNav(split="hm3d-like", width=160, height=120)
  episodes = env.episodes(64, seed=0)                     # leaves with a leading axis 64
  state = jax.vmap(env.reset)(episodes, keys)
  step = jax.jit(jax.vmap(env.step))
  while not state.done.all():
      obs = jax.vmap(env.observe)(state)                  # rgb, depth, T_wc, K, goal
      state = step(state, my_actions(obs))
  rows = jax.vmap(env.metrics)(state)                     # success, spl, soft_spl, ...

Actions are habitat's (int32): 0 STOP, 1 MOVE_FORWARD (0.25 m), 2 TURN_LEFT, 3 TURN_RIGHT (30
deg). STOP or the step limit ends an episode; an ended episode stays as it was. Metrics follow
habitat-lab's definitions (``sims.metrics``). The state holds the frame at its pose, so that
``observe`` renders nothing and ``step`` renders once, after the move.

An ``Observation`` holds what a robot's sensors give (RGB, z-depth, the camera pose and
intrinsics, the pose from GPS + compass, the goal) and, in ``sim``, what only a simulator has
(instance ids, the episode's ground truth, this step's noise keys): the simulated perception
(``SimulatedPerception``: segmenter and VLM stand-ins) reads it; an agent for a real robot
must not. ``oracle_action`` is the ground-truth shortest-path follower's next action.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import sparse_batch
from sims import episodes as ep_lib
from sims import metrics as nav_metrics
from sims import objectnav_episodes, reference_agents
from sims import world as sim_world
from sims.navgrid import distance_at
from sims.perception import EpisodeTruth, SimSegmenter, SimVLM, perception_params
from sims.render import Camera, Frame, camera_pose, intrinsics, render, visible_instances
from sims import bvh
from sims.bvh import BVHScenes, render_bvh
from sims.splits import load_split
from sims.trirender import MAX_TRIANGLES, TriMesh, render_mesh
from sims.vlm_kinds import VLM_KINDS

STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = (sim_world.STOP, sim_world.MOVE_FORWARD,
                                             sim_world.TURN_LEFT, sim_world.TURN_RIGHT)
NUM_ACTIONS = 4
GRID_RES = 0.1  # m per cell of the DistanceToGoal field (``sims.navgrid``'s resolution)
# a mesh scene up to this many triangles renders with the brute-force caster (``scene_mesh``)
BRUTE_FORCE_TRIANGLES = MAX_TRIANGLES


@struct.dataclass
class Episode:
    """One episode (or a batch, with leading axes): its ground truth and start pose (3,)
    [x m, y m, yaw rad]."""

    truth: EpisodeTruth
    start: jax.Array


@struct.dataclass
class SimView:
    """What only the simulator knows about a frame (simulated sensors and services read it).

    Attributes:
      inst: (H, W) int32 instance id per pixel (``House.box_inst``), 0 for structure or miss.
      truth: the episode's ground truth.
      keys: (3, 2) PRNG keys of this frame's simulated VLM, segmenter and presence answers.
    """

    inst: jax.Array
    truth: EpisodeTruth
    keys: jax.Array


@struct.dataclass
class Observation:
    """One frame as a robot gives it, plus the simulator's view of it.

    Attributes:
      rgb: (H, W, 3) uint8.  depth: (H, W) float32 z-depth, m, 0 where nothing is hit.
      T_wc: (4, 4) float32 camera-to-world (OpenCV camera axes, z-up world, m).
      K: (3, 3) float32 pinhole intrinsics, pixels.
      pose: (3,) float32 [x m, y m, yaw rad] (habitat's GPS + compass; a robot's odometry).
      goal: () int32 goal category (index into ``sims.house.CATEGORIES``).
      t: () int32 actions taken so far.
      sim: ``SimView`` (not for an agent meant for a real robot).
    """

    rgb: jax.Array
    depth: jax.Array
    T_wc: jax.Array
    K: jax.Array
    pose: jax.Array
    goal: jax.Array
    t: jax.Array
    sim: SimView


@struct.dataclass
class EnvState:
    """One episode's state.

    Attributes:
      episode: the Episode.  frame: the Frame at ``pose`` (rendered by reset / step).
      pose: (3,) [x, y, yaw] (m, m, rad).  t: () int32 actions taken.
      done: () bool STOP called or the step limit reached.
      metrics: habitat metric accumulators (``sims.metrics.NavMetrics``).
      paper_success: () bool STOP within 1 m of a visible goal instance (the paper's variant).
      collisions: () int32 blocked forward steps.
      goal_seen: () bool a pixel of a goal instance has been in view.
      key: PRNG key of the simulated perception's noise (advanced every step).
    """

    episode: Episode
    frame: Frame
    pose: jax.Array
    t: jax.Array
    done: jax.Array
    metrics: nav_metrics.NavMetrics
    paper_success: jax.Array
    collisions: jax.Array
    goal_seen: jax.Array
    key: jax.Array


def look(truth: EpisodeTruth, pose, cam: Camera) -> tuple[Frame, jax.Array]:
    """(frame, T_wc (4, 4)) of the camera at ``pose`` (3,): the house's boxes, or a mesh
    scene's triangles where ``truth.mesh`` is set (a TriMesh for the brute-force caster, a
    one-scene ``sims.bvh.BVHScenes`` for the BVH caster: ``scene_mesh``)."""
    with jax.named_scope("render"):
        if truth.mesh is None:
            frame = render(truth.house, pose, cam)
        elif isinstance(truth.mesh, BVHScenes):
            scene = jnp.int32(0) if truth.scene is None else truth.scene
            frame = render_bvh(truth.mesh, scene, pose, cam)
        else:
            frame = render_mesh(truth.mesh, pose, cam)
    return frame, camera_pose(pose, cam)


def scene_mesh(mesh: TriMesh, textures: tuple | None = None) -> TriMesh | BVHScenes:
    """A mesh scene's triangles as the loop renders them: the brute-force caster's TriMesh
    while it holds them (up to ``BRUTE_FORCE_TRIANGLES``; on the CPU it was the faster up to
    there, BENCHMARKS.md), the BVH caster's hierarchy beyond, and always for a textured scene
    (``MeshScene.textures``: only the BVH caster samples textures)."""
    if textures is None and int(np.asarray(mesh.valid).sum()) <= BRUTE_FORCE_TRIANGLES:
        return mesh
    return scenes_mesh([(mesh, textures)])


def scenes_mesh(scenes) -> BVHScenes:
    """Several mesh scenes' triangles, ``[(TriMesh, textures or None), ...]``, in one BVH
    caster's hierarchy: an episode in scene s (``EpisodeTruth.scene``) sees scene s only."""
    parts = []
    for mesh, textures in scenes:
        if textures is None:
            parts.append(mesh)
            continue
        keep = np.asarray(mesh.valid, bool)
        uv, tex, images = textures
        parts.append((*(np.asarray(a)[keep] for a in (mesh.tri, mesh.inst, mesh.rgb, uv, tex)),
                      images))
    return bvh.build(parts)


def goals_in_view(truth: EpisodeTruth, inst) -> tuple[jax.Array, jax.Array]:
    """(visible (O,) bool instances with a pixel in ``inst``, goals (O,) bool the goal's
    instances)."""
    house = truth.house
    return (visible_instances(inst, house.obj_valid.shape[0]), truth.goal_mask & house.obj_valid)


def house_model(world: sim_world.World, truth: EpisodeTruth):
    """The episode's mjx.Model: the world's template with the house's boxes."""
    return world.model.tree_replace(world.house_fields(truth.house))


def advance(model, truth: EpisodeTruth, pose, metrics: nav_metrics.NavMetrics, action,
            visible, goals, grid_res: float = GRID_RES):
    """One habitat action from ``pose`` seen as ``visible``: (new pose (3,), blocked () bool,
    metrics after it, paper success () float32 of a STOP here)."""
    stop = action == STOP
    with jax.named_scope("physics"):
        new_pose, blocked = sim_world.step_pose(model, pose, action)
    with jax.named_scope("metrics"):
        dtg = distance_at(truth.goal_field, new_pose[:2], truth.grid_origin, grid_res)
        metrics = nav_metrics.update(metrics, new_pose[:2], dtg, stop)
        paper = nav_metrics.paper_success(stop, pose[:2], truth.house.obj_aabb, goals, visible)
    return new_pose, blocked, metrics, paper


def perception_keys(key) -> tuple[jax.Array, jax.Array]:
    """(the state's next key, (3, 2) keys of this frame's VLM, segmenter and presence answers)."""
    keys = jax.random.split(key, 4)
    return keys[0], keys[1:]


@dataclasses.dataclass(frozen=True)
class SimulatedPerception:
    """The simulated segmenter and VLM answering for an ``Observation`` (``sims.perception``);
    how good each is comes from the episode's ``PerceptionParams``.

    Each method is for one episode (vmap outside) and reads ``obs.sim``.
    """

    vlm: SimVLM = SimVLM()
    segmenter: SimSegmenter = SimSegmenter()

    def frontier_probs(self, obs: Observation, pos, valid):
        """(K,) float32 the VLM's probability that each frontier (pos (K, 3) m, valid (K,))
        leads to the goal; 0.5 on invalid slots."""
        s = obs.sim
        return self.vlm.frontier_probs(s.keys[0], s.truth, obs.pose[:2], pos, valid, s.inst)

    def target_masks(self, obs: Observation):
        """(H, W) int32 the segmenter's masks of the goal (0 none, m > 0 mask m)."""
        return self.segmenter(obs.sim.keys[1], obs.sim.truth, obs.sim.inst)

    def presence(self, obs: Observation):
        """() float32 the VLM's probability that the goal is in view (target verification)."""
        s = obs.sim
        return self.vlm.presence(s.keys[2], s.truth, s.inst, obs.depth)


@dataclasses.dataclass(frozen=True)
class ObjectNav:
    """ObjectNav on a procedural split.

    Attributes:
      split: ``sims/splits`` name ("hm3d-like", "mp3d-like", "ovon-like:val_unseen", ...).
      width, height: sensor resolution, pixels.  hfov_deg: horizontal field of view.
      max_steps: habitat's step limit (500).
      success_distance: m from a goal view point; None: the split's (HM3D 0.1, OVON 0.25).
      vlm: which simulated VLM ``perception`` answers with (``sims.vlm_kinds.VLM_KINDS``).
      perception: ((field, value), ...) overrides of ``sims.perception.PerceptionParams``.
      goal_context: the share of goals with a relation ("plant in the bathroom").
      sparse_min_batch: under vmap over at least this many episodes, ``step`` moves and
        renders only the running ones (``sparse_batch.cond``); below it, every one.
    """

    split: str = "hm3d-like"
    width: int = 160
    height: int = 120
    hfov_deg: float = 79.0
    max_steps: int = 500
    success_distance: float | None = None
    vlm: str = "semantic"
    perception: tuple = ()
    goal_context: float = 0.0
    sparse_min_batch: int = 32

    def __post_init__(self):
        load_split(self.split)  # ValueError naming the known splits
        if self.vlm not in VLM_KINDS:
            raise ValueError(f"unknown simulated VLM {self.vlm!r}: expected one of "
                             f"{', '.join(VLM_KINDS)}")
        if self.width < 8 or self.height < 8 or self.max_steps < 1:
            raise ValueError("width and height must be >= 8 pixels and max_steps >= 1")
        perception_params(**dict(self.perception))  # ValueError on a bad field or value

    @property
    def camera(self) -> Camera:
        return Camera(width=self.width, height=self.height, hfov_deg=self.hfov_deg)

    @property
    def goal_distance(self) -> float:
        """The success distance in use, m."""
        return (load_split(self.split).success_distance if self.success_distance is None
                else self.success_distance)

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(Hg, Wg) cells of the split's navigation grid (0.1 m), which holds any of its
        houses."""
        return tuple(load_split(self.split).layout.nav.shape)

    @functools.cached_property
    def world(self) -> sim_world.World:
        """The physics template of the split's capacities (built on first use, which may be
        inside a traced function: its arrays must be concrete)."""
        with jax.ensure_compile_time_eval():
            return sim_world.World(load_split(self.split).layout.spec)

    @functools.cached_property
    def simulated_perception(self) -> SimulatedPerception:
        """The segmenter and VLM stand-ins for this env's observations."""
        return SimulatedPerception(vlm=SimVLM(split=self.split))

    def _selection(self, count: int, seed: int):
        return objectnav_episodes.select(self.split, seed, count, (),
                                         ep_lib.EpisodeConfig(context=self.goal_context))

    def episodes(self, count: int, seed: int = 0) -> Episode:
        """The split's first ``count`` feasible episodes for ``seed`` (the ones ``ofjax run
        --split SPLIT --episodes COUNT --seed SEED`` runs), NumPy leaves with a leading axis
        ``count``."""
        truth, start, _ = objectnav_episodes.episode_inputs(*self._selection(count, seed)[:2])
        p = perception_params(**dict(self.perception))
        truth = truth.replace(
            vlm_kind=np.full(count, VLM_KINDS.index(self.vlm), np.int32),
            perception=jax.tree.map(lambda v: np.full(count, v), p))
        return Episode(truth=truth, start=start.astype(np.float32))

    def episode_info(self, count: int, seed: int = 0) -> list[dict]:
        """Host-side facts of ``episodes(count, seed)``, one dict each: episode_id, scene_id,
        object_category, goal_text, relation, geodesic_distance (m)."""
        return objectnav_episodes.episode_inputs(*self._selection(count, seed)[:2])[2]

    def reset(self, episode: Episode, key) -> EnvState:
        """The episode at its start pose, its first frame rendered."""
        truth, pose = episode.truth, jnp.asarray(episode.start, jnp.float32)
        d0 = distance_at(truth.goal_field, pose[:2], truth.grid_origin, GRID_RES)
        frame, _ = look(truth, pose, self.camera)
        return EnvState(
            episode=episode, frame=frame, pose=pose, t=jnp.int32(0), done=jnp.bool_(False),
            metrics=nav_metrics.init(pose[:2], d0), paper_success=jnp.bool_(False),
            collisions=jnp.int32(0), goal_seen=self._goal_seen(truth, frame, jnp.bool_(False)),
            key=jnp.asarray(key))

    def observe(self, state: EnvState) -> Observation:
        """The frame at the state's pose (nothing is rendered here)."""
        _, keys = perception_keys(state.key)
        return Observation(
            rgb=state.frame.rgb, depth=state.frame.depth,
            T_wc=camera_pose(state.pose, self.camera), K=jnp.asarray(intrinsics(self.camera)),
            pose=state.pose, goal=state.episode.truth.goal, t=state.t,
            sim=SimView(inst=state.frame.inst, truth=state.episode.truth, keys=keys))

    def step(self, state: EnvState, action) -> EnvState:
        """One habitat action (int32); an ended episode is returned as it is."""
        return sparse_batch.cond(~state.done, self._step, state, jnp.asarray(action, jnp.int32),
                                 otherwise=state, min_batch=self.sparse_min_batch, levels=1)

    def _step(self, state: EnvState, action) -> EnvState:
        truth = state.episode.truth
        visible, goals = goals_in_view(truth, state.frame.inst)
        pose, blocked, metrics, paper = advance(house_model(self.world, truth), truth,
                                                state.pose, state.metrics, action, visible,
                                                goals)
        frame, _ = look(truth, pose, self.camera)
        t = state.t + 1
        key, _ = perception_keys(state.key)
        return state.replace(
            frame=frame, pose=pose, t=t, done=(action == STOP) | (t >= self.max_steps),
            metrics=metrics, paper_success=jnp.asarray(paper, bool),
            collisions=state.collisions + blocked.astype(jnp.int32),
            goal_seen=self._goal_seen(truth, frame, state.goal_seen), key=key)

    @staticmethod
    def _goal_seen(truth: EpisodeTruth, frame: Frame, before):
        visible, goals = goals_in_view(truth, frame.inst)
        return before | jnp.any(visible & goals)

    def metrics(self, state: EnvState) -> dict:
        """The episode's results row (each a () float32 / int32 / bool): habitat's success,
        spl, soft_spl, distance_to_goal (m), path_length (m), num_steps, and paper_success,
        called_stop, collisions, goal_seen."""
        out = nav_metrics.finalize(state.metrics, self.goal_distance)
        out.update(paper_success=state.paper_success.astype(jnp.float32),
                   called_stop=state.metrics.called_stop, collisions=state.collisions,
                   goal_seen=state.goal_seen)
        return out

    def oracle_action(self, state: EnvState):
        """() int32 the next action of the shortest-path follower to the nearest goal view
        point (``sims.reference_agents.gt_path_action``), STOP once within the success
        distance."""
        truth = state.episode.truth
        return reference_agents.gt_path_action(house_model(self.world, truth), truth.goal_field,
                                               truth.grid_origin, GRID_RES, state.pose,
                                               self.goal_distance)
