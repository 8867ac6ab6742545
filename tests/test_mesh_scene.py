"""Mesh scenes: loading, the triangle ray caster, collision boxes, habitat episodes, the loop.

The test scenes are the project's own: ``toy_house()`` written as GLB / OBJ with an annotation
file by ``write_house_mesh``, and its habitat episodes written by ``sims.export``.
* occupancy: rasterisation against dense surface sampling on random triangles (covers every
  sample, marks nothing far from one), exact cells for grid-aligned boxes; rectangle merging is an
  exact disjoint cover of random grids.
* render_mesh against a float64 NumPy Moller-Trumbore on random triangle soups and poses; against
  the box renderer on the exported house (depth within 1 mm, identical instance ids, colour); and
  against plain MuJoCo ``mj_ray`` on the scene's MJCF.
* loading: GLB, OBJ and a single-node OBJ annotated by face ranges give the same scene; every
  annotation / file error is one ValueError naming the file and the field.
* collision through MJX with the scene's boxes: a step into a wall is blocked, a free one moves
  0.25 m; the navigable grid is the procedural one's minus cells near obstacles.
* episodes: the exported .json.gz loads back to the same starts, yaws, categories and
  geodesic distances.
* ``ofjax run --scene ... --semantics ... --episodes-file ...`` writes results.jsonl and
  summary.json.
"""
from __future__ import annotations

import gzip
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from poses import free_poses
from sims import export, habitat_episodes, mesh_scene, navgrid, occupancy
from sims.episodes import EpisodeConfig, make_episodes
from sims.generator import toy_house
from sims.house import HouseSpec
from sims.render import Camera, camera_pose, geom_slots, ray_directions, render
from sims.trirender import TriMesh, depth_quantum, render_mesh
from sims.world import MOVE_FORWARD, TURN_LEFT, World, step_pose

CAM = Camera(width=32, height=24)


# ---------------------------------------------------------------- occupancy


def _surface_samples(tri, n=40):
    """(~n^2 / 2, 3) points spread over one triangle, corners and edges included."""
    a, b = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    keep = a + b <= 1.0
    a, b = a[keep], b[keep]
    return tri[0] + a[:, None] * (tri[1] - tri[0]) + b[:, None] * (tri[2] - tri[0])


def _random_triangles(rng, n):
    """Random triangles in a 1 m x 1 m area, a third of them vertical, a third floor-parallel and
    on grid lines (the hard cases of a house)."""
    out = []
    for k in range(n):
        c = rng.uniform(0.1, 0.9, 3) * [1, 1, 1]
        t = c + rng.normal(scale=0.15, size=(3, 3))
        if k % 3 == 1:  # vertical: all three corners on one vertical plane
            d = rng.normal(size=2)
            s = rng.normal(scale=0.15, size=3)
            t[:, :2] = c[:2] + s[:, None] * d / np.linalg.norm(d)
        elif k % 3 == 2:  # horizontal, corners on multiples of the 0.05 m cell
            t = np.round(t / 0.05) * 0.05
            t[:, 2] = c[2]
        out.append(t)
    return np.array(out)


def test_rasterize_covers_the_surface_and_nothing_far_from_it():
    rng = np.random.default_rng(0)
    cell, origin, shape, z_lo, z_hi = 0.05, np.array([-0.5, -0.5]), (40, 40), 0.3, 0.7
    for tri in _random_triangles(rng, 60):
        grid = occupancy.rasterize(tri[None], origin, cell, shape, z_lo, z_hi)
        pts = _surface_samples(tri)
        pts = pts[(pts[:, 2] >= z_lo) & (pts[:, 2] <= z_hi)]
        if len(pts) == 0:
            assert not grid.any()
            continue
        u = (pts[:, :2] - origin) / cell  # cell units; a point on a line may sit in either cell
        for p in u:
            js = {int(np.floor(p[0] - 2e-3)), int(np.floor(p[0] + 2e-3))}  # nudges: 1e-3 cells
            is_ = {int(np.floor(p[1] - 2e-3)), int(np.floor(p[1] + 2e-3))}
            assert any(grid[i, j] for i in is_ for j in js), (tri, p)
        # every marked cell lies within one sample spacing of the surface
        spacing = np.max(np.linalg.norm(np.diff(tri, axis=0, append=tri[:1]), axis=1)) / 39 / cell
        for i, j in np.argwhere(grid):
            gap = np.maximum(np.maximum([j, i] - u, u - [j + 1, i + 1]), 0.0)
            assert np.min(np.linalg.norm(gap, axis=1)) <= spacing + 1e-6, (tri, i, j)


def test_rasterize_an_aligned_box_marks_exactly_its_cells():
    lo, hi = np.array([0.20, 0.35, 0.0]), np.array([0.55, 0.45, 2.0])  # on 0.05 m grid lines
    tris = mesh_scene._box_triangles(0.5 * (lo + hi), 0.5 * (hi - lo))
    grid = occupancy.rasterize(tris.astype(np.float32), [0.0, 0.0], 0.05, (20, 20), 0.02, 0.88)
    want = np.zeros((20, 20), bool)
    want[7:9, 4:11] = True
    np.testing.assert_array_equal(grid, want)


def test_merge_rectangles_is_an_exact_disjoint_cover():
    rng = np.random.default_rng(1)
    for density in (0.1, 0.5, 0.9):
        grid = rng.uniform(size=(23, 31)) < density
        cover = np.zeros(grid.shape, int)
        for i0, j0, i1, j1 in occupancy.merge_rectangles(grid):
            cover[i0:i1, j0:j1] += 1
        np.testing.assert_array_equal(cover, grid.astype(int))


# ---------------------------------------------------------------- the triangle ray caster


def _reference_cast(tris, valid, origin, dirs):
    """Float64 Moller-Trumbore, every ray against every triangle: nearest t (N,) (inf on a miss),
    triangle (N,) (-1), and the gap (N,) to the second-nearest distinct triangle's t."""
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    np.seterr(divide="ignore", invalid="ignore")  # padding triangles: det = 0, masked below
    p = np.cross(dirs[:, None], e2[None])  # (N, T, 3)
    det = np.einsum("tk,ntk->nt", e1, p)
    s = origin - v0
    u = np.einsum("tk,ntk->nt", s, p) / det
    q = np.cross(s, e1)
    v = np.einsum("nk,tk->nt", dirs, q) / det
    t = np.einsum("tk,tk->t", e2, q)[None] / det
    hit = valid[None] & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & np.isfinite(t)
    t = np.where(hit, t, np.inf)
    order = np.sort(t, axis=1)
    idx = np.where(np.isfinite(order[:, 0]), np.argmin(t, axis=1), -1)
    return order[:, 0], idx, order[:, 1] - order[:, 0]


def _reference_frame(mesh, pose, cam):
    t_wc = np.asarray(camera_pose(jnp.asarray(pose), cam), np.float64)
    dirs = ray_directions(cam).reshape(-1, 3).astype(np.float64) @ t_wc[:3, :3].T
    t, idx, gap = _reference_cast(np.asarray(mesh.tri, np.float64), np.asarray(mesh.valid),
                                  t_wc[:3, 3], dirs)
    hit = t <= cam.max_depth
    shape = (cam.height, cam.width)
    inst = np.where(hit, np.asarray(mesh.inst)[np.maximum(idx, 0)], 0)
    return (np.where(hit, t, 0.0).reshape(shape), inst.reshape(shape), gap.reshape(shape),
            np.abs(t - cam.max_depth).reshape(shape))


def _render_fn(cam, chunk=4):
    return jax.jit(lambda m, p: render_mesh(m, p, cam, chunk=chunk))


def test_render_mesh_matches_numpy_moller_trumbore_on_random_soups():
    rng = np.random.default_rng(2)
    fn = _render_fn(CAM, chunk=5)  # 32 columns: the last chunk is padded
    for _ in range(3):
        n = 40
        centre = rng.uniform([-2, -2, 0], [2, 2, 2], (n, 1, 3))
        tri = (centre + rng.normal(scale=0.6, size=(n, 3, 3))).astype(np.float32)
        mesh = TriMesh(tri=np.concatenate([tri, np.zeros((8, 3, 3), np.float32)]),
                       inst=np.arange(48, dtype=np.int32) % 7,
                       rgb=rng.uniform(size=(48, 3)).astype(np.float32),
                       valid=np.arange(48) < n)
        pose = np.array([*rng.uniform(-0.5, 0.5, 2), rng.uniform(-np.pi, np.pi)], np.float32)
        frame = fn(mesh, pose)
        depth, inst, gap, to_max = _reference_frame(mesh, pose, CAM)
        # rays within a whisker of an edge or of max_depth may go either way in float32
        sure = (gap > 1e-3) & (to_max > 1e-3)
        np.testing.assert_allclose(np.asarray(frame.depth)[sure], depth[sure], atol=1e-3)
        np.testing.assert_array_equal(np.asarray(frame.inst)[sure], inst[sure])
        assert np.mean(np.asarray(frame.inst) == inst) > 0.99
        assert (depth > 0).mean() > 0.2  # the soup fills a good part of the view


def test_depth_quantum_is_micrometres():
    assert depth_quantum(4096, 5.0) < 1e-5 and depth_quantum(1 << 16, 5.0) < 2e-4


# ---------------------------------------------------------------- the project's own test scenes


@pytest.fixture(scope="module")
def house():
    return toy_house()


@pytest.fixture(scope="module")
def scene_files(house, tmp_path_factory):
    out = tmp_path_factory.mktemp("mesh")
    return dict(glb=mesh_scene.write_house_mesh(house, out / "glb"),
                obj=mesh_scene.write_house_mesh(house, out / "obj", fmt="obj"),
                obj_one=mesh_scene.write_house_mesh(house, out / "one", fmt="obj", one_node=True))


@pytest.fixture(scope="module")
def scene(scene_files):
    p = scene_files["glb"]
    return mesh_scene.load_mesh_scene(p["mesh"], p["semantics"])


def test_round_trip_equals_the_box_renderer(house, scene):
    poses = free_poses(house, 8, seed=3)
    plain = house.replace(box_tex=np.zeros_like(house.box_tex)) if hasattr(house, "box_tex") \
        else house  # a GLB carries colours, not the box renderer's procedural textures
    plain = jax.tree.map(jnp.asarray, plain)
    boxes = jax.jit(jax.vmap(lambda p: render(plain, p, CAM)))(poses)
    mesh = jax.jit(jax.vmap(lambda p: render_mesh(scene.mesh, p, CAM)))(poses)
    assert np.asarray(boxes.inst).max() == 2  # both objects are in view somewhere
    np.testing.assert_array_equal(np.asarray(mesh.inst), np.asarray(boxes.inst))
    np.testing.assert_array_equal(np.asarray(mesh.depth) > 0, np.asarray(boxes.depth) > 0)
    np.testing.assert_allclose(np.asarray(mesh.depth), np.asarray(boxes.depth), atol=1e-3)
    # colours went through the file as uint8: one level of rounding, then the same shading
    diff = np.abs(np.asarray(mesh.rgb, int) - np.asarray(boxes.rgb, int))
    assert diff.max() <= 1


def test_render_matches_mj_ray_on_the_scene_mjcf(scene):
    xml = mesh_scene.scene_to_mjcf(scene, CAM.hfov_deg, CAM.width, CAM.height)
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    agent = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "agent")
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)]
    fn = _render_fn(CAM)
    geom = np.zeros(1, np.int32)
    for pose in free_poses(scene.house, 3, seed=4):
        t_wc = np.asarray(camera_pose(jnp.asarray(pose), CAM), np.float64)
        depth, inst = [], []
        for v in ray_directions(CAM).reshape(-1, 3).astype(np.float64):
            z = mujoco.mj_ray(m, d, t_wc[:3, 3], t_wc[:3, :3] @ v, None, 1, agent, geom)
            hit = geom[0] >= 0 and z <= CAM.max_depth
            depth.append(z if hit else 0.0)
            inst.append(int(names[geom[0]][1:]) if hit else 0)  # mesh geoms are m{inst}
        frame = fn(scene.mesh, pose)
        np.testing.assert_allclose(np.asarray(frame.depth).ravel(), depth, atol=1e-3)
        np.testing.assert_array_equal(np.asarray(frame.inst).ravel(), inst)


def test_obj_and_face_ranges_give_the_same_scene(scene, scene_files):
    for key in ("obj", "obj_one"):
        p = scene_files[key]
        other = mesh_scene.load_mesh_scene(p["mesh"], p["semantics"])
        np.testing.assert_allclose(other.mesh.tri, scene.mesh.tri, atol=1e-6)
        np.testing.assert_array_equal(other.mesh.inst, scene.mesh.inst)
        np.testing.assert_array_equal(other.occupancy, scene.occupancy)
        np.testing.assert_array_equal(other.house.obj_category, scene.house.obj_category)
        np.testing.assert_allclose(other.house.obj_aabb, scene.house.obj_aabb, atol=1e-6)
        assert (set(other.nodes) == {"house"}) == (key == "obj_one")


def test_scene_tables_match_the_house(house, scene):
    n = int(house.obj_valid.sum())
    assert scene.object_ids == tuple(range(1, n + 1))
    np.testing.assert_array_equal(scene.house.obj_category[:n], house.obj_category[:n])
    np.testing.assert_array_equal(scene.house.obj_room[:n], house.obj_room[:n])
    np.testing.assert_allclose(scene.house.obj_aabb[:n], house.obj_aabb[:n], atol=1e-6)
    np.testing.assert_allclose(scene.house.room_rect, house.room_rect, atol=1e-6)
    np.testing.assert_array_equal(scene.house.room_type[house.room_valid],
                                  house.room_type[house.room_valid])
    np.testing.assert_allclose(scene.house.bounds, house.bounds, atol=1e-6)
    assert int(scene.mesh.valid.sum()) == 12 * int(house.box_valid.sum())


# ---------------------------------------------------------------- errors


def _write(path, text):
    path.write_text(text)
    return path


def _semantics(tmp_path, objects, rooms):
    return _write(tmp_path / "sem.json", json.dumps(dict(format=mesh_scene.FORMAT, rooms=rooms,
                                                         objects=objects)))


@pytest.mark.parametrize("case", [
    "missing_mesh", "missing_semantics", "unknown_format", "no_faces", "not_json", "bad_format",
    "absent_node", "unknown_category", "bad_faces", "overlap", "duplicate_id", "unknown_room",
    "missing_field", "too_many_triangles", "too_many_objects", "too_many_boxes"])
def test_annotation_and_file_errors_name_the_file_and_field(case, scene_files, tmp_path):
    glb, sem = scene_files["glb"]["mesh"], scene_files["glb"]["semantics"]
    doc = json.loads(sem.read_text())
    good, rooms = doc["objects"], doc["rooms"]
    node = good[0]["node"]
    spec = mesh_scene.SceneSpec()
    want = {"missing_mesh": "mesh file not found", "missing_semantics": "semantics file not found",
            "unknown_format": "unknown mesh format", "no_faces": "no triangle faces",
            "not_json": "not JSON", "bad_format": "'format'", "absent_node": "'nowhere'",
            "unknown_category": "'lamp'", "bad_faces": "'faces'", "overlap": "overlap",
            "duplicate_id": "duplicate object id", "unknown_room": "room 9",
            "missing_field": "'category'", "too_many_triangles": "max_triangles",
            "too_many_objects": "max_objects", "too_many_boxes": "max_boxes"}[case]
    if case == "missing_mesh":
        glb = tmp_path / "nothing.glb"
    elif case == "missing_semantics":
        sem = tmp_path / "nothing.json"
    elif case == "unknown_format":
        glb = _write(tmp_path / "scene.ply", "ply")
    elif case == "no_faces":
        glb = _write(tmp_path / "points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    elif case == "not_json":
        sem = _write(tmp_path / "sem.json", "{nope")
    elif case == "bad_format":
        sem = _write(tmp_path / "sem.json", json.dumps(dict(objects=good)))
    elif case == "absent_node":
        sem = _semantics(tmp_path, [dict(id=1, category="chair", node="nowhere")], rooms)
    elif case == "unknown_category":
        sem = _semantics(tmp_path, [dict(id=1, category="lamp", node=node)], rooms)
    elif case == "bad_faces":
        sem = _semantics(tmp_path, [dict(id=1, category="chair", node=node, faces=[0, 10_000])],
                         rooms)
    elif case == "overlap":
        sem = _semantics(tmp_path, [dict(id=1, category="chair", node=node, faces=[0, 6]),
                                    dict(id=2, category="chair", node=node, faces=[4, 8])], rooms)
    elif case == "duplicate_id":
        sem = _semantics(tmp_path, [dict(good[0]), dict(good[1], id=good[0]["id"])], rooms)
    elif case == "unknown_room":
        sem = _semantics(tmp_path, [dict(good[0], room=9)], rooms)
    elif case == "missing_field":
        sem = _semantics(tmp_path, [dict(id=1, node=node)], rooms)
    elif case == "too_many_triangles":
        spec = mesh_scene.SceneSpec(max_triangles=100)
    elif case == "too_many_objects":
        spec = mesh_scene.SceneSpec(max_objects=1)
    elif case == "too_many_boxes":
        spec = mesh_scene.SceneSpec(max_boxes=4)
    mesh_faults = ("missing_mesh", "unknown_format", "no_faces", "too_many_triangles",
                   "too_many_boxes")
    culprit = glb if case in mesh_faults else sem
    with pytest.raises(ValueError) as err:
        mesh_scene.load_mesh_scene(glb, sem, spec)
    assert str(err.value).startswith(str(culprit)) and want in str(err.value), str(err.value)


# ---------------------------------------------------------------- collision and the grid


@pytest.fixture(scope="module")
def scene_world(scene):
    world = World(HouseSpec(max_boxes=scene.spec.max_boxes))
    model, _ = world.batched_model(scene.house)
    return model


def test_collision_boxes_cover_the_obstacles(house, scene):
    cfg = navgrid.NavGridConfig()
    lo, hi = house.box_pos - house.box_half, house.box_pos + house.box_half
    blocking = np.asarray(navgrid.blocking_boxes(house, cfg))
    sh = scene.house
    blo, bhi = sh.box_pos - sh.box_half, sh.box_pos + sh.box_half
    bvalid = scene.house.box_valid
    # every point of a blocking box's footprint lies in some collision box (cell size slack 0)
    rng = np.random.default_rng(5)
    for g in np.flatnonzero(blocking):
        pts = rng.uniform(lo[g, :2], hi[g, :2], (200, 2))
        inside = np.all((blo[None, bvalid, :2] <= pts[:, None] + 1e-5)
                        & (pts[:, None] <= bhi[None, bvalid, :2] + 1e-5), -1)
        assert inside.any(axis=1).all(), g
    assert np.all(blo[bvalid, 2] == pytest.approx(0.02)) and np.allclose(bhi[bvalid, 2], 0.88)


def test_navigable_is_the_procedural_grid_minus_cells_near_obstacles(house, scene):
    cfg = mesh_scene.navgrid_config(scene)
    nav = np.asarray(navgrid.navigable(scene.house, cfg))
    full = np.asarray(navgrid.navigable(house, navgrid.NavGridConfig(shape=cfg.shape)))
    assert not (nav & ~full).any()  # the boxes only ever add obstacles
    lost = np.argwhere(full & ~nav)
    assert len(lost) < 0.05 * full.sum()
    centres = house.bounds[:2] + (lost[:, ::-1] + 0.5) * cfg.resolution
    lo, hi = house.box_pos - house.box_half, house.box_pos + house.box_half
    blocking = np.asarray(navgrid.blocking_boxes(house, navgrid.NavGridConfig()))
    d = np.asarray(navgrid.rect_distance(
        jnp.asarray(centres)[:, None], jnp.concatenate([lo[blocking, :2], hi[blocking, :2]], -1)))
    assert np.all(d.min(axis=1) <= cfg.agent_radius + scene.spec.cell * np.sqrt(2) + 1e-6)


def test_a_wall_blocks_and_a_free_step_moves_025(scene_world):
    step = jax.jit(step_pose)
    # bedroom, facing the west wall (inner face x = 0.1) from 0.35 m: the step would overlap it
    pose = jnp.array([0.1 + 0.35, 2.0, np.pi], jnp.float32)
    new, blocked = step(scene_world, pose, jnp.int32(MOVE_FORWARD))
    assert bool(blocked) and np.allclose(new[:2], pose[:2])  # yaw pi comes back as -pi
    free = jnp.array([1.5, 2.0, 0.0], jnp.float32)
    new, blocked = step(scene_world, free, jnp.int32(MOVE_FORWARD))
    assert not bool(blocked)
    np.testing.assert_allclose(np.asarray(new), [1.75, 2.0, 0.0], atol=1e-5)
    new, blocked = step(scene_world, pose, jnp.int32(TURN_LEFT))
    assert not bool(blocked) and np.isclose(float(new[2]), -np.pi + np.pi / 6, atol=1e-5)


def test_scene_mjcf_collides_in_plain_mujoco(scene):
    m = mujoco.MjModel.from_xml_string(mesh_scene.scene_to_mjcf(scene))
    d = mujoco.MjData(m)
    slots = geom_slots(m)
    assert (slots >= 0).sum() == scene.spec.max_boxes
    for x, want in ((0.2, True), (1.5, False)):  # into the west wall / the open bedroom
        d.qpos[:] = [x, 2.0, 0.0]
        mujoco.mj_forward(m, d)
        hits = [c for c in d.contact[:d.ncon] if c.dist < 0]
        assert bool(hits) == want


# ---------------------------------------------------------------- habitat episodes


@pytest.fixture(scope="module")
def exported(house, tmp_path_factory):
    """The toy house's episodes as export writes them, with every view point in the file."""
    out = tmp_path_factory.mktemp("episodes")
    cfg = EpisodeConfig(episodes_per_house=4, house_batch=1)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(export, "MAX_VIEW_POINTS", 100_000)
        paths = export.export_world(0, out, split="hm3d-like", house=house, cfg=cfg)
    eps = make_episodes("hm3d-like", 0, [0], cfg, houses=[house])
    return paths, eps


def test_episodes_load_back_in_the_mujoco_frame(exported):
    paths, eps = exported
    grid = np.load(paths["episodes"].parent / "navgrid.npz")
    loaded = habitat_episodes.load_habitat_episodes(paths["episodes"], grid["navigable"],
                                              grid["origin"], float(grid["resolution"]))
    ok = eps.feasible
    np.testing.assert_allclose(loaded.start_pose[:, :2], eps.start_pose[ok, :2], atol=1e-6)
    dyaw = np.angle(np.exp(1j * (loaded.start_pose[:, 2] - eps.start_pose[ok, 2])))
    np.testing.assert_allclose(dyaw, 0.0, atol=1e-6)
    assert loaded.goal_text == [t for t, f in zip(eps.goal_text, ok) if f]
    np.testing.assert_array_equal(loaded.category, eps.category[ok])
    # every view point is in the file, so the fields are the generator's own
    np.testing.assert_allclose(loaded.d0, eps.d0[ok], rtol=1e-6)
    np.testing.assert_allclose(loaded.file_d0, eps.d0[ok], rtol=1e-6)
    np.testing.assert_allclose(loaded.goal_field, eps.goal_field[ok], rtol=1e-6)


def test_episodes_on_the_scene_grid(exported, scene):
    paths, eps = exported
    cfg = mesh_scene.navgrid_config(scene)
    nav = navgrid.navigable(scene.house, cfg)
    loaded = habitat_episodes.load_habitat_episodes(paths["episodes"], nav, scene.house.bounds[:2])
    assert loaded.goal_field.shape[1:] == cfg.shape
    # fewer navigable cells near obstacles: slightly longer, never shorter, paths
    assert np.all(np.isfinite(loaded.d0))
    assert np.all(loaded.d0 >= loaded.file_d0 - 0.15) and np.all(loaded.d0 <= loaded.file_d0 + 0.5)


def test_episode_file_errors(tmp_path, exported):
    paths, _ = exported
    with gzip.open(paths["episodes"], "rt") as f:
        doc = json.load(f)
    doc["goals_by_category"] = {}
    bad = tmp_path / "bad.json.gz"
    with gzip.open(bad, "wt") as f:
        json.dump(doc, f)
    nav = np.ones((40, 60), bool)
    with pytest.raises(ValueError, match="no goals under goals_by_category"):
        habitat_episodes.load_habitat_episodes(bad, nav, [0.0, 0.0])
    with pytest.raises(ValueError, match="episode file not found"):
        habitat_episodes.load_habitat_episodes(tmp_path / "none.json.gz", nav, [0.0, 0.0])
    # HM3D v2's layout: a split file without episodes, and a per-scene file that lacks a field
    split = tmp_path / "val" / "val.json.gz"
    (split.parent / "content").mkdir(parents=True)
    for path, d in ((split, dict(doc, episodes=[])),
                    (split.parent / "content" / "house_00000.json.gz", dict(doc, episodes=[]))):
        with gzip.open(path, "wt") as f:
            json.dump(d, f)
    with pytest.raises(ValueError, match=r"val.json.gz: no episodes \(nor in content"):
        habitat_episodes.scene_ids(split)
    with gzip.open(split.parent / "content" / "house_00000.json.gz", "wt") as f:
        json.dump(dict(doc, episodes=[{k: v for k, v in e.items() if k != "start_position"}
                                      for e in doc["episodes"]]), f)
    with pytest.raises(ValueError, match=r"house_00000.json.gz.*missing field 'start_position'"):
        habitat_episodes.load_habitat_episodes(split, nav, [0.0, 0.0])


def test_per_scene_episode_files_read_as_one(tmp_path, exported, scene):
    """A split file and its content/{scene}.json.gz hold the episodes of one file: the same
    rows, also when the scene's own file is read alone (``scene_id``) beside another's."""
    paths, _ = exported
    with gzip.open(paths["episodes"], "rt") as f:
        doc = json.load(f)
    split = tmp_path / "val" / "val.json.gz"
    (split.parent / "content").mkdir(parents=True)
    sid = doc["episodes"][0]["scene_id"]
    other = dict(doc, episodes=[dict(e, scene_id="hm3d/val/00009-other/other.basis.glb")
                                for e in doc["episodes"]], goals_by_category={})
    for path, d in ((split, dict(doc, episodes=doc["episodes"][:1])),
                    (split.parent / "content" / f"{Path(sid).name.split('.')[0]}.json.gz",
                     dict(doc, episodes=doc["episodes"][1:])),
                    (split.parent / "content" / "other.json.gz", other)):
        with gzip.open(path, "wt") as f:
            json.dump(d, f)
    nav = navgrid.navigable(scene.house, mesh_scene.navgrid_config(scene))
    whole = habitat_episodes.load_habitat_episodes(paths["episodes"], nav, scene.house.bounds[:2])
    assert habitat_episodes.scene_ids(split) == [sid, other["episodes"][0]["scene_id"]]
    parts = habitat_episodes.load_habitat_episodes(split, nav, scene.house.bounds[:2],
                                                   scene_id=sid)
    assert parts.episode_id == whole.episode_id
    np.testing.assert_array_equal(parts.start_pose, whole.start_pose)
    np.testing.assert_array_equal(parts.goal_field, whole.goal_field)


# ---------------------------------------------------------------- the episode loop on a scene


def test_ofjax_run_on_a_mesh_scene(scene_files, exported, tmp_path, capsys):
    from experiments import cli
    paths, eps = exported
    files = scene_files["glb"]
    out = tmp_path / "run"
    argv = ["run", "--scene", str(files["mesh"]), "--semantics", str(files["semantics"]),
            "--episodes-file", str(paths["episodes"]), "--out", str(out), "--episodes", "2",
            "--max-steps", "8", "--resolution", "32x24", "--plots", "1", "--no-progress"]
    assert cli.main(argv) == 0
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    summary = json.loads((out / "summary.json").read_text())
    feasible = [i for i in range(len(eps.feasible)) if eps.feasible[i]][:2]
    assert [r["episode_id"] for r in rows] == [eps.episode_id[i] for i in feasible]
    assert [r["object_category"] for r in rows] == [eps.goal_text[i] for i in feasible]
    for r, i in zip(rows, feasible):
        assert 1 <= r["num_steps"] <= 8 and r["scene_id"] == eps.scene_id[i]
        assert r["geodesic_distance"] >= float(eps.d0[i]) - 0.15  # the scene's own grid
    assert summary["episodes"] == 2 and (out / "trajectories" / "episode_0000.png").exists()
    assert "vlm=oracle" in capsys.readouterr().out


def test_a_scene_past_the_brute_force_cap_runs_on_the_bvh(scene_files, exported, tmp_path,
                                                          monkeypatch):
    """A scene with more triangles than the brute-force caster takes renders in the loop with
    the BVH caster (``objectnav.scene_mesh``): the same episodes give the same rows."""
    from experiments import cli
    from experiments.eval import runner
    from sims import bvh, objectnav
    paths, _ = exported
    files = scene_files["glb"]
    argv = ["run", "--scene", str(files["mesh"]), "--semantics", str(files["semantics"]),
            "--episodes-file", str(paths["episodes"]), "--episodes", "2", "--max-steps", "8",
            "--resolution", "32x24", "--plots", "0", "--no-progress"]  # the run test's program
    assert cli.main(argv + ["--out", str(tmp_path / "brute")]) == 0
    monkeypatch.setattr(objectnav, "BRUTE_FORCE_TRIANGLES", 100)
    cfg = runner.RunConfig(scene=str(files["mesh"]), semantics=str(files["semantics"]),
                           episodes_file=str(paths["episodes"]), episodes=2)
    assert isinstance(runner.scene_inputs(cfg)[0].mesh, bvh.BVHScenes)
    assert cli.main(argv + ["--out", str(tmp_path / "bvh")]) == 0
    rows = {k: [json.loads(line) for line in (tmp_path / k / "results.jsonl").read_text()
                .splitlines()] for k in ("brute", "bvh")}
    keys = ("episode_id", "success", "num_steps", "path_length", "distance_to_goal",
            "collisions", "failure_mode")
    assert [[r[k] for k in keys] for r in rows["bvh"]] == [[r[k] for k in keys]
                                                           for r in rows["brute"]]


def test_scene_episodes_share_one_mesh(scene_files, exported):
    """The mesh rides once for all episodes (unmapped under the loop's vmap), not once each."""
    from experiments.eval import batches, runner
    paths, _ = exported
    files = scene_files["glb"]
    cfg = runner.RunConfig(scene=str(files["mesh"]), semantics=str(files["semantics"]),
                           episodes_file=str(paths["episodes"]), episodes=2, vlm="oracle,constant")
    truth, start, meta, _ = runner.scene_inputs(cfg)
    assert truth.mesh.tri.ndim == 3 and truth.house.box_pos.shape[0] == len(meta) == 2
    both, _, meta2, _ = runner.with_variants(truth, start, meta, cfg.variants(),
                                             cfg.manager_params())
    batch = batches.take_rows(both, slice(0, 4), 5)
    assert batch.mesh is truth.mesh and batch.goal.shape == (5,) and len(meta2) == 4


def test_ofjax_run_scene_flags_go_together(scene_files, capsys):
    from experiments import cli
    assert cli.main(["run", "--scene", str(scene_files["glb"]["mesh"])]) == 2
    assert "go together" in capsys.readouterr().err
    assert cli.main(["run", "--scene", "nowhere.glb", "--semantics", "x.json",
                     "--episodes-file", "e.json.gz"]) == 2
    assert "nowhere.glb: mesh file not found" in capsys.readouterr().err
