"""Habitat ObjectNav episode files (``.json.gz``, docs: FACTS section 2) in the MuJoCo frame.

``load_habitat_episodes(path, nav, origin, res)`` reads a dataset file (as habitat or
``sims.export`` writes it) for one scene: starts and headings mapped with ``sims.export``'s
convention ((x, y, z)_habitat = (x, z, -y)_mujoco, rotations about +y by yaw - pi/2) and, per
episode, the DistanceToGoal field: the geodesic distance on the scene's navigable grid to the
cells of the view points of its goals (``goals_by_category["{basename(scene_id)}_{category}"]``,
or the episode's own ``goals`` when a file fills them in).

A large dataset (HM3D ObjectNav v2, MP3D) keeps its episodes in one file per scene beside the
split's file: ``val/val.json.gz`` (often with an empty ``episodes`` list) and
``val/content/{scene}.json.gz``, each with its own ``goals_by_category``. As habitat-lab's
dataset loader does, the episodes of a split file are its own followed by those of every
``content/*.json.gz`` beside it, in sorted file-name order.
"""
from __future__ import annotations

import dataclasses
import gzip
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from sims.export import habitat_quat_to_yaw, habitat_to_mujoco
from sims.house import CATEGORIES
from sims.mesh_scene import file_error, require_field
from sims.navgrid import distance_at, geodesic, world_to_cell


@dataclasses.dataclass(frozen=True)
class HabitatEpisodes:
    """Episodes of a habitat ObjectNav file in the MuJoCo frame (NumPy, N rows).

    Attributes:
      start_pose: (N, 3) float32 (x m, y m, yaw rad).
      category: (N,) int32 index into CATEGORIES of ``object_category``.
      goal_field: (N, Hg, Wg) float32 DistanceToGoal field: geodesic distance (m) on the given
        navigable grid to the nearest view point of any goal of the episode; inf unreachable.
      d0: (N,) float32 the field at the start (``sims.navgrid.distance_at``), m.
      file_d0: (N,) float32 the file's ``info.geodesic_distance`` (nan when absent), m.
      episode_id, scene_id, goal_text: N strings each.
    """

    start_pose: np.ndarray
    category: np.ndarray
    goal_field: np.ndarray
    d0: np.ndarray
    file_d0: np.ndarray
    episode_id: list
    scene_id: list
    goal_text: list


def _episode_goals(path, doc, ep):
    """The goal records of one episode: its own ``goals`` or goals_by_category's entry."""
    if ep.get("goals"):
        return ep["goals"]
    key = f"{Path(ep['scene_id']).name}_{ep['object_category']}"
    goals = doc.get("goals_by_category", {}).get(key)
    if not goals:
        file_error(path, f"episode {ep.get('episode_id')!r}: "
                         f"no goals under goals_by_category[{key!r}]")
    return goals


def _load(path: Path) -> dict:
    """The document of one gzipped JSON episode file; ValueError naming the file otherwise."""
    if not path.is_file():
        file_error(path, "episode file not found")
    try:
        with gzip.open(path, "rt") as f:
            doc = json.load(f)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        file_error(path, f"not a gzipped JSON episode file ({e})")
    require_field(path, doc, "episodes", list, "top level")
    return doc


def content_files(path) -> list[Path]:
    """The per-scene files of a split file ``path``: ``content/*.json.gz`` beside it, sorted by
    name (habitat-lab's order); [] for a file without a ``content`` folder."""
    folder = Path(path).parent / "content"
    return sorted(folder.glob("*.json.gz")) if folder.is_dir() else []


def _scene_names(scene_id: str) -> set[str]:
    """The names a per-scene file of ``scene_id`` goes by: its mesh's name without its
    suffixes (``TEEsavR23oF`` of ``.../00800-TEEsavR23oF/TEEsavR23oF.basis.glb``) and its
    folder's (``00800-TEEsavR23oF``)."""
    p = Path(scene_id)
    return {p.name.split(".")[0], p.parent.name} - {""}


def _documents(path: Path, scene_id: str | None = None):
    """(file, document) of the split file and then of its per-scene files; with ``scene_id``
    only the per-scene file named after that scene where there is one (else all of them).
    ValueError naming the file when none of them holds an episode."""
    doc = _load(path)
    parts = content_files(path)
    if scene_id is not None:
        named = [f for f in parts if f.name[: -len(".json.gz")] in _scene_names(scene_id)]
        parts = named or parts
    docs = [(path, doc)] + [(f, _load(f)) for f in parts]
    if not any(d["episodes"] for _, d in docs):
        file_error(path, "no episodes" + (" (nor in content/*.json.gz beside it)"
                                          if content_files(path) else ""))
    return docs


def scene_ids(path) -> list[str]:
    """The distinct ``scene_id`` values of an episode file (and its per-scene files), in the
    order they first appear."""
    out = {}
    for file, doc in _documents(Path(path)):
        for k, ep in enumerate(doc["episodes"]):
            if "scene_id" not in ep:
                file_error(file, f"episodes[{k}]: missing field 'scene_id'")
            out.setdefault(str(ep["scene_id"]), None)
    return list(out)


def start_heights(path, scene_id: str | None = None) -> np.ndarray:
    """(N,) float64 habitat y (the height, m) of each episode's start, of ``scene_id``'s
    episodes (None: all), in the order ``load_habitat_episodes`` reads them."""
    out = []
    for file, doc in _documents(Path(path), scene_id):
        for k, ep in enumerate(doc["episodes"]):
            if scene_id is None or str(ep.get("scene_id")) == scene_id:
                position = ep.get("start_position")
                if not isinstance(position, list) or len(position) != 3:
                    file_error(file, f"episodes[{k}]: want start_position [x, y, z]")
                out.append(float(position[1]))
    return np.asarray(out, np.float64)


def _within(position, heights) -> bool:
    """Whether a habitat position's height lies in [lo, hi) of ``heights`` (None: any)."""
    return heights is None or heights[0] <= position[1] < heights[1]


def load_habitat_episodes(path, nav, origin, resolution: float = 0.1,
                          scene_id: str | None = None,
                          heights: tuple | None = None) -> HabitatEpisodes:
    """Reads a habitat ObjectNav ``.json.gz`` (docs: FACTS section 2) into the MuJoCo frame.

    Positions map as (x, y, z)_habitat -> (x, -z)_mujoco on the floor (habitat's y is the
    height, not used) and rotations about +y to yaw, as in ``sims.export``. An episode's
    DistanceToGoal field is the geodesic distance to the cells of its goals' view points
    (habitat's definition; a file that lists only some view points, as ``sims.export`` does,
    gives distances >= those over all of them).

    Args:
      path: the episode file (a split file reads its per-scene files too: module docstring).
        nav: (Hg, Wg) bool navigable grid.
      origin: (2,) world (x, y) of the grid corner, m.  resolution: cell side, m.
      scene_id: only the episodes of this ``scene_id`` (a file over many scenes, the grid
        that scene's); None: all of them.
      heights: (lo, hi) habitat y, m: only the episodes starting at a height in [lo, hi),
        and of their goals' view points only those in it (the grid is that floor's; HM3D
        v2's episodes stay on their start's floor); None: all.
    Raises:
      ValueError naming the file on a missing file, bad JSON, a missing field, an unknown
      category or an episode without goals.
    """
    path = Path(path)
    nav = np.asarray(nav, bool)
    origin = np.asarray(origin, np.float32)
    fields, rows = {}, []
    episodes = [(file, doc, k, ep) for file, doc in _documents(path, scene_id)
                for k, ep in enumerate(doc["episodes"])]
    for file, doc, k, ep in episodes:
        where = f"episodes[{k}]"
        for key in ("episode_id", "scene_id", "start_position", "start_rotation",
                    "object_category"):
            if key not in ep:
                file_error(file, f"{where}: missing field {key!r}")
        if ((scene_id is not None and str(ep["scene_id"]) != scene_id)
                or not _within(ep["start_position"], heights)):
            continue
        cat = ep["object_category"]
        if cat not in CATEGORIES:
            file_error(file, f"{where}: unknown object_category {cat!r}")
        goals = _episode_goals(file, doc, ep)
        points = [vp["agent_state"]["position"] for g in goals for vp in g.get("view_points", [])
                  if _within(vp["agent_state"]["position"], heights)]
        key = (Path(ep["scene_id"]).name, cat) if not ep.get("goals") else (str(file), where)
        if key not in fields:
            xy = habitat_to_mujoco(np.reshape(points, (-1, 3)))[:, :2].astype(np.float32)
            ij = np.asarray(world_to_cell(xy, origin, resolution))
            inside = np.all((ij >= 0) & (ij < nav.shape), axis=1)
            src = np.zeros(nav.shape, bool)
            src[ij[inside, 0], ij[inside, 1]] = True
            fields[key] = np.asarray(geodesic(jnp.asarray(nav), jnp.asarray(src), resolution))
        start = habitat_to_mujoco(ep["start_position"])
        yaw = habitat_quat_to_yaw(ep["start_rotation"])
        pose = np.array([start[0], start[1], yaw], np.float32)
        d0 = float(distance_at(jnp.asarray(fields[key]), jnp.asarray(pose[:2]),
                               jnp.asarray(origin), resolution))
        rows.append((pose, CATEGORIES.index(cat), key, d0,
                     (ep.get("info") or {}).get("geodesic_distance", np.nan),
                     str(ep["episode_id"]), ep["scene_id"], cat))
    if not rows:
        file_error(path, f"no episodes of scene_id {scene_id!r}"
                         + (f" starting at heights in [{heights[0]}, {heights[1]})"
                            if heights is not None else ""))
    return HabitatEpisodes(
        start_pose=np.stack([r[0] for r in rows]).reshape(-1, 3),
        category=np.array([r[1] for r in rows], np.int32),
        goal_field=np.stack([fields[r[2]] for r in rows]).astype(np.float32),
        d0=np.array([r[3] for r in rows], np.float32),
        file_d0=np.array([np.nan if r[4] is None else r[4] for r in rows], np.float32),
        episode_id=[r[5] for r in rows], scene_id=[r[6] for r in rows],
        goal_text=[r[7] for r in rows])
