"""The box ray caster against plain MuJoCo's mj_ray, the mjx.ray reference and camera geometry."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from poses import free_poses
from sims.generator import generate_house
from sims.house import House, HouseSpec, empty_house, stack_houses
from sims.mjcf import house_to_mjcf
from sims.raycast import cast_rays
from sims.render import (Camera, camera_pose, geom_slots, intrinsics, ray_directions, render,
                         render_mjx_reference, visible_instances)

SPEC = HouseSpec()
CAM = Camera(width=40, height=30)


def _render(cam):
    return jax.jit(lambda h, p: render(h, p, cam, chunk=16))


def _mj_ray_frame(house: House, pose, cam):
    """z-depth (H, W) and instance ids (H, W) from plain MuJoCo mj_ray on the house's MJCF."""
    m = mujoco.MjModel.from_xml_string(house_to_mjcf(house, cam.hfov_deg, cam.width, cam.height))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    agent = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "agent")
    slots = geom_slots(m)
    t_wc = np.asarray(camera_pose(pose, cam), np.float64)
    geom = np.zeros(1, np.int32)
    depth, inst = [], []
    for v in ray_directions(cam).reshape(-1, 3).astype(np.float64):
        # (x, y, 1) directions: mj_ray's distance is in units of |vec|, i.e. already z-depth
        z = mujoco.mj_ray(m, d, t_wc[:3, 3], t_wc[:3, :3] @ v, None, 1, agent, geom)
        hit = geom[0] >= 0 and z <= cam.max_depth
        depth.append(z if hit else 0.0)
        inst.append(house.box_inst[slots[geom[0]]] if hit else 0)
    shape = (cam.height, cam.width)
    return np.reshape(depth, shape), np.reshape(inst, shape)


@pytest.fixture(scope="module")
def houses():
    return [generate_house(seed, SPEC) for seed in (3, 11)]


def test_intrinsics_and_rays():
    cam = Camera()
    k = intrinsics(cam)
    f = 640 / (2 * np.tan(np.deg2rad(79.0) / 2))
    np.testing.assert_allclose(k, [[f, 0, 320], [0, f, 240], [0, 0, 1]], rtol=1e-6)
    # every ray projects back onto its own pixel centre
    rays = ray_directions(CAM)
    uv = rays @ intrinsics(CAM).T
    v, u = np.mgrid[:CAM.height, :CAM.width]
    np.testing.assert_allclose(uv[..., 0], u + 0.5, atol=1e-4)
    np.testing.assert_allclose(uv[..., 1], v + 0.5, atol=1e-4)
    assert ray_directions(CAM) is rays  # computed once per camera


def test_camera_pose_axes():
    t = np.asarray(camera_pose(jnp.array([1.0, 2.0, np.pi / 2]), CAM))
    np.testing.assert_allclose(t[:3, 2], [0, 1, 0], atol=1e-6)  # optical axis along yaw
    np.testing.assert_allclose(t[:3, 0], [1, 0, 0], atol=1e-6)  # right
    np.testing.assert_allclose(t[:3, 1], [0, 0, -1], atol=1e-6)  # image down = world down
    np.testing.assert_allclose(t[:, 3], [1, 2, 0.88, 1], atol=1e-6)


def test_matches_mj_ray(houses):
    """Depth within 1 mm and identical instance ids on every pixel (no edge pixels skipped)."""
    fn = _render(CAM)
    for i, house in enumerate(houses):
        for pose in free_poses(house, 3, seed=i):
            frame = fn(house, jnp.asarray(pose))
            depth, inst = _mj_ray_frame(house, pose, CAM)
            np.testing.assert_allclose(np.asarray(frame.depth), depth, atol=1e-3)
            np.testing.assert_array_equal(np.asarray(frame.inst), inst)
            assert (depth > 0).mean() > 0.5  # the test sees the house, not just background


def test_matches_mjx_reference(houses):
    house, cam = houses[0], Camera(width=32, height=24)
    m = mujoco.MjModel.from_xml_string(house_to_mjcf(house, cam.hfov_deg, cam.width, cam.height))
    mm = mjx.put_model(m)
    md = mjx.kinematics(mm, mjx.make_data(mm))
    ref = jax.jit(lambda p: render_mjx_reference(mm, md, p, cam, jnp.asarray(house.box_inst)))
    fast = _render(cam)
    for pose in free_poses(house, 2, seed=7):
        a, b = fast(house, jnp.asarray(pose)), ref(jnp.asarray(pose))
        np.testing.assert_allclose(np.asarray(a.depth), np.asarray(b.depth), atol=1e-3)
        np.testing.assert_array_equal(np.asarray(a.inst), np.asarray(b.inst))


def _single_box_house(pos, half, rgba=(0.8, 0.6, 0.4, 1.0), inst=5) -> House:
    fields = empty_house(HouseSpec(max_boxes=4))
    fields["box_pos"][1], fields["box_half"][1] = pos, half
    fields["box_rgba"][1], fields["box_inst"][1], fields["box_valid"][1] = rgba, inst, True
    return House(**fields)


@pytest.mark.parametrize("x_face", [2.0, 4.9])
def test_wall_facing_camera_has_constant_z_depth(x_face):
    house = _single_box_house((x_face + 0.1, 0.0, 1.0), (0.1, 50.0, 50.0))
    frame = _render(CAM)(house, jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(frame.depth), x_face, atol=1e-5)
    assert (np.asarray(frame.inst) == 5).all()
    # the rays to the corners are longer than the z-depth
    corner = ray_directions(CAM)[0, 0]
    assert np.linalg.norm(corner) * x_face > x_face * 1.2


def test_beyond_max_depth_is_background():
    frame = _render(CAM)(_single_box_house((5.2, 0.0, 1.0), (0.1, 50.0, 50.0)), jnp.zeros(3))
    assert (np.asarray(frame.depth) == 0).all() and (np.asarray(frame.inst) == 0).all()
    assert len(np.unique(np.asarray(frame.rgb).reshape(-1, 3), axis=0)) == 1


def test_shading_by_face():
    """The same white box is brighter on its lit top than on its side; misses are background."""
    house = _single_box_house((2.0, 0.0, 0.2), (0.5, 0.5, 0.2), rgba=(1, 1, 1, 1))
    frame = _render(CAM)(house, jnp.zeros(3))
    rgb, depth = np.asarray(frame.rgb).astype(int), np.asarray(frame.depth)
    # rows 20-22 see the top face (z 0.4 at x 1.5-2.5), rows 23-28 the -x side face
    top, side = rgb[21, CAM.width // 2], rgb[26, CAM.width // 2]
    assert depth[21, CAM.width // 2] > 0 and depth[26, CAM.width // 2] > 0
    assert top.sum() > side.sum() > 0
    assert (depth[0] == 0).all() and (rgb[0] == rgb[0, 0]).all()


def test_matches_reference_primitive(houses):
    """The separable slab test equals sims/raycast.cast_rays on the same (x, y, 1) rays."""
    house, pose = houses[1], jnp.asarray(free_poses(houses[1], 1, seed=3)[0])
    frame = _render(CAM)(house, pose)
    t_wc = camera_pose(pose, CAM)
    dirs = jnp.asarray(ray_directions(CAM)).reshape(-1, 3) @ t_wc[:3, :3].T
    lo, hi = house.box_pos - house.box_half, house.box_pos + house.box_half
    t, box = cast_rays(lo, hi, house.box_valid, jnp.broadcast_to(t_wc[:3, 3], dirs.shape), dirs,
                       CAM.max_depth)
    hit = np.isfinite(np.asarray(t))
    np.testing.assert_allclose(np.asarray(frame.depth).ravel(), np.where(hit, t, 0), atol=1e-5)
    np.testing.assert_array_equal(np.asarray(frame.inst).ravel(),
                                  np.where(hit, house.box_inst[np.asarray(box)], 0))


def test_vmap_over_houses_compiles_once(houses):
    traces = []

    def one(h, p):
        traces.append(1)
        return render(h, p, CAM, chunk=16)

    fn = jax.jit(jax.vmap(one))
    batch = stack_houses(houses)
    poses = np.stack([free_poses(h, 1, seed=5)[0] for h in houses])
    frames = fn(batch, jnp.asarray(poses))
    fn(stack_houses(houses[::-1]), jnp.asarray(poses[::-1]))
    assert len(traces) == 1
    for i, house in enumerate(houses):
        single = _render(CAM)(house, jnp.asarray(poses[i]))
        np.testing.assert_allclose(np.asarray(frames.depth[i]), np.asarray(single.depth), atol=1e-6)
        np.testing.assert_allclose(np.asarray(frames.rgb[i]), np.asarray(single.rgb), atol=1)


@pytest.mark.parametrize("block,sector", [(3, 1), (16, 8), (4, 7)])
def test_sector_path_equals_all_boxes_path(block, sector):
    """Testing only each sector's candidates gives the every-box result bit for bit, vmapped over
    random houses and poses; block 3 or 4 makes every sector loop over several steps, sector 7
    leaves a part-filled last sector (48 columns)."""
    batch = [generate_house(seed, SPEC) for seed in (5, 8, 13)]
    stacked = jax.tree_util.tree_map(jnp.asarray, stack_houses(batch))
    poses = jnp.asarray(np.stack([free_poses(h, 1, seed=s)[0] for s, h in enumerate(batch)]))
    cam = Camera(width=48, height=36)
    fn = lambda blk: jax.jit(jax.vmap(lambda h, p: render(h, p, cam, block=blk, sector=sector)))
    cand, full = fn(block)(stacked, poses), fn(None)(stacked, poses)
    for name in ("depth", "inst", "rgb"):
        np.testing.assert_array_equal(np.asarray(getattr(cand, name)),
                                      np.asarray(getattr(full, name)), err_msg=name)
    assert (np.asarray(full.depth) > 0).mean() > 0.5


def test_visible_instances_matches_numpy():
    rng = np.random.default_rng(3)
    for num in (1, 5, 24, 32, 33, 70):
        inst = rng.integers(0, num + 3, (12, 9)).astype(np.int32)  # ids past num are ignored
        inst[rng.random(inst.shape) < 0.7] = 0
        want = np.isin(np.arange(1, num + 1), inst)
        got = np.asarray(jax.jit(visible_instances, static_argnums=1)(inst, num))
        np.testing.assert_array_equal(got, want)
    assert not np.asarray(visible_instances(np.zeros((4, 4), np.int32), 3)).any()
