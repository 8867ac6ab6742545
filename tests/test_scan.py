"""sims.scan and `ofjax world render --scene`: a scan in HM3D's layout made here (a room with a
chair; the mesh, NAME.semantic.glb with per-object vertex colours and NAME.semantic.txt with a
comma in a name), rendered from habitat-frame poses: depth where the geometry says, the
semantic table's ids, and the same frame from the Y-up file and from its Z-up twin."""
import types

import numpy as np
import pytest

from experiments import cli
from sims import scan

WALL, CHAIR = (5, 0x112233), (7, 0xAA0000)


def _box(lo, hi):
    import trimesh
    box = trimesh.creation.box(extents=np.subtract(hi, lo))
    box.apply_translation(np.add(lo, hi) / 2)
    return np.asarray(box.vertices), np.asarray(box.faces)


def _write(path, parts, z_up: bool):
    """A GLB of (vertices in habitat's frame, faces, RGB colour) parts; ``z_up``: turned to a
    Z-up file as HM3D's raw files are (file = (x, -z, y)_habitat)."""
    import trimesh
    scene = trimesh.Scene()
    for k, (v, f, colour) in enumerate(parts):
        if z_up:
            v = np.stack([v[:, 0], -v[:, 2], v[:, 1]], -1)
        rgba = np.array([(colour >> 16) & 255, (colour >> 8) & 255, colour & 255, 255], np.uint8)
        mesh = trimesh.Trimesh(v, f, vertex_colors=np.tile(rgba, (len(v), 1)), process=False)
        scene.add_geometry(mesh, node_name=f"part{k}", geom_name=f"part{k}")
    scene.export(str(path), file_type="glb")


@pytest.fixture(scope="module", params=["y", "z"])
def scan_dir(request, tmp_path_factory):
    z_up = request.param == "z"
    d = tmp_path_factory.mktemp(f"scan_{request.param}")
    room = _box((-2, 0, -2), (2, 2.5, 2))
    chair = _box((-0.25, 0.25, -1.75), (0.25, 0.75, -1.25))  # 1.25 m ahead of the origin, -Z
    name = "room.basis.glb" if z_up else "room.glb"
    _write(d / name, [(*room, 0x808080), (*chair, 0x4060A0)], z_up)
    _write(d / "room.semantic.glb", [(*room, WALL[1]), (*chair, CHAIR[1])], z_up)
    (d / "room.semantic.txt").write_text(
        'HM3D Semantic Annotations\n'
        f'{WALL[0]},{WALL[1]:06X},"wall, painted",0\n{CHAIR[0]},{CHAIR[1]:06X},"chair",0\n')
    return d / name


def _render(scene, pose, tmp_path, extra=()):
    out = tmp_path / "frame"
    assert cli.main(["world", "render", "--scene", str(scene), f"--pose={pose}",
                     "--resolution", "33x25", "--hfov", "90", "--out", str(out), *extra]) in (
        0, None)
    return (np.load(out / "depth.npy"), np.load(out / "semantic.npy"))


def test_depth_and_ids_from_habitat_poses(scan_dir, tmp_path):
    # yaw 0 looks along -Z: the chair's face 1.25 m ahead, walls and ceiling around it
    depth, ids = _render(scan_dir, "0,0.5,0,0", tmp_path)
    assert depth.shape == (25, 33) and depth.dtype == np.float32 and ids.dtype == np.int32
    assert abs(depth[12, 16] - 1.25) < 1e-4 and ids[12, 16] == CHAIR[0]
    assert ids[0, 0] == WALL[0] and set(np.unique(ids)) == {WALL[0], CHAIR[0]}
    # z-depth of the far wall (z = -2) is 2 m at every pixel that sees it
    wall = (ids == WALL[0]) & (np.abs(depth - 2.0) < 1e-3)
    assert wall.sum() > 100
    # a quarter turn left looks along -X: the wall at x = -2, 2 m away, nothing else
    depth, ids = _render(scan_dir, f"0,0.5,0,{np.pi / 2}", tmp_path)
    assert abs(depth[12, 16] - 2.0) < 1e-4 and set(np.unique(ids)) == {WALL[0]}
    # beyond --max-depth nothing is hit (the floor is 0.5 m below: 0.68 m at the lowest row)
    depth, _ = _render(scan_dir, "0,0.5,0,0", tmp_path, ["--max-depth", "0.4"])
    assert (depth == 0).all()


def test_the_semantic_table_and_its_errors(tmp_path):
    p = tmp_path / "x.semantic.txt"
    p.write_text('header\n3,00FF00,"sofa, corner",2\n')
    assert scan.read_semantic_txt(p) == {0x00FF00: (3, "sofa, corner", 2)}
    p.write_text("header\n3,GREEN,sofa,2\n")
    with pytest.raises(ValueError, match="line 2"):
        scan.read_semantic_txt(p)
    p.write_text("header\n")
    with pytest.raises(ValueError, match="no object"):
        scan.read_semantic_txt(p)
    assert scan.file_up("a/b.basis.glb") == "z" and scan.file_up("a/b.glb") == "y"


def test_bad_render_requests_are_one_line_errors(scan_dir, tmp_path, capsys):
    out = str(tmp_path / "o")
    assert cli.main(["world", "render", "--scene", str(scan_dir), "--pose=0,0,0",
                     "--out", out]) == 2
    assert "X,Y,Z,YAW" in capsys.readouterr().err
    assert cli.main(["world", "render", "--pose=0,0,0", "--out", out]) == 2
    assert "--seed" in capsys.readouterr().err
    assert cli.main(["world", "render", "--scene", str(tmp_path / "none.glb"),
                     "--pose=0,1,0,0", "--out", out]) == 2
    assert "not found" in capsys.readouterr().err


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """`ofjax world export --mesh`: house 0 of hm3d-like seed 0 and its episodes, as a scan."""
    out = tmp_path_factory.mktemp("house")
    assert cli.main(["world", "export", "--seed", "0", "--out", str(out), "--mesh",
                     "--max-edge", "1.0"]) in (0, None)
    return out


def test_an_exported_house_renders_as_its_boxes(exported, tmp_path):
    """The house of `ofjax run` as a dense scan in HM3D's layout, rendered through `ofjax world
    render --scene` from a habitat-frame pose, gives the box renderer's z-depth and instance
    ids at the same pose."""
    import jax
    import jax.numpy as jnp
    from sims import episodes as ep_lib
    from sims.render import Camera, render

    out = exported
    name = out / "house_00000"
    for suffix in (".basis.glb", ".semantic.glb", ".semantic.txt"):
        assert (name.parent / (name.name + suffix)).is_file()
    assert (out / "episodes.json.gz").is_file()
    table = scan.read_semantic_txt(str(name) + ".semantic.txt")
    assert len(table) >= 10  # one row per object, distinct colours
    triangles = len(scan.load_scan(str(name) + ".basis.glb").tri)
    cfg = ep_lib.EpisodeConfig().for_split("hm3d-like")
    eps = ep_lib.make_episodes("hm3d-like", 0, [0], cfg)
    house = jax.tree.map(lambda v: np.asarray(v[0]), eps.houses)
    assert triangles > 12 * int(house.box_valid.sum())  # split: a scan's small triangles
    cam = Camera(width=40, height=30, hfov_deg=79.0, height_m=0.88, max_depth=5.0)
    checked = 0
    for n in np.flatnonzero(eps.feasible)[:1]:
        x, y, yaw = (float(v) for v in eps.start_pose[n])
        box = render(jax.tree.map(jnp.asarray, house), jnp.asarray([x, y, yaw]), cam)
        depth, ids = _render(str(name) + ".basis.glb", f"{x},0.88,{-y},{yaw - np.pi / 2}",
                             tmp_path,
                             ["--resolution", "40x30", "--hfov", "79", "--max-depth", "5"])
        both = (np.asarray(box.depth) > 0) & (depth > 0)
        assert both.mean() > 0.9
        assert np.median(np.abs(depth[both] - np.asarray(box.depth)[both])) < 1e-3
        assert (ids[both] == np.asarray(box.inst)[both]).mean() > 0.99
        checked += 1
    assert checked == 1


@pytest.mark.parametrize("flags", [["--max-edge", "0.5"], ["--mesh", "--max-edge", "-1"],
                                   ["--storeys", "2"], ["--mesh", "--storeys", "0"]])
def test_bad_export_requests_are_one_line_errors(flags, tmp_path, capsys):
    assert cli.main(["world", "export", "--seed", "0", "--out", str(tmp_path / "x"),
                     *flags]) == 2
    err = capsys.readouterr().err
    assert flags[-2] in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_floors_from_the_starts_and_the_mesh():
    """Starts group into floors by height; each floor's surface is the mesh's upward faces
    nearest it (not a table top, not the ceiling below); a cell without floor under it is no
    floor cell (a stairwell)."""
    from sims import mesh_scene
    from sims.mesh_scene import _box_triangles

    levels, floor = scan.floor_levels([3.02, 0.0, 0.05, 2.98, 3.0])
    np.testing.assert_allclose(levels, [0.05 / 2, 3.0])
    assert floor.tolist() == [1, 0, 0, 1, 1]
    assert scan.floor_levels([])[0].shape == (0,)
    # storey 0: a 4 x 4 m slab top at z = 0 and a table top at 0.7; storey 1: its slab top at
    # 3.0 with a 1 x 1 m stairwell at x, y in [1, 2] (four boxes round it), the ceiling below
    # at 2.6 (its box's upward face)
    lower = [_box_triangles([2, 2, -0.05], [2, 2, 0.05]),
             _box_triangles([3, 3, 0.68], [0.4, 0.4, 0.02]),
             _box_triangles([2, 2, 2.55], [2, 2, 0.05])]
    upper = [_box_triangles(c, h) for c, h in (
        ([0.5, 2, 2.95], [0.5, 2, 0.05]), ([3, 2, 2.95], [1, 2, 0.05]),
        ([1.5, 0.5, 2.95], [0.5, 0.5, 0.05]), ([1.5, 3, 2.95], [0.5, 1, 0.05]))]
    tris = np.concatenate(lower + upper)
    assert scan.floor_surface(tris, 0.05) == pytest.approx(0.0)
    assert scan.floor_surface(tris, 2.9) == pytest.approx(3.0)
    assert scan.floor_surface(tris, 10.0) == 10.0  # no face near: the height itself
    shifted = tris - np.array([0.0, 0.0, 3.0])
    cells = mesh_scene.floor_cells(shifted, [0.0, 0.0], 0.25, (16, 16))
    hole = np.zeros((16, 16), bool)
    hole[4:8, 4:8] = True  # y, x in [1, 2] m
    np.testing.assert_array_equal(cells, ~hole)
    flipped = shifted[:, ::-1]  # the other winding: the same floor
    np.testing.assert_array_equal(mesh_scene.floor_cells(flipped, [0.0, 0.0], 0.25, (16, 16)),
                                  ~hole)
    assert mesh_scene.floor_cells(tris, [0.0, 0.0], 0.25, (16, 16)).all()


def test_ofjax_run_on_an_exported_scan_reads_hm3d_layout(exported, tmp_path):
    """`ofjax run --scene NAME.basis.glb --episodes-file` with no --semantics: the objects come
    from NAME.semantic.glb and NAME.semantic.txt beside the scan, and the export's episodes
    run on it (its goals the box house's objects)."""
    import gzip
    import json
    from experiments.eval import runner

    scene, episodes = exported / "house_00000.basis.glb", exported / "episodes.json.gz"
    loaded = scan.load_scan_scene(scene)
    table = scan.read_semantic_txt(exported / "house_00000.semantic.txt")
    assert loaded.object_ids == tuple(sorted(obj for obj, _, _ in table.values()))
    cfg = runner.RunConfig(scene=str(scene), episodes_file=str(episodes), episodes=2)
    truth, _, meta, _ = runner.scene_inputs(cfg)
    assert len(meta) == 2
    out = tmp_path / "run"
    assert cli.main(["run", "--scene", str(scene), "--episodes-file", str(episodes),
                     "--episodes", "2", "--max-steps", "24", "--resolution", "32x24",
                     "--plots", "0", "--no-progress", "--out", str(out)]) == 0
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    with gzip.open(episodes, "rt") as f:
        listed = json.load(f)["episodes"]
    assert [r["episode_id"] for r in rows] == [e["episode_id"] for e in listed[:2]]
    for r, e in zip(rows, listed):
        assert r["object_category"] == e["object_category"]
        # the scan's own grid (from its occupancy) against the box house's
        assert abs(r["geodesic_distance"] - e["info"]["geodesic_distance"]) < 0.5


TEXELS = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 255]]], np.uint8)
# habitat's frame: a quad at z = -2 facing a camera at the origin, x in [-1, 1], y in [0, 2]
QUAD = (np.array([[-1, 2, -2], [1, 2, -2], [-1, 0, -2], [1, 0, -2]], np.float64),
        np.array([[0, 2, 1], [1, 2, 3]]))


def _textured_quad(path):
    """QUAD textured with the 2 x 2 image TEXELS (v up: the image's top row at the top)."""
    import trimesh
    from PIL import Image

    uv = np.array([[0, 1], [1, 1], [0, 0], [1, 0]], np.float64)
    trimesh.Trimesh(*QUAD, process=False, visual=trimesh.visual.TextureVisuals(
        uv=uv, image=Image.fromarray(TEXELS))).export(str(path), file_type="glb")
    return path


def test_a_textured_scan_renders_its_texels(tmp_path):
    """The BVH caster colours a hit from its triangle's texture at the hit's uv: a quad 2 m
    ahead textured with a 2 x 2 image shows each texel in its quarter of the view."""
    texels = TEXELS
    path = _textured_quad(tmp_path / "quad.glb")
    tri, inst, rgb, uvs, tex, images = scan.load_textured_scan(path)
    assert len(images) == 1 and (tex == 0).all() and uvs.shape == (2, 3, 2)
    out = tmp_path / "frame"
    assert cli.main(["world", "render", "--scene", str(path), "--pose=0,1,0,0",
                     "--resolution", "32x32", "--hfov", "90", "--out", str(out)]) in (0, None)
    import cv2
    seen = cv2.cvtColor(cv2.imread(str(out / "rgb.png")), cv2.COLOR_BGR2RGB).astype(int)
    # each quarter of the quad (pixels 12 and 20 are 0.5 m off its centre) shows its texel,
    # shaded: the same hue, the texel's brightest channels brightest
    for (row, col), want in {(12, 12): texels[0, 0], (12, 20): texels[0, 1],
                             (20, 12): texels[1, 0], (20, 20): texels[1, 1]}.items():
        got = seen[row, col]
        assert got.max() > 40, (row, col, got)
        assert (np.argsort(got)[-int((want > 0).sum()):] ==
                np.sort(np.flatnonzero(want))).all() or (want > 0).all(), (row, col, got)
        if not (want > 0).all():
            assert got[want == 0].max() < 0.2 * got.max(), (row, col, got)
        else:
            assert got.min() > 0.8 * got.max(), (row, col, got)


def test_the_loop_sees_a_scans_textures_as_world_render_does(tmp_path):
    """A textured scan run by the loop (``load_scan_scene`` -> ``objectnav.scene_mesh``) is
    coloured from its textures by the BVH caster: the frame the loop's ``look`` renders is the
    one `ofjax world render` writes for the same pose in habitat's frame, and not the flat
    per-face colours."""
    import cv2
    import jax.numpy as jnp
    from sims import objectnav
    from sims.bvh import BVHScenes
    from sims.render import Camera

    path = _textured_quad(tmp_path / "quad.glb")
    _write(tmp_path / "quad.semantic.glb", [(*QUAD, 0xFF0000)], z_up=False)
    (tmp_path / "quad.semantic.txt").write_text('HM3D Semantic Annotations\n1,FF0000,"chair",0\n')
    scene = scan.load_scan_scene(path)
    assert scene.textures is not None and (scene.textures[1] >= 0).any()
    textured = objectnav.scene_mesh(scene.mesh, scene.textures)
    assert isinstance(textured, BVHScenes)
    cam = Camera(width=32, height=32, hfov_deg=90.0, height_m=1.0, max_depth=100.0)
    pose = jnp.asarray([0.0, 0.0, np.pi / 2])  # habitat's origin looking along -Z
    frame, _ = objectnav.look(types.SimpleNamespace(mesh=textured, house=None, scene=None),
                              pose, cam)
    out = tmp_path / "frame"
    assert cli.main(["world", "render", "--scene", str(path), "--pose=0,1,0,0",
                     "--resolution", "32x32", "--hfov", "90", "--out", str(out)]) in (0, None)
    written = cv2.cvtColor(cv2.imread(str(out / "rgb.png")), cv2.COLOR_BGR2RGB)
    hit = np.asarray(frame.depth) > 0
    assert hit.mean() > 0.2
    same = np.abs(np.asarray(frame.rgb, int) - written.astype(int)).max(-1) <= 1
    assert same[hit].mean() > 0.99
    flat, _ = objectnav.look(types.SimpleNamespace(mesh=objectnav.scene_mesh(scene.mesh),
                                                   house=None, scene=None), pose, cam)
    assert (np.asarray(flat.rgb) != np.asarray(frame.rgb)).any(-1)[hit].mean() > 0.5


def _as_scene(exported_dir, root, folder: str, name: str) -> tuple[str, dict]:
    """The export in ``exported_dir`` as scan ``root/folder/name.basis.glb`` (its semantic
    files renamed with it), and its episode file with scene ids and goal keys as HM3D's name
    them (``hm3d/val/folder/name.basis.glb``; goals_by_category keyed ``name.basis.glb_cat``)."""
    import gzip
    import json
    import shutil

    (root / folder).mkdir(parents=True)
    for ext in ("basis.glb", "semantic.glb", "semantic.txt"):
        shutil.copy(exported_dir / f"house_00000.{ext}", root / folder / f"{name}.{ext}")
    with gzip.open(exported_dir / "episodes.json.gz", "rt") as f:
        doc = json.load(f)
    scene_id = f"hm3d/val/{folder}/{name}.basis.glb"
    for ep in doc["episodes"]:
        ep["scene_id"] = scene_id
    doc["goals_by_category"] = {k.replace("house_00000", f"{name}.basis.glb"): v
                                for k, v in doc["goals_by_category"].items()}
    return scene_id, doc


def test_ofjax_run_on_many_scans_in_one_batch(exported, tmp_path_factory, tmp_path):
    """`ofjax run --scenes-dir DIR --episodes-file EPS.json.gz`: each episode runs in the scan
    its scene_id names (found under DIR by the tail of its path) and on the floor it starts
    on, two scans of different sizes in one batch, the second of two storeys, from HM3D v2's
    layout (a split file without episodes, one content/{scene}.json.gz per scene with its own
    goals) as from one file over both scenes. The shortest-path agent reaches every goal (so
    each episode's physics, grid and goals are its own floor's), and an episode on the upper
    floor sees that floor, as `ofjax world render` draws it."""
    import dataclasses
    import gzip
    import json

    import jax
    import jax.numpy as jnp
    from experiments.eval import runner
    from sims import habitat_episodes, objectnav
    from sims.export import mujoco_to_habitat
    from sims.render import Camera

    def write(path, doc):
        path.parent.mkdir(parents=True, exist_ok=True)
        with gzip.open(path, "wt") as f:
            json.dump(doc, f)

    other = tmp_path_factory.mktemp("house1")
    assert cli.main(["world", "export", "--seed", "1", "--out", str(other), "--mesh",
                     "--max-edge", "1.0", "--storeys", "2"]) in (0, None)
    root = tmp_path / "scenes"
    ids, docs = zip(*(_as_scene(src, root, f"0000{k}-scan{k}", f"scan{k}")
                      for k, src in enumerate((exported, other))))

    def nearest(eps):  # the shortest-path agent's shortest run
        return min(eps, key=lambda e: e["info"]["geodesic_distance"])

    # the first scan's two shortest episodes, and the shortest of each floor of the second
    rise = max(e["start_position"][1] for e in docs[1]["episodes"])
    assert rise > 2.0
    shortest = [sorted(docs[0]["episodes"], key=lambda e: e["info"]["geodesic_distance"])[:2],
                [nearest([e for e in docs[1]["episodes"] if (e["start_position"][1] > 1) == up])
                 for up in (False, True)]]
    episodes = tmp_path / "v2" / "val" / "val.json.gz"  # written in reverse: read sorted
    for k in (1, 0):
        write(episodes.parent / "content" / f"scan{k}.json.gz", dict(docs[k], episodes=shortest[k]))
    write(episodes, dict(docs[0], episodes=[], goals_by_category={}))
    merged = dict(docs[0], episodes=shortest[0] + shortest[1],
                  goals_by_category={**docs[0]["goals_by_category"],
                                     **docs[1]["goals_by_category"]})
    write(tmp_path / "one.json.gz", merged)
    assert habitat_episodes.scene_ids(episodes) == list(ids)
    assert habitat_episodes.scene_ids(tmp_path / "one.json.gz") == list(ids)

    cfg = runner.RunConfig(scenes_dir=str(root), episodes_file=str(episodes), episodes=4)
    assert [p for p, _ in runner.scene_paths(cfg)] == [
        str(root / f"0000{k}-scan{k}" / f"scan{k}.basis.glb") for k in (0, 1)]
    truth, start, meta, _ = runner.scene_inputs(cfg)
    assert np.asarray(truth.scene).tolist() == [0, 0, 1, 2]  # the second scan's two floors
    # the upper floor's goal field reaches its own goals only (a view point of the floor below
    # would shorten it): the file's geodesic distance, up to the grid's
    file_d0 = [e["info"]["geodesic_distance"] for e in merged["episodes"]]
    assert all(-0.15 <= m["geodesic_distance"] - d <= 0.5 for m, d in zip(meta, file_d0))
    assert [m["scene_id"] for m in meta] == [ids[0]] * 2 + [ids[1]] * 2
    assert [m["episode_id"] for m in meta] == [e["episode_id"] for e in merged["episodes"]]
    one = runner.scene_inputs(dataclasses.replace(cfg, episodes_file=str(tmp_path / "one.json.gz")))
    np.testing.assert_array_equal(one[1], start)
    np.testing.assert_array_equal(one[0].goal_field, truth.goal_field)
    first = runner.scene_inputs(dataclasses.replace(cfg, episodes=2))  # the first scan holds them
    assert first[0].scene is None and [m["scene_id"] for m in first[2]] == [ids[0]] * 2

    # the episode on the second scan's upper floor sees that floor: the loop's frame against
    # world render's
    cam = Camera(width=32, height=24)
    pose = jnp.asarray(start[3])
    frame, _ = objectnav.look(jax.tree.map(lambda a: a[3], truth.replace(mesh=None)).replace(
        mesh=truth.mesh), pose, cam)
    x, y, z = mujoco_to_habitat(np.array([start[3][0], start[3][1], rise + cam.height_m]))
    yaw = float(start[3][2]) - np.pi / 2  # MuJoCo yaw 0 looks along +x, habitat's along -Z
    out = tmp_path / "frame"
    assert cli.main(["world", "render", "--scene", str(root / "00001-scan1" / "scan1.basis.glb"),
                     f"--pose={x},{y},{z},{yaw}", "--resolution", "32x24", "--hfov",
                     str(cam.hfov_deg), "--out", str(out)]) in (0, None)
    depth, seen = np.load(out / "depth.npy"), np.asarray(frame.depth)
    hit = (depth > 0) & (depth < cam.max_depth - 0.05)  # the loop's camera reads 0 beyond
    assert hit.mean() > 0.3
    assert np.median(np.abs(seen - depth)[hit]) < 1e-3

    out = tmp_path / "run"
    assert cli.main(["run", "--scenes-dir", str(root), "--episodes-file", str(episodes),
                     "--episodes", "4", "--method", "gt_path", "--max-steps", "120",
                     # the BVH caster on the CPU: ~2,000 rays/s in the loop
                     "--resolution", "16x16", "--plots", "0", "--no-progress",
                     "--out", str(out)]) == 0
    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    assert sorted(r["scene_id"] for r in rows) == sorted([ids[0]] * 2 + [ids[1]] * 2)
    assert all(r["success"] for r in rows), [(r["scene_id"], r["failure_mode"]) for r in rows]
