"""World export: files, schemas, and the MuJoCo <-> habitat frame round trips."""
import gzip
import json

import mujoco
import numpy as np
import pytest

from sims import episodes, export
from sims.house import GOAL_CATEGORIES

# two houses per device call: one compilation serves every test of the session
CFG = episodes.EpisodeConfig(episodes_per_house=4, house_batch=2).for_split("hm3d-like")
EPISODE_KEYS = {"episode_id", "scene_id", "scene_dataset_config", "additional_obj_config_paths",
                "start_position", "start_rotation", "info", "goals", "start_room",
                "shortest_paths", "object_category"}
GOAL_KEYS = {"position", "radius", "object_id", "object_name", "object_name_id",
             "object_category", "room_id", "room_name", "view_points"}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("world")
    return export.export_world(7, out, split="hm3d-like", index=3, cfg=CFG), out


@pytest.fixture(scope="module")
def eps():
    return episodes.make_episodes("hm3d-like", 7, [3], CFG)


def test_position_and_rotation_round_trip():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(100, 3))
    np.testing.assert_allclose(export.habitat_to_mujoco(export.mujoco_to_habitat(p)), p)
    h = export.mujoco_to_habitat(p)
    assert np.allclose(h[:, 1], p[:, 2]) and np.allclose(h[:, 2], -p[:, 1])  # y up, z = -y
    yaw = rng.uniform(-np.pi, np.pi, 100)
    q = export.yaw_to_habitat_quat(yaw)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0)
    np.testing.assert_allclose(export.habitat_quat_to_yaw(q), yaw, atol=1e-12)
    np.testing.assert_allclose(export.habitat_quat_to_yaw(-q), yaw, atol=1e-12)


def rotate(q, v):
    """v rotated by the unit quaternion q = [x, y, z, w]."""
    u, w = np.asarray(q[:3]), q[3]
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


@pytest.mark.parametrize("yaw", [0.0, np.pi / 2, -2.0, 3.0])
def test_quaternion_keeps_the_heading(yaw):
    # habitat agents look along -z at identity; the rotated look direction must be the MuJoCo
    # heading (cos yaw, sin yaw, 0) mapped into habitat's frame
    look = rotate(export.yaw_to_habitat_quat(yaw), np.array([0.0, 0.0, -1.0]))
    want = export.mujoco_to_habitat([np.cos(yaw), np.sin(yaw), 0.0])
    np.testing.assert_allclose(look, want, atol=1e-12)


def test_files_and_world_json(exported):
    paths, out = exported
    assert all(p.exists() for p in paths.values())
    model = mujoco.MjModel.from_xml_string(paths["scene"].read_text())
    world = json.loads(paths["world"].read_text())
    assert {"frame", "bounds", "rooms", "objects", "box_count", "episodes"} <= world.keys()
    assert model.ngeom >= world["box_count"] > 0
    assert all({"id", "type", "rect"} <= r.keys() for r in world["rooms"])
    for o in world["objects"]:
        assert o["instance_id"] == o["index"] + 1
        assert np.all(np.array(o["aabb_min"]) < np.array(o["aabb_max"]))
    assert world["episodes"]["feasible"] + world["episodes"]["infeasible"] == 4


def test_navgrid_npz(exported, eps):
    paths, _ = exported
    grid = np.load(paths["navgrid"])
    assert set(grid.files) == {"navigable", "resolution", "origin"}
    assert grid["navigable"].dtype == bool and grid["navigable"].shape == CFG.nav.shape
    assert float(grid["resolution"]) == pytest.approx(0.1) and grid["origin"].shape == (2,)
    assert np.array_equal(grid["navigable"], eps.nav[0])


def test_habitat_episodes_schema_and_frames(exported, eps):
    paths, _ = exported
    with gzip.open(paths["episodes"], "rt") as f:
        data = json.load(f)
    assert set(data) == {"episodes", "category_to_task_category_id",
                         "category_to_scene_annotation_category_id", "goals_by_category"}
    assert data["category_to_task_category_id"] == {c: i for i, c in enumerate(GOAL_CATEGORIES)}
    grid = np.load(paths["navgrid"])
    nav, origin, res = grid["navigable"], grid["origin"], float(grid["resolution"])
    rows = np.flatnonzero(eps.feasible)
    assert len(data["episodes"]) == len(rows) > 0
    for e, n in zip(data["episodes"], rows):
        assert set(e) == EPISODE_KEYS and isinstance(e["episode_id"], str)
        assert e["goals"] == [] and e["scene_id"] == "hm3d-like/house_00003"
        p = export.habitat_to_mujoco(e["start_position"])
        np.testing.assert_allclose(p, [*eps.start_pose[n, :2], 0.0], atol=1e-6)
        yaw = export.habitat_quat_to_yaw(e["start_rotation"])
        assert np.cos(yaw - eps.start_pose[n, 2]) == pytest.approx(1.0)
        assert e["info"]["geodesic_distance"] == pytest.approx(float(eps.d0[n]))
        key = f"house_00003_{e['object_category']}"
        ids = [g["object_id"] for g in data["goals_by_category"][key]]
        assert e["info"]["closest_goal_object_id"] in ids
    for key, goals in data["goals_by_category"].items():
        for g in goals:
            assert set(g) == GOAL_KEYS and key == f"house_00003_{g['object_category']}"
            assert 0 < len(g["view_points"]) <= export.MAX_VIEW_POINTS
            for v in g["view_points"]:
                x, y, z = export.habitat_to_mujoco(v["agent_state"]["position"])
                i, j = int((y - origin[1]) / res), int((x - origin[0]) / res)
                assert z == 0.0 and nav[i, j]
                assert len(v["agent_state"]["rotation"]) == 4 and "iou" in v
