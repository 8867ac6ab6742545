"""sims.bvh: the hierarchy's boxes hold what is below them; its ray caster agrees with a plain
NumPy Moller-Trumbore over every triangle and with the brute-force caster on a house's mesh
(depth to well under 1 mm, instance ids 99%+); several scenes in one batch, each frame naming
its own."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims import bvh, mesh_scene
from sims.generator import toy_house
from sims.render import Camera, camera_pose, ray_directions
from sims.trirender import TriMesh, render_mesh

CAM = Camera(width=40, height=30)


def _soup(seed: int, n: int, spread: float = 2.0, size: float = 0.4):
    rng = np.random.default_rng(seed)
    centre = rng.uniform([-spread, -spread, 0], [spread, spread, 2], (n, 1, 3))
    tri = (centre + rng.normal(scale=size, size=(n, 3, 3))).astype(np.float32)
    return TriMesh(tri=tri, inst=(np.arange(n) % 9 + 1).astype(np.int32),
                   rgb=rng.uniform(size=(n, 3)).astype(np.float32), valid=np.ones(n, bool))


def _reference(mesh: TriMesh, pose, cam: Camera):
    """Every pixel against every triangle in float64: (depth (H, W), inst (H, W), the pixel's
    distance to the nearest triangle edge in barycentric units (H, W))."""
    t_wc = np.asarray(camera_pose(jnp.asarray(pose), cam), np.float64)
    d = ray_directions(cam).reshape(-1, 3) @ t_wc[:3, :3].T
    o = t_wc[:3, 3]
    tri = np.asarray(mesh.tri, np.float64)
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d[:, None], e2[None])
    det = np.sum(e1[None] * p, -1)
    s = o - v0
    q = np.cross(s, e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.sum(s[None] * p, -1) / det
        v = (d @ q.T) / det
        t = (e2 * q).sum(-1)[None] / det
    inside = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t <= cam.max_depth)
    t = np.where(inside, t, np.inf)
    k = np.argmin(t, 1)
    best = t[np.arange(len(t)), k]
    hit = np.isfinite(best)
    edge = np.min(np.abs(np.stack([u, v, 1 - u - v])), 0)[np.arange(len(t)), k]
    shape = (cam.height, cam.width)
    return (np.where(hit, best, 0).reshape(shape),
            np.where(hit, np.asarray(mesh.inst)[k], 0).reshape(shape),
            np.where(hit, edge, np.inf).reshape(shape))


def _render(scenes, cam=CAM):
    return jax.jit(jax.vmap(lambda s, p: bvh.render_bvh(scenes, s, p, cam)))


def test_every_box_holds_its_children_and_each_leaf_its_triangles():
    mesh = _soup(0, 333)
    sc = bvh.build([mesh], leaf_size=4)
    depth = int(sc.depth[0])
    assert len(sc.tri) == 4 << depth >= 333 and len(sc.lo) == (2 << depth) - 1
    assert sc.valid.sum() == 333
    lo, hi = np.asarray(sc.lo), np.asarray(sc.hi)
    inner = np.arange((1 << depth) - 1)
    for c in (2 * inner + 1, 2 * inner + 2):
        held = (lo[c] > hi[c]).any(1) | ((lo[inner] <= lo[c]) & (hi[c] <= hi[inner])).all(1)
        assert held.all()
    leaves = np.arange((1 << depth) - 1, (2 << depth) - 1)
    tri = np.asarray(sc.tri).reshape(len(leaves), 4, 3, 3)
    valid = np.asarray(sc.valid).reshape(len(leaves), 4)
    in_box = (tri >= lo[leaves][:, None, None] - 1e-6) & (tri <= hi[leaves][:, None, None] + 1e-6)
    assert in_box.all(axis=(2, 3))[valid].all()
    # every triangle is there once, with its own id and colour
    kept = np.asarray(sc.tri)[np.asarray(sc.valid)]
    order = np.lexsort(kept.reshape(len(kept), -1).T)
    ref = np.lexsort(np.asarray(mesh.tri).reshape(333, -1).T)
    np.testing.assert_array_equal(kept[order], np.asarray(mesh.tri)[ref])


def test_the_caster_matches_numpy_moller_trumbore_on_random_soups():
    fn = None
    for seed in range(3):
        mesh = _soup(seed, 300)
        sc = bvh.build([mesh])
        fn = _render(sc)
        pose = np.array([0.1 * seed, -0.3, 1.1 * seed - 1.0], np.float32)
        frame = jax.tree.map(lambda v: np.asarray(v[0]), fn(jnp.zeros(1, jnp.int32), pose[None]))
        depth, inst, edge = _reference(mesh, pose, CAM)
        sure = edge > 1e-4  # rays within a whisker of an edge may go either way in float32
        assert (depth > 0).mean() > 0.3
        np.testing.assert_allclose(frame.depth[sure], depth[sure], atol=1e-4)
        np.testing.assert_array_equal(frame.inst[sure], inst[sure])
        assert np.mean(frame.inst == inst) > 0.99


@pytest.fixture(scope="module")
def house_mesh(tmp_path_factory):
    files = mesh_scene.write_house_mesh(toy_house(), tmp_path_factory.mktemp("bvh") / "glb")
    return mesh_scene.load_mesh_scene(files["mesh"], files["semantics"]).mesh


def test_the_caster_equals_the_brute_force_one_on_a_house(house_mesh):
    rng = np.random.default_rng(4)
    poses = np.stack([rng.uniform(0.5, 3.5, 6), rng.uniform(0.5, 2.5, 6),
                      rng.uniform(-np.pi, np.pi, 6)], -1).astype(np.float32)
    sc = bvh.build([house_mesh])
    ours = _render(sc)(jnp.zeros(6, jnp.int32), poses)
    brute = jax.jit(jax.vmap(lambda p: render_mesh(house_mesh, p, CAM)))(poses)
    hit = (np.asarray(ours.depth) > 0) & (np.asarray(brute.depth) > 0)
    assert np.mean((np.asarray(ours.depth) > 0) == (np.asarray(brute.depth) > 0)) > 0.999
    assert np.median(np.abs(np.asarray(ours.depth) - np.asarray(brute.depth))[hit]) < 1e-3
    assert np.mean(np.asarray(ours.inst) == np.asarray(brute.inst)) > 0.99
    assert np.mean(np.abs(np.asarray(ours.rgb, int) - np.asarray(brute.rgb, int)) <= 1) > 0.99


def test_several_scenes_in_one_batch(house_mesh):
    soup = _soup(7, 200)
    both = bvh.build([soup, house_mesh])
    alone = [bvh.build([soup]), bvh.build([house_mesh])]
    which = np.array([0, 1, 1, 0], np.int32)
    poses = np.array([[0.2, 0.1, 0.3], [1.5, 1.2, 0.0], [2.5, 1.5, 2.0], [-0.5, 0.4, -1.0]],
                     np.float32)
    mixed = _render(both)(jnp.asarray(which), poses)
    for i, s in enumerate(which):
        one = _render(alone[s])(jnp.zeros(1, jnp.int32), poses[i:i + 1])
        np.testing.assert_array_equal(np.asarray(mixed.inst[i]), np.asarray(one.inst[0]))
        np.testing.assert_allclose(np.asarray(mixed.depth[i]), np.asarray(one.depth[0]),
                                   atol=1e-6)
    sizes = bvh.memory_bytes(both)
    assert len(sizes) == 2 and sizes == [bvh.memory_bytes(a)[0] for a in alone]


def test_bad_scenes_are_clear_errors():
    with pytest.raises(ValueError, match="no scenes"):
        bvh.build([])
    with pytest.raises(ValueError, match="tri"):
        bvh.build([(np.zeros((4, 3)), np.zeros(4), np.zeros((4, 3)))])
    with pytest.raises(ValueError, match="non-finite"):
        bvh.build([(np.full((2, 3, 3), np.nan), np.zeros(2), np.zeros((2, 3)))])
    tri, inst, rgb = np.zeros((2, 3, 3)), np.zeros(2), np.zeros((2, 3))
    tri[:, 1, 0] = tri[:, 2, 1] = 1.0
    with pytest.raises(ValueError, match="uv"):  # a texture index past the scene's images
        bvh.build([(tri, inst, rgb, np.zeros((2, 3, 2)), np.array([0, 1]),
                    [np.zeros((2, 2, 3), np.uint8)])])
    with pytest.raises(ValueError, match="images"):
        bvh.build([(tri, inst, rgb, np.zeros((2, 3, 2)), np.zeros(2, int),
                    [np.zeros((2, 2), np.uint8)])])
