"""OpenFrontier as an agent for one episode: ``init(key, obs)`` and ``act(state, obs) ->
(state, action)``, pure and jittable, on the observations of ``sims.objectnav`` (or any
object with their fields: rgb, depth, T_wc, K, pose, t).

Each ``act`` runs the method's whole step (``robot.step``): detection on keyframes, the
set-of-marks question and the segmenter through ``perception`` (an object with
``frontier_probs(obs, pos, valid)``, ``target_masks(obs)`` and ``presence(obs)``: the env's
``simulated_perception``, or a robot's own models), target verification, the frontier manager
and the point-goal controller. ``ofjax run --agent robot.openfrontier:make_agent`` runs it on
the batched env; ``ofjax run --method openfrontier`` runs the same functions in one fused
program.
"""
from __future__ import annotations

import jax
from flax import struct

from ofjax import agent as ofa
from ofjax import manager as mgr
from policies import mapping_planner as planner
from robot import step as nav_step


@struct.dataclass
class OpenFrontierState:
    """Attributes: nav (``robot.step.NavState``); key: PRNG key of a sampling controller."""

    nav: nav_step.NavState
    key: jax.Array


class OpenFrontierAgent:
    """The method with its controller.

    Args:
      perception: the VLM and segmenter answers (see the module docstring).
      cfg: the method's and controller's settings (``robot.step.NavConfig``).
      params: the manager's thresholds (the paper's, ``ofjax.manager.default_params()``, when
        None).  controller_params: the pointnav policy's weights.  frontier_params:
        FrontierNet's variables (the learned detector).
      sparse_min_batch: under vmap over at least this many episodes, detection runs on the
        keyframe episodes only (``sparse_batch.cond``).
    """

    def __init__(self, perception, cfg: nav_step.NavConfig = nav_step.NavConfig(),
                 params: mgr.ManagerParams | None = None, controller_params=None,
                 frontier_params=None, sparse_min_batch: int = 32):
        self.perception, self.cfg = perception, cfg
        self.params = mgr.default_params() if params is None else params
        self.controller_params, self.frontier_params = controller_params, frontier_params
        self.sparse_min_batch = sparse_min_batch

    def init(self, key, obs) -> OpenFrontierState:
        return OpenFrontierState(nav=nav_step.init(obs.pose, self.cfg), key=key)

    def act(self, state: OpenFrontierState, obs):
        nav, cfg, mp = state.nav, self.cfg, self.params
        keyframe, _ = nav_step.asks(nav.agent, obs.T_wc, obs.t, nav.arrived, nav.unreachable,
                                    mp)
        fr = nav_step.detect(keyframe, obs.rgb, obs.depth, obs.T_wc, obs.K, nav.agent, mp,
                             self.frontier_params, cfg.agent, self.sparse_min_batch)
        probs = self.perception.frontier_probs(obs, fr.pos, fr.valid)
        labels = self.perception.target_masks(obs)
        presence = self.perception.presence(obs)
        key, sub = jax.random.split(state.key)
        agent, ctrl, action, out = nav_step.decide(
            nav.agent, nav.ctrl, nav.arrived, nav.unreachable, obs.pose, obs.depth, obs.T_wc,
            obs.K, fr, probs, keyframe, labels, presence, mp, cfg, self.controller_params, sub)
        nav = nav_step.NavState(agent=agent, ctrl=ctrl, arrived=out["arrived"],
                                unreachable=out["unreachable"], t=nav.t + 1)
        return OpenFrontierState(nav=nav, key=key), action


def make_agent(env) -> OpenFrontierAgent:
    """The method with the paper's parameters and the map-based controller on ``env``'s
    simulated perception (the factory ``ofjax run --agent`` calls): the controller's
    start-centred map spans twice the grid's longer side, as in ``ofjax run``."""
    cells = 2 * max(env.grid_shape)
    return OpenFrontierAgent(env.simulated_perception,
                             nav_step.NavConfig(planner=planner.PlannerConfig(map_size=cells)))
