"""sims.scan and `ofjax world render --scene`: a scan in HM3D's layout made here (a room with a
chair; the mesh, NAME.semantic.glb with per-object vertex colours and NAME.semantic.txt with a
comma in a name), rendered from habitat-frame poses: depth where the geometry says, the
semantic table's ids, and the same frame from the Y-up file and from its Z-up twin."""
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
