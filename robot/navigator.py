"""OpenFrontier on one real robot: frames in, a goal pose and an action out, one frame at a time.

``Navigator.step(rgb, depth, T_wc, K, goal)`` runs the batched method's per-episode functions
for a single robot, stepped by the host: ``ofjax.agent`` (frontier detection, the frontier
manager, targets) and ``policies.mapping_planner`` (the map-based controller), with the VLM's
questions asked through an ``ofjax.serving.VLMQueue`` between the two compiled halves of the
step, as ``experiments/eval/vlm_loop.py`` does for a batch:

  observe (jit): keyframe?, frontiers, presence wanted?
  host: set-of-marks query (keyframes with frontiers), presence query (when verifying)
  decide (jit): manager update, goal, controller -> action

Both halves are compiled once, on the first frame: every later frame has the same shapes (a
frame of another size is rejected). With ``wait_for_answers`` the robot waits for each
keyframe's answer (lockstep: the decisions are a function of the frames and the answers);
without it the keyframe's query goes out, the robot goes on under its current frontiers and the
proposals are merged with their probabilities at the first frame after the answer arrived.
Presence questions are always waited for: the manager decides on the frame it asks.

Conventions are DESIGN.md's: T_wc (4, 4) maps OpenCV camera-frame points to a z-up world in
metres, the camera level; K (3, 3) pinhole intrinsics; depth is z-depth in metres, 0 for no
return. Target masks come from a segmenter on the robot (``labels``, optional): without one
the manager only explores and never confirms a target.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ofjax import agent as ofa
from ofjax import manager as mgr
from ofjax.answers import UNSEEN_PROB, parse_frontier, parse_presence, presence_schema
from ofjax.prompts import DEFAULT_PROMPTS, PromptSet, presence_prompt
from ofjax.serving.query import Query
from ofjax.serving.queue import VLMQueue
from ofjax.som import encode_jpeg
from ofjax.vlm import frontier_request, slot_probabilities
from policies import mapping_planner as planner
from robot import step as nav_step

STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3
ACTION_NAMES = ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")


@dataclasses.dataclass(frozen=True)
class NavigatorConfig:
    """Static settings of the on-robot navigator.

    Attributes:
      agent: the method's settings (detector, manager capacities, keyframe interval = 6).
      planner: the map-based controller's settings (its grid is centred on the first frame).
      wait_for_answers: True: wait for each keyframe's VLM answer before deciding (lockstep);
        False: go on under the current frontiers and merge the answer when it has arrived.
      forward_m, turn_rad: habitat's action sizes (0.25 m, 30 deg), for the velocity target.
      step_seconds: s one action should take; velocity = action size / step_seconds.
    """

    agent: ofa.AgentConfig = ofa.AgentConfig()
    planner: planner.PlannerConfig = planner.PlannerConfig()
    wait_for_answers: bool = True
    forward_m: float = 0.25
    turn_rad: float = math.radians(30.0)
    step_seconds: float = 1.0

    @property
    def nav(self) -> nav_step.NavConfig:
        """The method's step settings (the map-based controller)."""
        return nav_step.NavConfig(agent=self.agent, planner=self.planner)

    def __post_init__(self):
        if self.step_seconds <= 0:
            raise ValueError(f"step_seconds must be > 0, got {self.step_seconds}")


@dataclasses.dataclass(frozen=True)
class Decision:
    """What the navigator decided after one frame.

    Attributes:
      t: frame index since the goal was set.
      action: habitat action id (STOP 0, MOVE_FORWARD 1, TURN_LEFT 2, TURN_RIGHT 3).
      goal: (x, y, yaw) the controller's goal in the world frame (m, m, rad); yaw is the
        heading to face there when ``use_yaw``, else the heading from the robot to the goal.
      use_yaw: whether the goal's yaw matters (a frontier's view direction).
      velocity: (v m/s forward, omega rad/s counter-clockwise) doing ``action`` in
        ``step_seconds``.
      keyframe: frontiers were detected and the set-of-marks question was due.
      frontier_query, presence_query: which questions were asked at this frame.
      stop: the manager finished (target reached, or nothing left to explore).
    """

    t: int
    action: int
    goal: tuple[float, float, float]
    use_yaw: bool
    velocity: tuple[float, float]
    keyframe: bool
    frontier_query: bool
    presence_query: bool
    stop: bool

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["action_name"] = ACTION_NAMES[self.action]
        return d


def _observe(state: nav_step.NavState, rgb, depth, T_wc, K, params, cfg: NavigatorConfig):
    """(keyframe () bool, frontiers, presence wanted () bool) of one frame."""
    keyframe, wanted = nav_step.asks(state.agent, T_wc, state.t, state.arrived,
                                     state.unreachable, params)
    fr = ofa.perceive(rgb, depth, T_wc, K, state.agent, cfg.agent, params)
    return keyframe, fr, wanted


def _decide(state: nav_step.NavState, depth, T_wc, K, proposals, probs, merge, labels,
            presence, params, cfg: NavigatorConfig):
    """(state, action () int32, goal_xy (2,), goal_yaw (), use_yaw (), stop ()) of one frame."""
    pose = ofa.robot_pose(T_wc)
    agent, ctrl, action, out = nav_step.decide(
        state.agent, state.ctrl, state.arrived, state.unreachable, pose, depth, T_wc, K,
        proposals, probs, merge, labels, presence, params, cfg.nav)
    # Without a goal yaw, report the heading the robot drives along: toward the goal point.
    goal_xy = out["goal_xy"]
    toward = jnp.arctan2(goal_xy[1] - pose[1], goal_xy[0] - pose[0])
    new = nav_step.NavState(agent=agent, ctrl=ctrl, arrived=out["arrived"],
                            unreachable=out["unreachable"], t=state.t + 1)
    return (new, action, goal_xy, jnp.where(out["use_yaw"], out["goal_yaw"], toward),
            out["use_yaw"], out["stop"])


@functools.lru_cache(maxsize=None)
def programs(cfg: NavigatorConfig):
    """The jitted (observe, decide) halves for ``cfg``; navigators of one config (a robot's
    successive goals, repeated replays) share them, so each compiles once per process."""
    return (jax.jit(lambda s, rgb, d, T, K, pa: _observe(s, rgb, d, T, K, pa, cfg)),
            jax.jit(lambda *a: _decide(*a, cfg)))


def check_frame(rgb, depth, T_wc, K, goal) -> tuple:
    """The frame as (rgb uint8 (H, W, 3), depth float32 (H, W), T_wc f32 (4, 4), K f32 (3, 3)),
    or ValueError saying what is wrong. Non-finite depth (a sensor's no-return NaN / inf) reads
    as 0, the method's no return; a non-finite pose or intrinsics is an error."""
    rgb, depth = np.asarray(rgb), np.asarray(depth)
    T_wc, K = np.asarray(T_wc, np.float64), np.asarray(K, np.float64)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"depth must be (H, W) = {rgb.shape[:2]} like rgb, got {depth.shape}")
    if T_wc.shape != (4, 4):
        raise ValueError(f"T_wc must be (4, 4), got {T_wc.shape}")
    if not np.isfinite(T_wc).all():
        raise ValueError("T_wc has non-finite entries")
    if not np.allclose(T_wc[3], [0, 0, 0, 1]) or not np.allclose(
            T_wc[:3, :3].T @ T_wc[:3, :3], np.eye(3), atol=1e-3):
        raise ValueError("T_wc must be a rigid transform: a rotation, a translation and a last "
                         "row (0, 0, 0, 1)")
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError("K must be finite with fx, fy > 0")
    if not isinstance(goal, str) or not goal.strip():
        raise ValueError(f"goal must be a non-empty string, got {goal!r}")
    depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    return rgb, depth, T_wc.astype(np.float32), K.astype(np.float32)


class Navigator:
    """One robot's OpenFrontier episode, stepped by the host one frame at a time.

    Args:
      queue: the running ``VLMQueue`` (backend, cache, retries) the questions go through.
      cfg: static settings.  prompts: the prompt set.
      params: manager thresholds (``ofjax.manager.default_params()`` when None).
    """

    def __init__(self, queue: VLMQueue, cfg: NavigatorConfig = NavigatorConfig(),
                 prompts: PromptSet = DEFAULT_PROMPTS, params: mgr.ManagerParams | None = None):
        self.queue, self.cfg, self.prompts = queue, cfg, prompts
        self.device = jax.devices()[0]
        self.params = self._put(mgr.default_params() if params is None else params)
        self.observe_fn, self.decide_fn = programs(cfg)
        self.goal_text: str | None = None
        self.shape: tuple | None = None  # (H, W), fixed by the first frame
        self.state: nav_step.NavState | None = None
        self.pending = None  # (future, request, proposals, frame) of an unanswered keyframe

    def _put(self, tree):
        # Committed device arrays, as every state the halves return: jit keys its executables
        # on committedness too, so host arrays would compile a half a second time.
        return jax.device_put(tree, self.device)

    def reset(self, goal: str, T_wc) -> None:
        """Starts a new search for ``goal`` from the robot's pose at ``T_wc`` (4, 4)."""
        pose = np.asarray(ofa.robot_pose(jnp.asarray(T_wc, jnp.float32)))
        self.state = self._put(nav_step.init(pose, self.cfg.nav))
        self.goal_text, self.pending = goal, None

    def step(self, rgb, depth, T_wc, K, goal: str, labels=None) -> Decision:
        """One frame in, one decision out.

        Args:
          rgb: (H, W, 3) uint8.  depth: (H, W) z-depth, m (0, NaN or inf: no return).
          T_wc: (4, 4) camera-to-world, m.  K: (3, 3) intrinsics, pixels.
          goal: goal text, e.g. "a plant in the bathroom"; a new text starts a new search.
          labels: optional (H, W) int target masks of a segmenter (0 = none, m > 0 mask m).
        """
        rgb, depth, T_wc, K = check_frame(rgb, depth, T_wc, K, goal)
        if self.shape is None:
            self.shape = rgb.shape[:2]
        elif rgb.shape[:2] != self.shape:
            raise ValueError(f"frame is {rgb.shape[:2]}, earlier frames were {self.shape}: the "
                             "compiled step takes one frame size")
        labels = (np.zeros(self.shape, np.int32) if labels is None
                  else np.asarray(labels, np.int32))
        if labels.shape != self.shape:
            raise ValueError(f"labels must be (H, W) = {self.shape}, got {labels.shape}")
        if goal != self.goal_text:
            self.reset(goal, T_wc)
        s = self.state
        frame = self._put((rgb, depth, T_wc, K))
        keyframe, fr, wanted = self.observe_fn(s, *frame, self.params)
        keyframe, wanted = bool(keyframe), bool(wanted)
        fr_np = jax.tree.map(np.asarray, fr)
        ask = keyframe and bool(fr_np.valid.any())
        presence_future = None
        if wanted:
            presence_future = self.queue.submit(Query(
                presence_prompt(goal, self.prompts), (encode_jpeg(rgb),), presence_schema(),
                "presence"))
        k = fr_np.valid.shape[0]
        probs = np.full(k, UNSEEN_PROB, np.float32)
        proposals, merge = fr_np, keyframe
        asked = ask and self.pending is None  # one keyframe query in flight at most
        if asked:
            request = frontier_request(rgb, fr_np.pix, fr_np.valid, goal, self.prompts)
            future = self.queue.submit(Query(request.prompt, request.images, request.schema))
            self.pending = (future, request, fr_np)
        if not self.cfg.wait_for_answers:
            merge = False
        if self.pending is not None and (self.cfg.wait_for_answers or self.pending[0].done()):
            future, request, proposals = self.pending
            self.pending = None
            probs = _frontier_probs(future.result(), request, k)
            merge = True
        presence = 0.0 if presence_future is None else _presence(presence_future.result())
        answers = self._put((proposals, probs, np.bool_(merge), labels, np.float32(presence)))
        out = self.decide_fn(s, *frame[1:], *answers, self.params)
        self.state, action, goal_xy, goal_yaw, use_yaw, stop = out
        action = int(action)
        return Decision(
            t=int(s.t), action=action,
            goal=(float(goal_xy[0]), float(goal_xy[1]), float(goal_yaw)),
            use_yaw=bool(use_yaw), velocity=self.velocity(action), keyframe=keyframe,
            frontier_query=asked, presence_query=wanted, stop=bool(stop))

    def velocity(self, action: int) -> tuple[float, float]:
        """(v m/s, omega rad/s) that carries out ``action`` in ``step_seconds``."""
        c = self.cfg
        v = c.forward_m / c.step_seconds if action == MOVE_FORWARD else 0.0
        w = {TURN_LEFT: c.turn_rad, TURN_RIGHT: -c.turn_rad}.get(action, 0.0) / c.step_seconds
        return (v, w)

    def compiled(self) -> int:
        """Executables both halves hold (2 after any number of frames of one size)."""
        return self.observe_fn._cache_size() + self.decide_fn._cache_size()


def _frontier_probs(result, request, k: int) -> np.ndarray:
    """(K,) probabilities of an answered keyframe; a failed or unreadable answer leaves the
    paper's 0.5 on its frontiers."""
    answer = parse_frontier(result.text if result.ok else "", request.labels)
    return slot_probabilities(answer, request, k)


def _presence(result) -> float:
    # A failed check reads 0.0: it never ends the search.
    return parse_presence(result.text).prob if result.ok else 0.0
