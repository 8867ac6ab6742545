"""`ofjax run`: episodes -> batched compiled loop -> results.jsonl, summary.json, pictures."""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib.metadata
import importlib.resources
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from experiments.eval import distributed, loop, methods, program_cache, report, vlm_loop

from experiments.studies import plots
from experiments.eval.batches import Batches, episode_devices, sim_batch, sim_stream
from sims.perception import (PERCEPTION_DEFAULTS, VLM_KINDS, EpisodeTruth,
                                  PerceptionParams, SimVLM, perception_params)
from experiments.eval.sim_backend import SimulatedBackend, batched_sim_answers
from ofjax import agent as ofa
from ofjax import frontiernet as fnet
from ofjax import frontiernet_convert, learned_frontiers
from ofjax.manager import ManagerParams, default_params
from ofjax.prompts import available_prompt_sets, load_prompt_set
from ofjax.serving.cache import AnswerCache
from ofjax.serving.query import ServiceUnusable
from ofjax.serving.queue import QueueConfig, VLMQueue
from policies import mapping_planner as planner
from policies import pointnav_controller
from policies.pointnav_convert import load_params
from sims import episodes as ep_lib
from sims import habitat_episodes, mesh_scene, navgrid, objectnav, objectnav_episodes, scan
from sims.objectnav_episodes import category_twins, default_perception, episode_inputs
from sims.house import House, empty_house, pad_houses
from sims.splits import load_split
from sims.render import Camera

MAX_BATCH = 1024
# A CPU's step costs about in proportion to its slots, so a wide batch only pays for the slots
# that wait on the longest episodes; the default CPU job's loop took 3.1 s through 2 slots and
# 18.0 s through 16, the same rows (BENCHMARKS.md). Streamed runs on a CPU default to this.
CPU_STREAM_SLOTS = 2
# A run whose episodes fit in one batch skips finished episodes in groups of this share of the
# batch (LoopConfig.sparse_group; RunConfig.loop_config)
SINGLE_BATCH_GROUPS = 4
FAILURE_CODE_NO_FRONTIERS = 1
EXTERNAL_VLMS = ("openai", "hf")  # real models behind ofjax.serving (experiments.eval.vlm_loop)
HF_MODULES = ("torch", "transformers", "PIL")  # what --vlm hf loads (pyproject's hf extra)
DEFAULT_VLM_CACHE = "~/.cache/ofjax/vlm"
# The PointNav policy PPO-trained in these houses (its training run: BENCHMARKS.md), float16 on disk:
# what `--controller pointnav` drives with when no --weights is given.
SHIPPED_POINTNAV = str(importlib.resources.files("policies") / "weights" / "pointnav_mjx")


@dataclasses.dataclass(frozen=True)
class Variant:
    """One way the episodes run, beside the others in the same compiled program: a method
    (``experiments.eval.methods``), the simulated VLM kind answering, and a grid point of manager
    thresholds and perception rates ((field, value) pairs, bare field names: none is in both),
    which wins over the method's own settings."""

    method: str
    vlm: str
    point: tuple = ()

    def params(self, base: ManagerParams) -> ManagerParams:
        return methods.manager_params(self.method, base, **self._section("manager"))

    def perception(self, run: dict) -> PerceptionParams:
        """The run's perception overrides ``run``, then the method's, then the point's."""
        return perception_params(**{**dict(run), **methods.method(self.method).perception,
                                    **self._section("perception")})

    def _section(self, section: str) -> dict:
        return {k: v for k, v in self.point if _section_of(k) == section}

    def tags(self) -> dict:
        """The fields that tell this variant's results.jsonl rows apart."""
        return dict(method=self.method, vlm=self.vlm,
                    point={f"{_section_of(k)}.{k}": v for k, v in self.point})

    @property
    def label(self) -> str:
        return " ".join([self.method, f"vlm={self.vlm}"]
                        + [f"{k}={v:g}" for k, v in self.point])


def _section_of(field: str) -> str:
    """"perception" for a PerceptionParams field, else "manager" (``manager_params`` rejects
    a name that is neither)."""
    return "perception" if field in PERCEPTION_DEFAULTS else "manager"


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One evaluation run (the CLI's flags). Validated on construction (ValueError)."""

    episodes: int = 16
    seed: int = 0
    out: str = "runs/default"
    vlm: tuple = ("oracle",)  # several: the same episodes under each, side by side in one batch
    width: int = 160
    height: int = 120
    split: str = "hm3d-like"
    categories: tuple = ()
    goal_context: float = 0.0  # share of goals with a relation ("plant in the bathroom")
    # each episode whose relation picks some of its category's instances also runs told only
    # the category, scored as the original (objectnav_episodes.category_twins); rows say told
    context_twins: bool = False
    batch: int | None = None
    max_steps: int = 500
    # steps per compiled chunk: how often the host sees the batch (progress, finished rows),
    # and so how long a streamed slot whose episode ended waits for the next one. On an H100,
    # 8,192 episodes through 4,096 slots ran at 40,904 agent-steps/s in 50-step chunks and
    # 39,876 in 10-step ones on one H100 (the step model had predicted 10 faster; each chunk
    # end costs a host round trip and an admission).
    chunk_steps: int = 50
    # a batch's slot takes the run's next episode when its own ends (batches.sim_stream);
    # False: batch after batch, each until its longest episode ends (an external VLM's runs)
    refill: bool = True
    plots: int = 4
    progress: bool = True
    scene: str = ""  # mesh file: run the habitat episodes of episodes_file on it
    scenes_dir: str = ""  # or scans under it: each episode in the scan its scene_id names
    semantics: str = ""  # the scene's annotation file (sims/mesh_scene.py)
    episodes_file: str = ""  # habitat ObjectNav .json.gz
    vlm_url: str = ""  # openai: the server's OpenAI-compatible root, e.g. http://host:8000/v1
    vlm_model: str = ""  # openai: model name; hf: local model directory
    vlm_mode: str = "lockstep"  # or "overlapped" (experiments/eval/vlm_loop.py)
    prompt_set: str = "paper"  # ofjax/prompt_sets/*.json
    vlm_concurrency: int = 64  # queries in flight at once (hf: batch size)
    vlm_cache: str = DEFAULT_VLM_CACHE  # answers shared across runs; "" for none
    vlm_timeout: float = 120.0  # s per query attempt
    vlm_history: int = 0  # past keyframes sent with each frontier query (prompt set paper_history)
    vlm_service: bool = False  # a simulated VLM answers through ofjax.serving (queue, parser)
    vlm_extra_body: str = ""  # openai: a JSON object merged into every request body
    # the run stops (its finished rows kept, --resume goes on) once more than this share of
    # its ended queries failed after retries, counted from this many ended queries on
    vlm_max_failure_share: float = 0.05
    vlm_failure_min_queries: int = vlm_loop.FAILURE_SHARE_MIN_QUERIES
    vlm_cache_gb: float = 1.0  # the answer cache's bound (least recently used answers go)
    controller: str = "map"  # or "pointnav": the learned policy in ``weights``
    weights: str = ""  # pointnav: a weights folder (ofjax pointnav convert / train); "": shipped
    pointnav_sample: bool = False  # pointnav: sampled actions instead of the argmax (VLFM's)
    frontiers: str = "geometric"  # or "learned": FrontierNet in ``frontier_weights``
    frontier_weights: str = ""  # learned: a FrontierNet weights folder (ofjax frontiernet convert)
    # learned: most frames through FrontierNet at once, all episodes of a batch together (its
    # activations, not the batch, set the memory: ~60 MB a frame at 320 x 320)
    network_frames: int = learned_frontiers.LearnedFrontierConfig().network_frames
    network_dtype: str = "float32"  # learned: FrontierNet's computation dtype, or "bfloat16"
    manager: tuple = ()  # (field, value) pairs: ManagerParams thresholds other than the paper's
    # (field, value) pairs: PerceptionParams other than the defaults (docs/PERCEPTION.md)
    perception: tuple = ()
    method: tuple = ("openfrontier",)  # experiments.eval.methods; several run side by side
    # grid points, each (key, value) pairs with keys manager or perception fields, "method"
    # or "vlm": all of
    # them run side by side (x method x vlm where a point leaves those out)
    grid: tuple = ()
    tags: tuple = ()  # (key, value) pairs added to every row's point: a sweep's fixed values
    # "MODULE:FACTORY": a user's own agent on the env instead of a method (experiments.eval.agent_run)
    agent: str = ""

    def __post_init__(self):
        if isinstance(self.vlm, str):  # "oracle" or "semantic,constant", as on the command line
            object.__setattr__(self, "vlm", tuple(self.vlm.split(",")))
        if isinstance(self.manager, dict):
            object.__setattr__(self, "manager", tuple(sorted(self.manager.items())))
        if isinstance(self.perception, dict):
            object.__setattr__(self, "perception", tuple(sorted(self.perception.items())))
        if isinstance(self.method, str):
            object.__setattr__(self, "method", tuple(self.method.split(",")))
        object.__setattr__(self, "grid", tuple(tuple(sorted(dict(p).items())) for p in self.grid))
        object.__setattr__(self, "tags", tuple(sorted(dict(self.tags).items())))
        if not self.method:
            raise ValueError("--method needs at least one method")
        if self.chunk_steps <= 0:
            raise ValueError("run.chunk_steps must be positive")
        if self.network_frames <= 0:
            raise ValueError("run.network_frames must be positive")
        if self.network_dtype not in fnet.DTYPES:
            raise ValueError(f"run.network_dtype must be one of {', '.join(fnet.DTYPES)}")
        for v in self.variants():  # unknown methods and fields, bad rates fail here
            v.params(self.manager_params())
            v.perception(dict(self.perception))
        known = VLM_KINDS + EXTERNAL_VLMS
        bad = [v for v in self.vlm if v not in known] or ([] if self.vlm else [""])
        if bad:
            raise ValueError(f"unknown --vlm {bad[0]!r}; choose from {', '.join(known)}")
        if self.external:
            self._check_external()
        goals = load_split(self.split).goal_categories  # ValueError naming the known splits
        bad = [c for c in self.categories if c not in goals]
        if bad:
            raise ValueError(f"unknown category {bad[0]!r}; goal categories of {self.split} are "
                             f"{', '.join(goals)}")
        if self.episodes <= 0 or self.max_steps <= 0:
            raise ValueError("--episodes and --max-steps must be positive")
        if not 0.0 <= self.goal_context <= 1.0:
            raise ValueError(f"--goal-context {self.goal_context} is not a probability in [0, 1]")
        if self.context_twins and (self.goal_context <= 0 or self.on_scans):
            raise ValueError("--context-twins needs goals with relations: --goal-context above "
                             "0, on a procedural split (not --scene)")
        if self.controller not in loop.CONTROLLERS:
            raise ValueError(f"unknown --controller {self.controller!r}; choose from "
                             f"{', '.join(loop.CONTROLLERS)}")
        if self.controller == "pointnav" and not self.weights:
            object.__setattr__(self, "weights", SHIPPED_POINTNAV)
        if (self.weights or self.pointnav_sample) and self.controller != "pointnav":
            raise ValueError("--weights and --pointnav-sample are the pointnav controller's: "
                             "pass --controller pointnav")
        if self.weights:  # load now: a bad folder or too small a camera fails before compiling
            side = controller_weights(self.weights)[1].input_size
            if min(self.width, self.height) < side:
                raise ValueError(f"the policy in {self.weights} takes {side}x{side} depth; "
                                 f"--resolution {self.width}x{self.height} is smaller")
        if self.frontiers not in ofa.DETECTORS:
            raise ValueError(f"unknown --frontiers {self.frontiers!r}; choose from "
                             f"{', '.join(ofa.DETECTORS)}")
        if (self.frontiers == "learned") != bool(self.frontier_weights):
            raise ValueError("--frontiers learned and --frontier-weights go together")
        if self.frontier_weights:  # load now: a bad folder fails before compiling
            detector_weights(self.frontier_weights)
        if self.scene and self.scenes_dir:
            raise ValueError("--scene or --scenes-dir: one scan, or the scans an episode file "
                             "names under a folder, not both")
        if self.on_scans != bool(self.episodes_file) or (self.semantics and not self.scene):
            raise ValueError("--scene (or --scenes-dir) and --episodes-file go together, and "
                             "--semantics with --scene (without it the scene is a scan in "
                             "HM3D's layout, its NAME.semantic.glb and NAME.semantic.txt beside "
                             "it)")
        if self.agent and (self.method != ("openfrontier",) or self.grid or self.on_scans
                           or len(self.vlm) > 1 or self.external):
            raise ValueError("--agent runs one agent on a split's episodes with one simulated "
                             "VLM: not with --method, a grid, --scene or an external --vlm")

    @property
    def on_scans(self) -> bool:
        """Whether the episodes come from an episode file on mesh scenes (--scene or
        --scenes-dir) instead of procedural houses."""
        return bool(self.scene or self.scenes_dir)

    def manager_params(self) -> ManagerParams:
        """The paper's thresholds with ``manager`` applied (ValueError on an unknown field)."""
        return methods.manager_params("openfrontier", default_params(), **dict(self.manager))

    def variants(self) -> list[Variant]:
        """The ways the episodes run side by side: method x VLM (a method's own, else each of
        ``vlm``) x grid point, in that order, without repeats."""
        out = []
        for point in self.grid or ((),):
            point = dict(point)
            for m in (point.pop("method"),) if "method" in point else self.method:
                own = methods.method(m).vlm
                if own is not None and self.external:
                    raise ValueError(f"method {m} brings its own simulated VLM ({own}); it "
                                     f"cannot run with --vlm {self.vlm[0]}")
                vlms = (own,) if own else (point.pop("vlm"),) if "vlm" in point else self.vlm
                out += [Variant(m, v, tuple(point.items())) for v in vlms]
        return list(dict.fromkeys(out))

    @property
    def external(self) -> bool:
        """The VLM is asked through ofjax.serving: a real model, or a simulated one with
        ``vlm_service``; not inside the compiled loop."""
        return self.vlm[0] in EXTERNAL_VLMS or self.vlm_service

    def _check_external(self) -> None:
        if len(self.vlm) > 1:
            raise ValueError(f"--vlm {self.vlm[0]} runs alone, not beside other backends")
        if self.vlm_service and self.vlm[0] in EXTERNAL_VLMS:
            raise ValueError(f"--vlm-service is for the simulated VLMs; --vlm {self.vlm[0]} is "
                             f"always asked through the service")
        if self.vlm[0] == "openai" and not (self.vlm_url and self.vlm_model):
            raise ValueError("--vlm openai needs --vlm-url and --vlm-model")
        if self.vlm[0] == "hf" and not self.vlm_model:
            raise ValueError("--vlm hf needs --vlm-model (a local model directory)")
        missing = ([m for m in HF_MODULES if importlib.util.find_spec(m) is None]
                   if self.vlm[0] == "hf" else [])
        if missing:
            raise ValueError(f"--vlm hf needs {', '.join(missing)}: pip install 'ofjax[hf]'")
        if self.vlm_mode not in vlm_loop.MODES:
            raise ValueError(f"unknown --vlm-mode {self.vlm_mode!r}; choose from "
                             f"{', '.join(vlm_loop.MODES)}")
        if self.prompt_set not in available_prompt_sets():
            raise ValueError(f"unknown --prompt-set {self.prompt_set!r}; choose from "
                             f"{', '.join(available_prompt_sets())}")
        if self.vlm_history < 0:
            raise ValueError("--vlm-history must be >= 0")
        if self.vlm_history and load_prompt_set(self.prompt_set).history is None:
            raise ValueError(f"--vlm-history needs a prompt set with a history add-on (e.g. "
                             f"paper_history), not {self.prompt_set!r}")
        if self.vlm_concurrency <= 0 or self.vlm_timeout <= 0 or self.vlm_cache_gb <= 0:
            raise ValueError("--vlm-concurrency, --vlm-timeout and --vlm-cache-gb must be "
                             "positive")
        if not 0.0 <= self.vlm_max_failure_share <= 1.0 or self.vlm_failure_min_queries < 1:
            raise ValueError(f"--vlm-max-failure-share {self.vlm_max_failure_share} is not a "
                             f"share in [0, 1], or run.vlm_failure_min_queries "
                             f"{self.vlm_failure_min_queries} is not positive")
        if self.vlm_extra_body:
            self.extra_body()  # ValueError for anything but a JSON object

    def extra_body(self) -> dict:
        """``vlm_extra_body`` parsed: {} when empty; ValueError (one line) unless a JSON
        object."""
        if not self.vlm_extra_body:
            return {}
        try:
            body = json.loads(self.vlm_extra_body)
        except ValueError as e:
            raise ValueError(f"--vlm-extra-body is not JSON ({e}): {self.vlm_extra_body!r}"
                             ) from None
        if not isinstance(body, dict):
            raise ValueError(f"--vlm-extra-body must be a JSON object, e.g. '{{\"top_k\": "
                             f"20}}'; got {self.vlm_extra_body!r}")
        return body

    def loop_config(self, grid_shape: tuple[int, int],
                    episodes: int | None = None) -> loop.LoopConfig:
        """The loop settings for houses whose navigation grid is ``grid_shape`` (Hg, Wg) cells.

        The controller's start-centred map gets twice the grid's longer side, so that it holds
        the whole house from any start (a capacity, not knowledge the agent uses). Success is
        the split's (OVON counts 0.25 m from a view point, HM3D and MP3D 0.1 m).

        ``episodes``: the run's episode count (all variants). A run whose episodes fit in one
        batch steps its running episodes in groups of a quarter of the batch
        (``SINGLE_BATCH_GROUPS``: one copy of a step in the program) instead of the loop's
        three block sizes (a copy each): its wait is mostly compiling or loading the program,
        which this makes smaller (the 2,000-episode run's compile 51.5 -> 33.9 s, its warm
        load 4.1 -> 2.4 s beyond the episodes, on an H100) at a slower loop (6.6 -> 7.5 s;
        BENCHMARKS.md). A run streaming more episodes than slots keeps the three sizes, which
        hold its long tail's cost down."""
        cells = 2 * max(grid_shape)
        pointnav = (pointnav_controller.ControllerConfig(controller_weights(self.weights)[1],
                                                         sample=self.pointnav_sample)
                    if self.weights else pointnav_controller.ControllerConfig())
        agent = (ofa.AgentConfig(frontiers="learned",
                                 frontiernet=detector_weights(self.frontier_weights)[1],
                                 learned=learned_frontiers.LearnedFrontierConfig(
                                     network_frames=self.network_frames,
                                     network_dtype=self.network_dtype))
                 if self.frontier_weights else ofa.AgentConfig())
        sparse = {}
        if episodes is not None and episodes <= batch_size(self, episodes):
            sparse = dict(sparse_group=-(-batch_size(self, episodes) // SINGLE_BATCH_GROUPS))
        return loop.LoopConfig(camera=Camera(width=self.width, height=self.height), agent=agent,
                               controller=self.controller, pointnav=pointnav,
                               planner=planner.PlannerConfig(map_size=cells),
                               vlm=SimVLM(split=self.split), max_steps=self.max_steps,
                               chunk_steps=self.chunk_steps,
                               success_distance=load_split(self.split).success_distance,
                               **sparse)


@functools.lru_cache(maxsize=2)
def controller_weights(path: str):
    """(params, PointNavConfig) of a weights folder, loaded once per process."""
    return load_params(path)


@functools.lru_cache(maxsize=2)
def detector_weights(path: str):
    """(variables, FrontierNetConfig) of a FrontierNet weights folder, loaded once per process.

    Raises ValueError (one line, naming the flag) for a folder that holds no FrontierNet
    weights: no or another network's config.json, no params, or params of another shape."""
    try:
        return frontiernet_convert.load_params(path)
    except (OSError, ValueError) as e:
        raise ValueError(f"--frontier-weights {path}: {e}") from None


def select_episodes(cfg: RunConfig, ep_cfg: ep_lib.EpisodeConfig):
    """``sims.objectnav_episodes.select`` of ``cfg``'s split, seed, episode count and
    categories: (Episodes of the houses drawn, chosen row indices, infeasible count)."""
    return objectnav_episodes.select(cfg.split, cfg.seed, cfg.episodes, cfg.categories, ep_cfg)


def resolve_scene(root: str, scene_id: str) -> str:
    """The mesh file of an episode's ``scene_id`` under ``root``: ``root/scene_id`` as habitat
    joins them, else the longest tail of scene_id's path that exists under root (a file that
    names ``data/scene_datasets/hm3d/val/NAME/ID.basis.glb`` found as ``root/NAME/ID.basis.glb``
    or ``root/ID.basis.glb``). ValueError naming both otherwise."""
    parts = Path(scene_id).parts
    for k in range(len(parts)):
        path = Path(root, *parts[k:])
        if path.is_file():
            return str(path)
    raise ValueError(f"--scenes-dir {root}: no scene file for scene_id {scene_id!r} (tried "
                     f"{Path(root, scene_id)} and the shorter tails of its path)")


def scene_paths(cfg: RunConfig) -> list[tuple[str, str | None]]:
    """(mesh file, the scene_id whose episodes run on it; None: all the file's) of each scene
    a run on scans reads, in the order the episode file first names them."""
    if cfg.scene:
        return [(cfg.scene, None)]
    return [(resolve_scene(cfg.scenes_dir, sid), sid)
            for sid in habitat_episodes.scene_ids(cfg.episodes_file)]


def _padded(field: np.ndarray, shape) -> np.ndarray:
    """A (Hg, Wg) DistanceToGoal field grown to ``shape`` with unreachable (inf) cells, which
    lie beyond the scene's own grid (its origin stays the corner)."""
    out = np.full(shape, np.inf, np.float32)
    out[:field.shape[0], :field.shape[1]] = field
    return out


def _floors(cfg: RunConfig, path: str, sid: str | None, spec: mesh_scene.SceneSpec):
    """[(MeshScene, heights)] of one scene file: with ``--semantics`` the annotated scene, one
    floor (heights None: all its episodes); a scan, one scene per floor that its episodes start
    on (``scan.floor_levels``), each with the habitat heights [lo, hi) of its episodes'
    starts (the midpoints to the floors beside it)."""
    if cfg.semantics:
        return [(mesh_scene.load_mesh_scene(path, cfg.semantics, spec), None)]
    levels, _ = scan.floor_levels(habitat_episodes.start_heights(cfg.episodes_file, sid))
    cuts = np.concatenate([[-np.inf], 0.5 * (levels[1:] + levels[:-1]), [np.inf]])
    scenes = scan.load_scan_floors(path, list(levels), spec)
    return [(scene, (float(cuts[k]), float(cuts[k + 1]))) for k, scene in enumerate(scenes)]


def scene_inputs(cfg: RunConfig):
    """Device inputs of a run on scans: the first ``cfg.episodes`` episodes of the file (scene
    by scene, ``scene_paths``, and floor by floor, ``_floors``, reading no scan past the one
    that completes them) whose category is wanted and whose goal is reachable from the start
    on its floor's navigable grid. Several scenes (or floors of one) share one BVH
    hierarchy (``EpisodeTruth.scene`` picks an episode's) and pad their houses and grids to the
    largest; each floor holds its own copy of its scan's triangles.

    Returns (EpisodeTruth batch, start poses (N, 3), metadata list, excluded count). Raises
    ValueError (naming the file) on a bad scene, annotation or episode file.
    """
    spec = mesh_scene.SceneSpec(max_triangles=None, max_boxes=None, max_objects=None)
    wanted = set(cfg.categories) or set(load_split(cfg.split).goal_categories)
    scenes, files, rows, excluded = [], [], [], 0
    for path, sid in scene_paths(cfg):
        for scene, heights in _floors(cfg, path, sid, spec):
            scene = mesh_scene.trimmed(scene)
            nav = navgrid.navigable(scene.house, mesh_scene.navgrid_config(scene))
            eps = habitat_episodes.load_habitat_episodes(
                cfg.episodes_file, nav, scene.house.bounds[:2], scene_id=sid, heights=heights)
            reachable = np.isfinite(eps.d0)
            excluded += int((~reachable).sum())
            rows += [(len(scenes), i) for i in range(len(eps.d0))
                     if reachable[i] and eps.goal_text[i] in wanted]
            scenes.append(scene)
            files.append(eps)
        if len(rows) >= cfg.episodes:  # the later scenes' scans are not needed
            break
    rows = rows[: cfg.episodes]
    if not rows:
        raise ValueError(f"{cfg.episodes_file}: no reachable episode of the wanted categories")
    which = np.array([s for s, _ in rows], np.int32)
    house = jax.tree.map(lambda a: a[which], pad_houses([s.house for s in scenes]))
    shape = tuple(max(f.goal_field.shape[k + 1] for f in files) for k in (0, 1))
    cat = np.array([files[s].category[i] for s, i in rows], np.int32)
    goal_mask = house.obj_valid & (house.obj_category == cat[:, None])
    mesh = (objectnav.scene_mesh(scenes[0].mesh, scenes[0].textures) if len(scenes) == 1 else
            objectnav.scenes_mesh([(s.mesh, s.textures) for s in scenes]))
    truth = EpisodeTruth(house=house,
                         goal_field=np.stack([_padded(files[s].goal_field[i], shape)
                                              for s, i in rows]),
                         grid_origin=house.bounds[:, :2], goal=cat, goal_mask=goal_mask,
                         goal_room=np.full_like(cat, -1),
                         vlm_kind=np.zeros_like(cat), driver=np.zeros_like(cat),
                         perception=default_perception(len(rows)),
                         # shared by the episodes: loop.TRUTH_AXES
                         mesh=mesh, scene=which if len(scenes) > 1 else None)
    meta = [dict(episode_id=files[s].episode_id[i], scene_id=files[s].scene_id[i],
                 object_category=files[s].goal_text[i], goal_text=files[s].goal_text[i],
                 relation="none", geodesic_distance=float(files[s].d0[i]))
            for s, i in rows]
    start = np.stack([files[s].start_pose[i] for s, i in rows])
    return truth, start, meta, excluded


def external_vlm(cfg: RunConfig) -> tuple:
    """(backend, answer cache or None) of an external-VLM run, ready before any episode: an
    OpenAI-compatible server is asked whether it can answer (``check_server``; what it made the
    backend change is printed). Raises ServiceUnusable (one line) for a server that cannot be
    reached, does not serve the model or refuses the key, or a cache file that is not a store.
    """
    if cfg.vlm_service:  # simulated answers cost nothing: no cache, which would replay noise
        return SimulatedBackend(cfg.vlm[0]), None
    if cfg.vlm[0] == "openai":
        from ofjax.serving.openai_backend import OpenAIBackend, OpenAIConfig, check_server
        backend = OpenAIBackend(OpenAIConfig(cfg.vlm_url, cfg.vlm_model, timeout=cfg.vlm_timeout,
                                             extra_body=cfg.extra_body()))
        for change in check_server(backend):
            print(f"VLM server {cfg.vlm_url}: {change}")
    else:
        from ofjax.serving.hf_backend import HFBackend
        try:
            backend = HFBackend(cfg.vlm_model, max_batch=cfg.vlm_concurrency)
        except OSError as e:  # no such folder, not a saved model: the user's path
            raise ServiceUnusable(f"--vlm hf --vlm-model: {e}") from None
    cache = (AnswerCache(os.path.expanduser(cfg.vlm_cache), int(cfg.vlm_cache_gb * 2 ** 30))
             if cfg.vlm_cache else None)
    return backend, cache


def make_queue(cfg: RunConfig, backend, cache) -> VLMQueue:
    """The VLM queue of an external-VLM run over ``external_vlm(cfg)``: its concurrency."""
    concurrency = 1 if backend.name == "hf" else cfg.vlm_concurrency  # hf: batches instead
    return VLMQueue(backend, QueueConfig(max_concurrency=concurrency, timeout=cfg.vlm_timeout),
                    cache)


def batch_size(cfg: RunConfig, n: int) -> int:
    """Episodes per device batch of a run of ``n`` episodes (all VLM kinds together): --batch,
    else all (at most MAX_BATCH), or on a CPU, where episodes stream through the slots,
    CPU_STREAM_SLOTS."""
    if cfg.batch:
        return min(cfg.batch, n)
    if cfg.refill and not cfg.external and jax.default_backend() == "cpu":
        return min(CPU_STREAM_SLOTS, n)
    return min(MAX_BATCH, n)


def network_weights(cfg: RunConfig) -> tuple:
    """LoopParams' (PointNav params, FrontierNet variables) from ``cfg``'s weight folders, None
    for a network the run does not use."""
    return (controller_weights(cfg.weights)[0] if cfg.weights else None,
            detector_weights(cfg.frontier_weights)[0] if cfg.frontier_weights else None)


def run_batches(truth, start, keys, manager: ManagerParams, cfg: RunConfig, progress: bool,
                on_rows, targets=None, queue=None, todo=None):
    """Runs episodes ``todo`` (indices in run order; default all) on the device
    (``experiments.eval.batches``: sharded over the local devices, one program for all) and hands
    every episode over as it ends, at the end of the chunk of ``cfg.chunk_steps`` steps it ends
    in: ``on_rows(eps, slots, fin, poses, state)`` with eps (k,) the episodes, slots (k,) their
    rows in ``state`` (the whole batch's device state), fin their final metrics (dict of (k,)
    arrays) and poses (k, T' + 1, 3) up to the chunk's end. ``manager``: each episode's
    thresholds (leading axis n, ``with_variants``). Returns (timing rows, compile seconds, the
    compiled program's memory plan per device, the external VLM's stats or None).

    With ``cfg.refill`` the episodes stream through one batch's slots (``batches.sim_stream``),
    one timing row for all; otherwise batch after batch of ``--batch`` consecutive episodes
    (a batch holding any of ``todo`` runs whole; ``on_rows`` may see episodes not in it), a
    timing row each. With ``queue`` (an external-VLM run) every step asks it the loop's
    questions (``experiments.eval.vlm_loop``) about ``targets`` (goal text per episode), batch after
    batch, and an episode is handed over at the end of the step it ends in."""
    lcfg = cfg.loop_config(truth.goal_field.shape[-2:], start.shape[0])
    batches = Batches(truth, start, keys, manager, lcfg, batch_size(cfg, start.shape[0]),
                      network_weights(cfg), external=queue is not None)
    n, bsz = batches.n, batches.size
    todo = np.arange(n) if todo is None else np.asarray(todo, int)
    refill = cfg.refill and queue is None
    groups = ([todo] if refill else
              [np.arange(lo, min(lo + bsz, n)) for lo in sorted(set(todo // bsz * bsz))])
    groups = [g for g in groups if g.size]
    timing, compile_s, stats = [], 0.0, []
    # the first compile takes a minute or more at scale: the bar says what the wait is
    bar = tqdm(total=sum(g.size for g in groups) * cfg.max_steps, unit="step",
               disable=not progress, desc="compiling the episode loop…", smoothing=0.0)
    programs = memory = sim_fn = None
    final = jax.jit(jax.vmap(lambda x: loop.finalize(x, lcfg)))
    ended_count = [0]  # episodes ended in this invocation (the bar's postfix)
    for eps in groups:
        model, tr, s, params = batches.inputs_of(eps[: batches.slots])
        if programs is None:
            t0 = time.perf_counter()
            if queue is None:
                programs, memory = batches.compile(model, tr, s, params)
                if refill:
                    batches.compile_admit(model, tr, s, params)
            else:
                programs = vlm_loop.batched_halves(batches.axes, lcfg)
                vlm_loop.compile_halves(programs, model, tr, s, params)
            compile_s = time.perf_counter() - t0
            bar.set_description("episodes")
        ended_steps, hand_s, agent_steps = [0], [0.0], [0]

        def hand_over(held, slots, state, poses):
            t0 = time.perf_counter()
            ended_count[0] += slots.size
            bar.set_postfix(ended=ended_count[0], refresh=False)
            fin = jax.tree.map(lambda v: np.asarray(v)[slots], final(state))
            agent_steps[0] += int(fin["num_steps"].sum())  # every episode comes here once
            ended_steps[0] += slots.size * cfg.max_steps
            on_rows(held, slots, fin, poses, state)
            hand_s[0] += time.perf_counter() - t0

        shown = [0]  # this group's steps on the bar

        def on_chunk(state, active):
            t = np.minimum(np.asarray(state.t), cfg.max_steps)
            now = ended_steps[0] + int(t[active].sum())
            bar.update(now - shown[0])
            shown[0] = now

        t0 = time.perf_counter()
        row = dict(episodes=int(eps.size), slots=batches.slots)
        if refill:
            row.update(sim_stream(batches, programs, (model, tr, s, params), eps, hand_over,
                                  on_chunk))
        else:
            handed = np.zeros(eps.size, bool)

            def on_step(state, poses, handed=handed, eps=eps):
                ended = np.flatnonzero(np.asarray(state.done)[: eps.size] & ~handed)
                if ended.size:
                    handed[ended] = True
                    hand_over(eps[ended], ended, state,
                              np.concatenate([p[ended] for p in poses], 1))
                spare = np.zeros(batches.slots - eps.size, bool)
                on_chunk(state, np.concatenate([~handed, spare]))

            if queue is None:
                s, path = sim_batch(programs, model, tr, s, params, lcfg, on_step)
            else:
                names = [targets[i] for i in eps] + [targets[eps[-1]]] * (batches.slots - eps.size)
                simulated = queue.backend if isinstance(queue.backend, SimulatedBackend) else None
                service = vlm_loop.ExternalVLM(queue, load_prompt_set(cfg.prompt_set), names,
                                               cfg.vlm_mode, cfg.vlm_history, simulated,
                                               cfg.vlm_max_failure_share,
                                               cfg.vlm_failure_min_queries)
                if simulated is not None and sim_fn is None:
                    sim_fn = batched_sim_answers(lcfg)
                s, path = vlm_loop.run_episodes(model, tr, s, params, *programs, service,
                                                cfg.max_steps, on_step, sim_fn)[:2]
                stats.append(service.stats)
            rest = np.flatnonzero(~handed)  # those the step limit ended
            if rest.size:
                handed[rest] = True
                hand_over(eps[rest], rest, s, path[rest])
            jax.block_until_ready(s)
        loop_s = time.perf_counter() - t0
        bar.update(eps.size * cfg.max_steps - shown[0])
        # loop_seconds includes handing the rows over (the writes): the run's own time
        timing.append(dict(row, loop_seconds=loop_s, write_seconds=hand_s[0],
                           agent_steps=agent_steps[0]))
    bar.close()
    merged = vlm_loop.ServiceStats.merge(stats) if queue is not None else None
    return timing, compile_s, memory, merged


def records(fin, trajs, meta) -> list[dict]:
    """One results.jsonl row per episode. A reference agent's row (``methods.DRIVERS``) reads
    its failure mode from the outcome only: the method's agent stepping beside it decides
    nothing, so its frontiers and targets say nothing of why the episode ended."""
    rows = []
    for i, m in enumerate(meta):
        agent = methods.method(m["method"]).driver == "agent"
        steps = int(fin["num_steps"][i])
        poses = trajs[i][: steps + 1]
        success = bool(fin["success"][i] > 0.5)
        rows.append(dict(
            **m, success=int(success), spl=float(fin["spl"][i]),
            soft_spl=float(fin["soft_spl"][i]),
            distance_to_goal=float(fin["distance_to_goal"][i]),
            path_length=float(fin["path_length"][i]), num_steps=steps,
            paper_success=int(fin["paper_success"][i] > 0.5),
            collisions=int(fin["collisions"][i]), vlm_queries=int(fin["vlm_queries"][i]),
            planner_sweeps=int(fin["planner_sweeps"][i]),
            failure_mode=report.failure_mode(
                success, bool(fin["called_stop"][i]), bool(fin["has_target"][i]) or not agent,
                agent and int(fin["failure"][i]) == FAILURE_CODE_NO_FRONTIERS, poses)))
    return rows


def write_plots(out_dir, truth, episodes, trajs, mgrs, rows):
    """Trajectory pictures of run episodes ``episodes`` (k,), with their poses (k, T' + 1, 3),
    manager states (k, ...) and rows."""
    res = navgrid.NavGridConfig.resolution
    for j, i in enumerate(episodes):
        house = jax.tree.map(lambda v: np.asarray(v[i]), truth.house)
        m = jax.tree.map(lambda v: v[j], mgrs)
        r = rows[j]
        title = (f"episode {r['episode_id']}  {r['scene_id']}  goal: {r['goal_text']}  "
                 f"vlm: {r['vlm']}\n"
                 f"success {r['success']}  SPL {r['spl']:.2f}  steps {r['num_steps']}  "
                 f"({r['failure_mode']})")
        fig = plots.draw_episode(
            house, trajs[j][: r["num_steps"] + 1], np.asarray(truth.goal_mask[i]),
            np.asarray(truth.goal_field[i]) == 0.0, np.asarray(truth.grid_origin[i]), res,
            frontiers=m.pos[m.valid], cleared=m.cleared_pos[m.cleared_valid],
            target=m.target if m.has_target else None, title=title)
        fig.save(os.path.join(out_dir, "trajectories", f"episode_{i:04d}.png"))  # and .svg


def with_variants(truth: EpisodeTruth, start, meta, variants: list[Variant],
                  base: ManagerParams, perception: dict | None = None):
    """The same episodes once per variant (variant-major), for a side-by-side comparison.

    ``perception``: the run's perception overrides ({field: value}), under each variant's own.
    Returns (truth with each variant's VLM kind, driver and perception, start, meta with each
    variant's tags, manager params stacked per episode: NumPy leaves with a leading
    (len(variants) * n) axis)."""
    n = len(meta)
    tile = lambda v: np.concatenate([v] * len(variants))  # noqa: E731
    def per_variant(trees):  # one tree per variant -> leaves (len(variants) * n, ...)
        return jax.tree.map(lambda *x: np.repeat(np.stack(x), n, 0), *trees)

    # an external VLM's episodes carry the oracle's kind: the simulated answers go unused
    kinds = [VLM_KINDS.index(v.vlm) if v.vlm in VLM_KINDS else 0 for v in variants]
    drivers = [methods.DRIVERS.index(methods.method(v.method).driver) for v in variants]
    truth = jax.tree.map(tile, truth.replace(mesh=None, perception=None)).replace(
        mesh=truth.mesh, vlm_kind=np.repeat(kinds, n).astype(np.int32),
        driver=np.repeat(drivers, n).astype(np.int32),
        perception=per_variant([v.perception(perception or {}) for v in variants]))
    meta = [dict(m, **v.tags()) for v in variants for m in meta]
    params = per_variant([jax.tree.map(np.asarray, v.params(base)) for v in variants])
    return truth, tile(start), meta, params


def told_rates(rows: list[dict]) -> dict:
    """{"goal": ..., "category": ...}: episodes, SR and SPL of a --context-twins run's rows
    told the goal and told only its category, on the episodes that have a twin."""
    twinned = {(r["episode_id"], r["scene_id"]) for r in rows if r.get("told") == "category"}
    out = {}
    for how in ("goal", "category"):
        part = [r for r in rows if r.get("told") == how
                and (r["episode_id"], r["scene_id"]) in twinned]
        out[how] = dict(episodes=len(part),
                        success_rate=float(np.mean([r["success"] for r in part])) if part else 0.0,
                        spl=float(np.mean([r["spl"] for r in part])) if part else 0.0)
    return out


def _tagged(row: dict, v: Variant) -> bool:
    return all(row.get(k) == t for k, t in v.tags().items())


class RunFolderError(ValueError):
    """``--out`` does not fit the invocation (one line): a run is there already and --resume is
    not given, there is no run to resume, or the stored run has another config."""


RUN_FILES = ("config.json", "results.jsonl", "summary.json")
# Where a run is written, whether it draws a progress bar, when a failing VLM stops it, how
# much its answer cache keeps and the loop's block sizes (RunConfig.loop_config: the rows do
# not depend on them): free to change on --resume.
UNCHECKED_FIELDS = ("run.out", "run.progress", "run.vlm_max_failure_share",
                    "run.vlm_failure_min_queries", "run.vlm_cache_gb", "loop.sparse_levels",
                    "loop.sparse_ratio", "loop.sparse_group", "loop.detect_group")


def check_out(out: str, resume: bool) -> None:
    """Refuses, before any work, to overwrite a run in ``out`` or to resume where none is."""
    held = [f for f in RUN_FILES if os.path.exists(os.path.join(out, f))]
    if resume and "config.json" not in held:
        raise RunFolderError(f"--resume: {out} holds no run (no config.json)")
    if held and not resume:
        raise RunFolderError(f"{out} already holds a run ({held[0]}); pass --resume to "
                             f"continue it or choose another --out")


def _flat(tree: dict, prefix: str = "") -> dict:
    """Nested dicts as {"a.b.c": leaf}."""
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def check_config(out: str, resolved: dict) -> None:
    """Resuming: RunFolderError unless the stored config.json is ``resolved`` (but for
    ``UNCHECKED_FIELDS``). Read only, so every process of a run can check."""
    with open(os.path.join(out, "config.json")) as f:
        stored = _flat(json.load(f))
    new = _flat(resolved)
    # a run field added since the stored run was made holds its default there
    defaults = _flat(json.loads(json.dumps(dict(run=dataclasses.asdict(RunConfig())),
                                           default=str)))
    differ = [k for k in sorted(set(stored) | set(new))
              if k not in UNCHECKED_FIELDS and stored.get(k, defaults.get(k)) != new.get(k)]
    if differ:
        raise RunFolderError(f"--resume: the run in {out} has another config; differing: "
                             f"{', '.join(differ)}")


def open_results(out: str, resolved: dict, resume: bool) -> None:
    """Starts a run folder: writes config.json (``resolved``, JSON-ready) unless resuming
    (``check_config`` done)."""
    if resume:
        return
    config = os.path.join(out, "config.json")
    os.makedirs(out, exist_ok=True)
    tmp = config + ".tmp"  # renamed into place: a config.json is always whole
    with open(tmp, "w") as f:
        json.dump(resolved, f, indent=1, sort_keys=True)
    os.replace(tmp, config)


def undo_start(out: str, made: list[str], keep_config: bool) -> None:
    """Removes what a start that failed before its first row wrote, so that the same command
    runs again instead of meeting "already holds a run": config.json (unless ``keep_config``:
    a resumed run's) and ``made``, the folders that did not exist before it (trajectories/
    whole, ``out`` itself where nothing else is left in it)."""
    if not keep_config:
        with contextlib.suppress(FileNotFoundError):
            os.remove(os.path.join(out, "config.json"))
    for path in reversed(made):  # trajectories/ first
        if path == out:
            with contextlib.suppress(OSError):  # not empty: other processes' part files
                os.rmdir(out)
        else:
            shutil.rmtree(path, ignore_errors=True)


def environment(external: bool = False) -> dict:
    """What produced a run: the device, package versions, and the git commit of the code
    (None outside a checkout; ``git_dirty``: uncommitted changes to tracked files).
    ``processes``: the processes of the run (``experiments.eval.distributed``); ``devices_used``:
    the devices its episodes ran on, ``episode_devices`` per process (``external``: an
    external-VLM run, on one device)."""
    versions = {}
    for name in ("jax", "jaxlib", "mujoco", "flax", "numpy", "ofjax"):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None

    def git(*args):
        try:
            r = subprocess.run(["git", *args], cwd=os.path.dirname(os.path.abspath(__file__)),
                               capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return r.stdout.strip() if r.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    dirty = git("status", "--porcelain", "--untracked-files=no") if commit else None
    dev = jax.local_devices()[0]
    used = len(episode_devices(external)) * jax.process_count()
    return dict(platform=dev.platform, device=dev.device_kind, device_count=jax.device_count(),
                processes=jax.process_count(), devices_used=used, versions=versions,
                git_commit=commit, git_dirty=None if dirty is None else bool(dirty))


@dataclasses.dataclass(frozen=True)
class RunInputs:
    """A run's episodes once per variant (variant-major, n = variants x episodes).

    Attributes: truth (EpisodeTruth, leading n), start (n, 3) poses, keys (n, 2) PRNG keys
    (episode i draws the same backend noise under every variant), manager (ManagerParams,
    leading n), meta (n row dicts), variants, excluded (infeasible episodes left out)."""

    truth: EpisodeTruth
    start: np.ndarray
    keys: np.ndarray
    manager: ManagerParams
    meta: list
    variants: list
    excluded: int


def prepare(cfg: RunConfig, inputs=None) -> RunInputs:
    """The episodes of ``cfg`` under each of its variants. ``inputs``: ``scene_inputs(cfg)``
    when already loaded."""
    if cfg.on_scans:
        truth, start, meta, excluded = scene_inputs(cfg) if inputs is None else inputs
    else:
        ep_cfg = ep_lib.EpisodeConfig(context=cfg.goal_context)
        chunks, rows, excluded = select_episodes(cfg, ep_cfg)
        truth, start, meta = episode_inputs(chunks, rows)
        if cfg.context_twins:
            twins, twin_start, twin_meta, _ = category_twins(chunks, rows, truth, start, meta)
            truth = jax.tree.map(lambda a, b: np.concatenate([a, b]), truth, twins)
            start = np.concatenate([start, twin_start])
            meta = [dict(m, told="goal") for m in meta] + twin_meta
    n_eps = len(meta)
    variants = cfg.variants()
    truth, start, meta, manager = with_variants(truth, start, meta, variants,
                                                cfg.manager_params(), dict(cfg.perception))
    for i, m in enumerate(meta):  # index: the episode's place in the run (results.jsonl's order)
        m.update(index=i, split=cfg.split, point={**dict(cfg.tags), **m["point"]})
    keys = np.asarray(jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(cfg.seed), i))(
        jnp.arange(len(meta)) % n_eps))
    return RunInputs(truth, start, keys, manager, meta, variants, excluded)


def standin_inputs(cfg: RunConfig) -> RunInputs:
    """Inputs of one episode per variant with the shapes and dtypes ``prepare(cfg)``'s have
    (an empty house of the split's capacities on its navigation grid), made without generating
    any: what a program needs to compile before the episodes exist."""
    layout = load_split(cfg.split).layout
    house = House(**{k: v[None] for k, v in empty_house(layout.spec).items()})
    truth = EpisodeTruth(
        house=house, goal_field=np.zeros((1, *layout.nav.shape), np.float32),
        grid_origin=house.bounds[:, :2], goal=np.zeros(1, np.int32),
        goal_mask=np.zeros((1, layout.spec.max_objects), bool), goal_room=np.full(1, -1, np.int32),
        vlm_kind=np.zeros(1, np.int32), driver=np.zeros(1, np.int32),
        perception=default_perception(1))
    meta = [dict(point={})]
    truth, start, meta, manager = with_variants(truth, np.zeros((1, 3), np.float32), meta,
                                                cfg.variants(), cfg.manager_params(),
                                                dict(cfg.perception))
    keys = np.zeros((len(meta), 2), np.uint32)
    return RunInputs(truth, start, keys, manager, meta, cfg.variants(), 0)


def compile_ahead(cfg: RunConfig) -> threading.Thread | None:
    """Starts compiling the run's episode loop (its chunk and, streaming, its admission
    program) in a thread, from ``standin_inputs``, so that the compile overlaps generating the
    episodes: the run's own compile then takes the programs (``program_cache``'s ``ahead``).
    Returns the thread, or None where the run compiles another way (a mesh scene, an external
    VLM, several devices or processes, the program cache off). A failure here only warns: the
    run then compiles as it would have."""
    if (cfg.on_scans or cfg.external or not program_cache.enabled_by_env()
            or distributed.process()[1] > 1 or len(episode_devices()) > 1):
        return None

    def work():
        try:
            inp = standin_inputs(cfg)
            n = cfg.episodes * len(inp.variants)
            batches = Batches(inp.truth, inp.start, inp.keys, inp.manager,
                              cfg.loop_config(inp.truth.goal_field.shape[-2:], n),
                              batch_size(cfg, n), network_weights(cfg))
            model, tr, s, params = batches.inputs_of(np.arange(1))
            batches.compile(model, tr, s, params, ahead=True)
            if cfg.refill:
                batches.compile_admit(model, tr, s, params, ahead=True)
        except Exception as e:  # noqa: BLE001 - the run's own compile reports real errors
            warnings.warn(f"compiling the episode loop ahead failed ({type(e).__name__}: {e}); "
                          f"it compiles after the episodes instead")

    thread = threading.Thread(target=work, name="ofjax-compile-ahead", daemon=True)
    thread.start()
    return thread


def run(cfg: RunConfig, inputs=None, resume: bool = False) -> dict:
    """Evaluates ``cfg.episodes`` episodes (under each of ``cfg.vlm``) and writes the run
    folder: each episode's trajectory picture and then its results.jsonl row as it ends,
    summary.json from the whole results.jsonl at the end. ``resume``: continue the
    run in ``cfg.out`` (RunFolderError where there is none or its config differs); without it
    a folder holding a run is refused. ``inputs``: ``scene_inputs(cfg)`` when already loaded.
    Returns the summary.

    In a multi-process run (``experiments.eval.distributed``) each process runs its share of the
    batches into its own part file; process 0 writes config.json, merges the parts into
    results.jsonl and writes summary.json, whose dict it returns (the others return None).
    Such a run resumes with the same number of processes (config.json records it)."""
    t_start = time.perf_counter()
    me, nproc = distributed.process()
    if nproc > 1 and cfg.external:
        raise ValueError("a multi-process run asks the simulated VLMs inside the loop only")
    check_out(cfg.out, resume)
    vlm = external_vlm(cfg) if cfg.external else None  # before the run folder is written
    ahead = compile_ahead(cfg)
    if cfg.progress:  # the bar starts with the loop; until then this says what the wait is
        print(f"{cfg.episodes} episodes: generating or reading them"
              + (", compiling the episode loop beside" if ahead is not None else ""),
              file=sys.stderr, flush=True)
    inp = prepare(cfg, inputs)
    prepared_s = time.perf_counter() - t_start
    if ahead is not None:  # what the compile took beyond the episodes counts as compiling
        if ahead.is_alive() and cfg.progress:
            print("compiling the episode loop…", file=sys.stderr, flush=True)
        ahead.join()
    ahead_s = time.perf_counter() - t_start - prepared_s
    truth, start, keys, manager, meta = inp.truth, inp.start, inp.keys, inp.manager, inp.meta
    variants, excluded = inp.variants, inp.excluded
    lcfg = cfg.loop_config(truth.goal_field.shape[-2:], len(meta))
    resolved = dict(run=dataclasses.asdict(cfg), loop=dataclasses.asdict(lcfg),
                    manager_params={k: np.asarray(v).item() for k, v in
                                    dataclasses.asdict(cfg.manager_params()).items()},
                    processes=nproc)
    resolved = json.loads(json.dumps(resolved, default=str))  # as config.json stores it
    bsz = batch_size(cfg, len(meta))
    if resume:
        check_config(cfg.out, resolved)
    distributed.barrier("ofjax-run-checked")  # all have checked --out before config.json is
    # the queue (an HF model loads here) before config.json: its failure leaves no folder
    queue = make_queue(cfg, *vlm) if cfg.external else None
    made = [p for p in (cfg.out, os.path.join(cfg.out, "trajectories")) if not os.path.exists(p)]
    if me == 0:
        open_results(cfg.out, resolved, resume)
    results = os.path.join(cfg.out, "results.jsonl")
    merged = nproc > 1 and resume and os.path.exists(results)  # killed after the merge
    # batch b is process b % nproc's; its rows go to this process's part file
    starts = [] if merged else distributed.owned(range(0, len(meta), bsz), me, nproc)
    if nproc > 1:
        os.makedirs(cfg.out, exist_ok=True)
        results = distributed.part_path(cfg.out, me)
        open(results, "a" if resume else "w").close()  # merge reads every part
    # episodes whose rows an earlier invocation wrote are not run again (a batch-by-batch run
    # runs a batch missing any whole again: the same seed gives the same rows, and appends
    # only those it misses)
    written = set(report.row_indices(report.cut_torn(results))) if resume else set()
    todo = [i for lo in starts for i in range(lo, min(lo + bsz, len(meta))) if i not in written]
    os.makedirs(os.path.join(cfg.out, "trajectories"), exist_ok=True)
    prompt_set = load_prompt_set(cfg.prompt_set).id
    rows_written = [False]

    def on_rows(eps, slots, fin, poses, state):
        new = np.array([i not in written for i in eps], bool)
        eps, slots, poses = eps[new], slots[new], poses[new]
        rows = records(jax.tree.map(lambda v: v[new], fin), poses, [meta[i] for i in eps])
        if queue is not None:
            rows = [dict(r, prompt_set=prompt_set, vlm_model=cfg.vlm_model) for r in rows]
        drawn = np.flatnonzero(eps < cfg.plots)
        if drawn.size:  # pictures first: once an episode's row is on disk, so is its picture
            mgrs = jax.tree.map(lambda v: np.asarray(v)[slots[drawn]], state.agent.manager)
            write_plots(cfg.out, truth, eps[drawn], poses[drawn], mgrs,
                        [rows[j] for j in drawn])
        report.append_jsonl(results, rows)
        rows_written[0] = True

    t_batches = time.perf_counter()
    try:
        timing, compile_s, memory, asked = run_batches(
            truth, start, keys, manager, cfg, cfg.progress, on_rows,
            [m["goal_text"] for m in meta], queue, todo)
    except BaseException:  # a failed or interrupted start must not block the same command
        if not rows_written[0] and me == 0:
            undo_start(cfg.out, made, keep_config=resume)
        raise
    finally:
        queue_metrics = queue.metrics() if queue is not None else None
        if queue is not None:
            queue.close()
    batches_s = time.perf_counter() - t_batches
    done = len(written)
    if nproc > 1:
        if not merged:
            distributed.write_timing(cfg.out, me, timing, compile_s, memory, done)
        distributed.barrier("ofjax-run-done")
        if me != 0:
            print(f"process {me}: {len(todo)} episodes into {cfg.out}")
            return None
        results = os.path.join(cfg.out, "results.jsonl")
        if merged:  # what is left of the part files goes
            distributed.remove_parts(cfg.out, nproc)
            done = len(meta)
        else:
            timing, compile_s, memory, done = distributed.merge(cfg.out, len(meta), nproc)
    else:  # rows land as episodes end; the finished file is in episode order
        with open(results, "rb") as f:
            report.write_in_order(results, f.read().split(b"\n")[:-1], len(meta))
    rows_out = report.read_jsonl(results)
    loop_s = sum(b["loop_seconds"] for b in timing)
    # wall time, steps and rates are this invocation's; resumed_episodes says what it took over
    agent_steps = sum(b["agent_steps"] for b in timing)
    env = environment(queue is not None)
    wall = time.perf_counter() - t_start
    parts = {}
    for v in variants:
        mine = [r for r in rows_out if _tagged(r, v)]
        # a --context-twins run's twins are extra episodes, not the benchmark's: a table apiece
        for how, suffix in (("goal", ""), ("category", report.TOLD_CATEGORY)):
            part = [r for r in mine if r.get("told", "goal") == how]
            if part or not suffix:
                parts[v.label + suffix] = report.summarize(part, wall, agent_steps,
                                                           env["device"], excluded)
    summary = dict(parts[variants[0].label])  # the first variant's, as a one-variant run's
    if len(parts) > 1:
        summary["per_variant"] = parts
    summary["vlm"] = variants[0].vlm
    summary["method"] = variants[0].method
    summary["episodes_total"] = len(rows_out)
    summary["resumed_episodes"] = done
    summary["environment"] = env
    summary["loop_seconds"] = loop_s
    summary["compile_seconds"] = compile_s + ahead_s  # the run's wait for its programs
    summary["compiled_ahead"] = ahead is not None
    # where the wall time went: episodes generated or read and stacked, the batches' own set-up
    # (inputs to the device, compile-cache reads, small programs), compilation, the loop, and
    # the rest (results file in order, summary)
    summary["phase_seconds"] = dict(
        episodes=prepared_s, compile=compile_s + ahead_s, loop=loop_s,
        batch_setup=batches_s - compile_s - loop_s,
        finish=wall - prepared_s - ahead_s - batches_s)
    summary["program_memory"] = memory
    if queue is not None:
        summary["vlm_service"] = dict(
            backend="sim" if cfg.vlm_service else cfg.vlm[0],
            model=cfg.vlm[0] if cfg.vlm_service else cfg.vlm_model, mode=cfg.vlm_mode,
            history=cfg.vlm_history, prompt_set=prompt_set, queue=queue_metrics,
            loop=asked.summary())
    if cfg.context_twins:  # the same episodes told the goal, and told only its category
        summary["context_twins"] = {v.label: told_rates([r for r in rows_out if _tagged(r, v)])
                                    for v in variants}
    summary["controller"] = cfg.controller
    summary["frontiers"] = cfg.frontiers
    summary["agent_steps_per_second"] = agent_steps / loop_s if loop_s > 0 else 0.0
    # each timing row's own rate: the stream's, or each batch's (a short last batch's is lower)
    summary["batches"] = [dict(b, agent_steps_per_second=b["agent_steps"] / b["loop_seconds"])
                          for b in timing]
    with open(os.path.join(cfg.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1, sort_keys=True)
    report.write_tables(cfg.out, parts)
    for label, sub in parts.items():
        print(label)
        print(report.table(sub))
        if label in summary.get("context_twins", {}):
            print("told the goal / only its category, on the episodes with a twin: " + " / ".join(
                f"SR {t['success_rate']:.3f} ({t['episodes']})"
                for t in summary["context_twins"][label].values()))
    print(f"run folder: {cfg.out}")
    return summary
