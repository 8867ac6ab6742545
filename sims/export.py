"""World export: one house as MJCF, a JSON description, its navgrid, and habitat ObjectNav episodes.

Files written by ``export_world`` into ``out_dir``:
  * ``scene.xml``: ``mjcf.house_to_mjcf`` of the house (plain MuJoCo loads it).
  * ``world.json``: rooms (id, type, rect), objects (index, instance id, category, room,
    axis-aligned bounds), box count, episode counts and a note on the frames.
  * ``navgrid.npz``: ``navigable`` (Hg, Wg) bool, ``resolution`` (m), ``origin`` (world (x, y) of
    the grid corner, m); cell [i, j] centre = origin + ((j + 0.5) res, (i + 0.5) res).
  * ``episodes.json.gz``: the house's feasible episodes in habitat's ObjectNav dataset schema
    (goal ``object_id`` = instance id = object index + 1; at most MAX_VIEW_POINTS view points per
    goal, evenly spaced over its cells, each facing the object; ``iou`` is written as 1.0, habitat's
    visible-area ratio is not computed; ``radius`` and ``shortest_paths`` are null as in HM3D).

Frames. MuJoCo: z up, yaw about +z, yaw 0 looks along +x. Habitat: y up, an agent at identity
rotation looks along -z. Positions map as (x, y, z)_habitat = (x, z, -y)_mujoco (a rotation of
-90 deg about x, so right-handedness is kept). A MuJoCo heading psi (forward (cos psi, sin psi, 0))
becomes habitat forward (cos psi, 0, -sin psi); a rotation by theta about +y sends -z to
(-sin theta, 0, -cos theta), so theta = psi - pi/2 and the quaternion [x, y, z, w] is
[0, sin(theta / 2), 0, cos(theta / 2)].
"""
from __future__ import annotations

import gzip
import json
from pathlib import Path

import jax
import numpy as np

from sims import episodes as ep_lib
from sims.house import CATEGORIES, ROOM_TYPES, House
from sims.splits import load_split
from sims.mjcf import house_to_mjcf

MAX_VIEW_POINTS = 50  # per goal instance in the json.gz, to keep files small


def mujoco_to_habitat(p):
    """(..., 3) MuJoCo positions -> habitat positions (x, z, -y)."""
    p = np.asarray(p, np.float64)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], axis=-1)


def habitat_to_mujoco(p):
    """(..., 3) habitat positions -> MuJoCo positions (x, -z, y); inverse of mujoco_to_habitat."""
    p = np.asarray(p, np.float64)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], axis=-1)


def yaw_to_habitat_quat(yaw):
    """MuJoCo yaw (..., ) rad -> habitat rotation quaternion (..., 4) [x, y, z, w] about +y."""
    theta = np.asarray(yaw, np.float64) - np.pi / 2
    zero = np.zeros_like(theta)
    return np.stack([zero, np.sin(theta / 2), zero, np.cos(theta / 2)], axis=-1)


def habitat_quat_to_yaw(q):
    """Habitat quaternion (..., 4) [x, y, z, w] about +y -> MuJoCo yaw in [-pi, pi). q and -q give
    the same yaw."""
    q = np.asarray(q, np.float64)
    theta = 2.0 * np.arctan2(q[..., 1], q[..., 3])
    return np.mod(theta + np.pi / 2 + np.pi, 2 * np.pi) - np.pi


def _floor_point(xy):
    """Habitat position (list of 3 floats) of a MuJoCo floor point (x, y, 0)."""
    return [float(v) for v in mujoco_to_habitat([xy[0], xy[1], 0.0])]


def world_record(house: House, eps: ep_lib.Episodes) -> dict:
    """The world.json content of one (unbatched) house."""
    rooms = [dict(id=int(r), type=ROOM_TYPES[int(house.room_type[r])],
                  rect=[float(v) for v in house.room_rect[r]])
             for r in np.flatnonzero(house.room_valid)]
    objects = [dict(index=int(o), instance_id=int(o) + 1,
                    category=CATEGORIES[int(house.obj_category[o])], room_id=int(house.obj_room[o]),
                    aabb_min=[float(v) for v in house.obj_aabb[o, :3]],
                    aabb_max=[float(v) for v in house.obj_aabb[o, 3:]])
               for o in np.flatnonzero(house.obj_valid)]
    return dict(
        frame=("MuJoCo world frame: z up, metres, floor top at z = 0, yaw about +z (0 looks "
               "along +x). Habitat files use (x, y, z)_habitat = (x, z, -y)_mujoco and a "
               "rotation about +y by yaw - pi/2 (agents look along -z at identity)."),
        bounds=[float(v) for v in house.bounds], rooms=rooms, objects=objects,
        box_count=int(np.sum(house.box_valid)),
        episodes=dict(feasible=int(eps.feasible.sum()), infeasible=eps.num_infeasible))


def _view_point_records(house: House, vp_o, cfg, centre_xy):
    """Up to MAX_VIEW_POINTS view points of one object, evenly spaced over its cell list, each
    facing the object's centre."""
    cells = np.argwhere(vp_o)
    keep = cells[np.unique(np.linspace(0, len(cells) - 1, min(len(cells), MAX_VIEW_POINTS))
                           .astype(int))] if len(cells) else cells
    out = []
    for i, j in keep:
        xy = house.bounds[:2] + (np.array([j, i]) + 0.5) * cfg.nav.resolution
        yaw = np.arctan2(centre_xy[1] - xy[1], centre_xy[0] - xy[0])
        out.append(dict(agent_state=dict(position=_floor_point(xy),
                                         rotation=[float(v) for v in yaw_to_habitat_quat(yaw)]),
                        iou=1.0))  # habitat's visible-area ratio; not computed here
    return out


def _goals(house: House, vp, scene_base: str, goals, cfg) -> dict:
    """goals_by_category: every valid instance of a goal category with at least one view point."""
    out = {}
    for o in np.flatnonzero(house.obj_valid & vp.any(axis=(1, 2))):
        cat = CATEGORIES[int(house.obj_category[o])]
        if cat not in goals:
            continue
        a = house.obj_aabb[o]
        centre = 0.5 * (a[:3] + a[3:])
        room = int(house.obj_room[o])
        out.setdefault(f"{scene_base}_{cat}", []).append(dict(
            position=[float(v) for v in mujoco_to_habitat(centre)], radius=None,
            object_id=int(o) + 1, object_name=f"{cat}_{int(o) + 1}", object_name_id=int(o) + 1,
            object_category=cat, room_id=room, room_name=ROOM_TYPES[int(house.room_type[room])],
            view_points=_view_point_records(house, vp[o], cfg, centre[:2])))
    return out


def _start_room(house: House, xy):
    """Room type name of the first valid room containing xy, else None."""
    for r in np.flatnonzero(house.room_valid):
        x0, y0, x1, y1 = house.room_rect[r]
        if x0 <= xy[0] <= x1 and y0 <= xy[1] <= y1:
            return ROOM_TYPES[int(house.room_type[r])]
    return None


def habitat_dataset(eps: ep_lib.Episodes, b: int, cfg) -> dict:
    """Habitat ObjectNav dataset dict of the feasible episodes of house row b."""
    house = _row(eps.houses, b)
    goals = load_split(eps.split).goal_categories
    rows = [n for n in np.flatnonzero(eps.feasible) if eps.house_index[n] == b]
    base = ep_lib.scene_name(int(eps.house_ids[b]))  # = basename(scene_id)
    episodes = []
    for n in rows:
        x, y, yaw = (float(v) for v in eps.start_pose[n])
        episodes.append(dict(
            episode_id=eps.episode_id[n], scene_id=eps.scene_id[n], scene_dataset_config="default",
            additional_obj_config_paths=[], start_position=_floor_point((x, y)),
            start_rotation=[float(v) for v in yaw_to_habitat_quat(yaw)],
            # info is habitat's free-form dict: the goal's wording and the instances it admits
            # ride there, so that habitat still reads the episode as plain ObjectNav
            info=dict(geodesic_distance=float(eps.d0[n]),
                      euclidean_distance=float(eps.euclidean[n]),
                      closest_goal_object_id=int(eps.closest_object[n]) + 1,
                      goal_text=eps.goal_text[n],
                      goal_object_ids=[int(o) + 1 for o in np.flatnonzero(eps.goal_mask[n])]),
            goals=[], start_room=_start_room(house, (x, y)), shortest_paths=None,
            object_category=CATEGORIES[int(eps.object_category[n])]))
    return dict(
        episodes=episodes,
        category_to_task_category_id={c: i for i, c in enumerate(goals)},
        category_to_scene_annotation_category_id={c: CATEGORIES.index(c) for c in goals},
        goals_by_category=_goals(house, eps.view_points[b], base, goals, cfg))


def _row(houses: House, b: int) -> House:
    """House b of a batch, as NumPy arrays."""
    return jax.tree.map(lambda v: np.asarray(v[b]), houses)


def export_world(seed: int, out_dir, split: str = "hm3d-like", index: int = 0,
                 cfg: ep_lib.EpisodeConfig = ep_lib.EpisodeConfig(),
                 house: House | None = None) -> dict:
    """Writes house ``index`` of (split, seed) and its episodes into out_dir.

    Args:
      seed, split, index: which house (``episodes.house_seed``).  out_dir: folder (created).
      cfg: episode and grid settings.  house: a ready House instead of the generated one.
    Returns:
      dict of the written paths: scene, world, navgrid, episodes.
    """
    cfg = cfg.for_split(split)
    eps = ep_lib.make_episodes(split, seed, [index], cfg,
                               houses=None if house is None else [house])
    return write_world(eps, out_dir, cfg)


def write_world(eps: ep_lib.Episodes, out_dir, cfg: ep_lib.EpisodeConfig) -> dict:
    """``export_world``'s files of the first house of ``eps`` (made with ``cfg``, resolved for
    its split). Returns the written paths: scene, world, navgrid, episodes."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    one = _row(eps.houses, 0)
    paths = dict(scene=out / "scene.xml", world=out / "world.json",
                 navgrid=out / "navgrid.npz", episodes=out / "episodes.json.gz")
    paths["scene"].write_text(house_to_mjcf(one))
    paths["world"].write_text(json.dumps(world_record(one, eps), indent=1))
    np.savez(paths["navgrid"], navigable=eps.nav[0],
             resolution=np.float32(cfg.nav.resolution), origin=one.bounds[:2].astype(np.float32))
    with gzip.open(paths["episodes"], "wt") as f:
        json.dump(habitat_dataset(eps, 0, cfg), f)
    return paths
