"""MJCF export and the batched MJX agent physics, checked against plain MuJoCo."""
import mujoco
import numpy as np
import pytest

import jax
import jax.numpy as jnp

from sims.generator import generate_house, toy_house
from sims.house import HouseSpec, stack_houses
from sims.mjcf import AGENT_CLEARANCE, AGENT_HEIGHT, AGENT_RADIUS, fovy_deg, house_to_mjcf, \
    template_xml
from sims.navgrid import NavGridConfig, cell_centers, navigable
from sims.world import (MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, World, collides, collides_mjx,
                        step_pose)

SPEC = HouseSpec()
G = SPEC.max_boxes
T = 120  # steps of every walk (one scan length, so one compile for all tests)


@pytest.fixture(scope="module")
def world():
    return World(SPEC)


@pytest.fixture(scope="module")
def houses():
    return [toy_house(SPEC)] + [generate_house(s, SPEC) for s in range(5)]


@pytest.fixture(scope="module")
def walk(world, houses):
    """jit(vmap over houses of a scan of step_pose); .traces counts how often it was traced."""
    _, in_axes = world.batched_model(stack_houses(houses[:3]))

    def one(model, pose, actions):
        def body(p, a):
            p, blocked = step_pose(model, p, a)
            return p, (p, blocked)
        return jax.lax.scan(body, pose, actions)[1]

    def run(model, poses, actions):
        run.traces += 1
        return jax.vmap(one, in_axes=(in_axes, 0, 0))(model, poses, actions)

    run.traces = 0
    jitted = jax.jit(run)

    def call(batch, poses, actions):
        model, _ = world.batched_model(stack_houses(batch))
        ps, bs = jitted(model, jnp.asarray(poses, jnp.float32), jnp.asarray(actions, jnp.int32))
        return np.asarray(ps), np.asarray(bs)

    call.run = run
    return call


class Checker:
    """Plain-MuJoCo penetration depth of the agent at a pose, on house_to_mjcf(house)."""

    def __init__(self, house):
        self.m = mujoco.MjModel.from_xml_string(house_to_mjcf(house))
        self.m.geom_margin[G] = 0.002  # report near-contacts too, to tell "touching" apart
        self.d = mujoco.MjData(self.m)

    def min_dist(self, pose):
        self.d.qpos[:] = pose
        mujoco.mj_forward(self.m, self.d)
        c = self.d.contact[: self.d.ncon]
        mine = (c.geom1 == G) | (c.geom2 == G)
        return float(c.dist[mine].min()) if mine.any() else np.inf


def _free_pose(house, checker, rng):
    """A random collision-free pose inside room 0 (found with plain MuJoCo)."""
    r = house.room_rect[0]
    while True:
        pose = np.array([rng.uniform(r[0] + 0.3, r[2] - 0.3), rng.uniform(r[1] + 0.3, r[3] - 0.3),
                         rng.uniform(-np.pi, np.pi)])
        if checker.min_dist(pose) > 0.01:
            return pose


def test_mjcf_loads_with_slots_agent_and_camera(houses):
    for h in houses[:2]:
        m = mujoco.MjModel.from_xml_string(house_to_mjcf(h))
        assert m.ngeom == G + 1 and m.nmat >= 1
        assert [m.geom(i).name for i in range(G)] == [f"g{i}" for i in range(G)]
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "agent_geom") == G
        assert [m.joint(i).name for i in range(m.njnt)] == ["agent_x", "agent_y", "agent_yaw"]
        np.testing.assert_allclose(m.geom_size[:G][h.box_valid], h.box_half[h.box_valid], atol=1e-5)
        assert np.all(m.geom_rgba[:G][~h.box_valid, 3] == 0)
        assert np.all(m.geom_rgba[:G][h.box_valid, 3] == 1)
        # Capsule from 0.05 m to 0.88 m, radius 0.18.
        radius, half = m.geom_size[G, :2]
        d = mujoco.MjData(m)
        d.qpos[:] = (1.0, 2.0, np.pi / 2)
        mujoco.mj_forward(m, d)
        z = d.geom_xpos[G, 2]
        assert radius == pytest.approx(0.18)
        assert z - half - radius == pytest.approx(0.05) and z + half + radius == pytest.approx(0.88)
        cam = m.camera("rgbd").id
        np.testing.assert_allclose(d.cam_xpos[cam], (1.0, 2.0, 0.88), atol=1e-6)
        # The camera looks along its -z: +y in the world at yaw 90 deg; image up is +z.
        xmat = d.cam_xmat[cam].reshape(3, 3)
        np.testing.assert_allclose(-xmat[:, 2], (0, 1, 0), atol=1e-6)
        np.testing.assert_allclose(xmat[:, 1], (0, 0, 1), atol=1e-6)
        assert m.cam_fovy[cam] == pytest.approx(fovy_deg(79.0, 640, 480), abs=1e-4)
    assert mujoco.MjModel.from_xml_string(template_xml(SPEC)).ngeom == G + 1


def test_batched_model_carries_one_house_per_row(world, houses):
    model, in_axes = world.batched_model(stack_houses(houses[:3]))
    assert model.geom_pos.shape == (3, G + 1, 3) and model.geom_rgba.shape == (3, G + 1, 4)
    assert in_axes.geom_pos == 0 and in_axes.geom_size == 0 and in_axes.body_pos is None
    np.testing.assert_allclose(model.geom_size[1, :G], houses[1].box_half)
    np.testing.assert_allclose(model.geom_size[:, G], np.broadcast_to(world.model.geom_size[G],
                                                                      (3, 3)))


def test_forward_turn_stop_and_blocked_in_toy_house(walk, houses):
    toy = houses[0]
    actions = np.zeros((3, T), np.int32)
    actions[0, :5] = (MOVE_FORWARD, TURN_LEFT, TURN_LEFT, TURN_RIGHT, STOP)
    actions[1, :2] = (MOVE_FORWARD, MOVE_FORWARD)  # north wall's face at y = 3.9
    actions[2, :12] = TURN_RIGHT
    poses = [(1.5, 2.0, 0.0), (1.5, 3.55, np.pi / 2), (4.0, 2.0, 0.3)]
    ps, bs = walk([toy, toy, toy], poses, actions)
    np.testing.assert_allclose(ps[0, 0], (1.75, 2.0, 0.0), atol=1e-6)
    np.testing.assert_allclose(ps[0, 1:5, 2], np.deg2rad([30, 60, 30, 30]), atol=1e-6)
    np.testing.assert_allclose(ps[0, 4], ps[0, 3])
    assert not bs[0, :5].any()
    # 3.55 + 0.25 leaves 0.1 m to the wall < 0.18 m radius: blocked, pose unchanged (no sliding).
    assert bs[1, :2].all()
    np.testing.assert_allclose(ps[1, :2], np.broadcast_to(np.float32(poses[1]), (2, 3)), atol=1e-6)
    np.testing.assert_allclose(ps[2, 0, 2], 0.3 - np.pi / 6, atol=1e-6)
    np.testing.assert_allclose(ps[2, 11], poses[2], atol=1e-5)  # 12 turns of 30 deg


def test_random_walks_never_penetrate_and_match_plain_mujoco(walk, houses):
    rng = np.random.default_rng(0)
    for batch in (houses[:3], houses[3:6]):
        checkers = [Checker(h) for h in batch]
        start = np.stack([_free_pose(h, c, rng) for h, c in zip(batch, checkers)])
        actions = rng.choice(4, size=(3, T), p=(0.05, 0.65, 0.15, 0.15))
        ps, bs = walk(batch, start, actions)
        prev = np.concatenate([start[:, None], ps[:, :-1]], axis=1)
        for e, c in enumerate(checkers):
            assert all(c.min_dist(p) > -1e-4 for p in ps[e])  # never inside geometry
            for t in np.flatnonzero(actions[e] == MOVE_FORWARD):
                yaw = prev[e, t, 2]
                step = 0.25 * np.array([np.cos(yaw), np.sin(yaw), 0.0])
                dist = min(c.min_dist(prev[e, t] + step), c.min_dist(prev[e, t] + step / 2))
                if abs(dist) > 1e-3:  # MJX and MuJoCo agree away from exact touching
                    assert bs[e, t] == (dist < 0), (e, t, dist)
                target = prev[e, t] if bs[e, t] else prev[e, t] + step
                np.testing.assert_allclose(ps[e, t], target, atol=1e-4)
        assert bs.any() and (~bs & (actions == MOVE_FORWARD)).any()


def test_closed_form_collision_matches_mjx_and_plain_mujoco(world, houses):
    # Random poses over each house's whole footprint: free, touching and deep inside boxes.
    rng = np.random.default_rng(2)
    batch = houses[:3]
    model, in_axes = world.batched_model(stack_houses(batch))
    n = 300
    poses = np.stack([np.stack([rng.uniform(h.bounds[0], h.bounds[2], n),
                                rng.uniform(h.bounds[1], h.bounds[3], n),
                                rng.uniform(-np.pi, np.pi, n)], axis=1) for h in batch])
    both = jax.jit(jax.vmap(jax.vmap(lambda m, p: (collides(m, p), collides_mjx(m, p)),
                                     in_axes=(None, 0)), in_axes=(in_axes, 0)))
    fast, ref = (np.asarray(a) for a in both(model, jnp.asarray(poses, jnp.float32)))
    for e, h in enumerate(batch):
        c = Checker(h)
        dist = np.array([c.min_dist(p) for p in poses[e]])
        clear = np.abs(dist) > 1e-4  # away from exact touching, where float32 may go either way
        np.testing.assert_array_equal(fast[e][clear], dist[clear] < 0)
        assert 0.2 < fast[e].mean() < 0.95  # both answers are well represented
        # MJX's capsule-box routine misses a few corner contacts that MuJoCo finds (seen here:
        # 1 of 900 poses, 6 cm deep; cf. google-deepmind/mujoco#1473); it never adds one.
        differ = clear & (fast[e] != ref[e])
        assert differ.mean() < 0.01 and not ref[e][differ].any()


def test_navigable_cells_are_where_the_physics_lets_the_agent_stand(world, houses):
    # The grid's capsule is the physics' capsule, so at every in-room cell centre "navigable"
    # and "collision-free" agree, under table tops and beside low boxes too.
    cfg = NavGridConfig()
    assert (cfg.agent_radius, cfg.agent_height, cfg.agent_clearance) == (
        AGENT_RADIUS, AGENT_HEIGHT, AGENT_CLEARANCE)
    batch = houses[3:6]
    model, in_axes = world.batched_model(stack_houses(batch))
    centres = jnp.stack([cell_centers(h.bounds[:2], cfg.shape, cfg.resolution).reshape(-1, 2)
                         for h in batch])
    poses = jnp.concatenate([centres, jnp.zeros(centres.shape[:2] + (1,))], -1)
    hit = jax.jit(jax.vmap(jax.vmap(collides, in_axes=(None, 0)), in_axes=(in_axes, 0)))(
        model, poses)
    nav = jax.vmap(lambda h: navigable(h, cfg))(stack_houses(batch))
    for e, h in enumerate(batch):
        c = np.asarray(centres[e])
        r = h.room_rect[h.room_valid]
        inside = ((c[:, None, 0] >= r[:, 0]) & (c[:, None, 0] <= r[:, 2])
                  & (c[:, None, 1] >= r[:, 1]) & (c[:, None, 1] <= r[:, 3])).any(axis=1)
        n, free = np.asarray(nav[e]).reshape(-1)[inside], ~np.asarray(hit[e])[inside]
        assert n.sum() > 300
        np.testing.assert_array_equal(n, free)


def test_one_compile_for_all_houses_and_actions(walk, houses):
    # Different houses, poses and actions (here and in the tests above): one trace in total.
    rng = np.random.default_rng(1)
    for batch in (houses[1:4], [houses[5], houses[0], houses[2]]):
        poses = np.stack([(h.room_rect[0, 0] + 1.0, h.room_rect[0, 1] + 1.0, 0.0) for h in batch])
        walk(batch, poses, rng.integers(0, 4, size=(3, T)))
    assert walk.run.traces == 1


def test_pad_houses_keeps_each_house_and_empties_the_rest():
    """Houses of different capacities in one batch: each keeps its slots at their indices, the
    added ones are empty (parked boxes, nothing valid), and the world collides with the
    padded house as with the house itself."""
    from sims.house import pad_houses

    big, small = toy_house(), toy_house(HouseSpec(max_boxes=40, max_rooms=3, max_objects=4))
    assert small.box_valid.sum() == big.box_valid.sum()  # the same house in fewer slots
    batch = pad_houses([big, small])
    assert batch.box_pos.shape[:2] == (2, big.box_pos.shape[0])
    for name in ("box_pos", "box_valid", "obj_category", "obj_valid", "room_rect", "bounds"):
        np.testing.assert_array_equal(getattr(batch, name)[0], getattr(big, name))
        n = getattr(small, name).shape[0] if name != "bounds" else 4
        np.testing.assert_array_equal(getattr(batch, name)[1][:n], getattr(small, name))
    assert not batch.box_valid[1, 40:].any() and not batch.obj_valid[1, 4:].any()
    assert (batch.box_pos[1, 40:, 2] < -10).all()
    poses = np.array([[1.5, 0.3, 0.0], [1.0, 2.0, 0.0], [3.0, 2.0, 0.0]], np.float32)
    world = World.for_houses(batch)
    one = World.for_houses(stack_houses([small]))
    got = [bool(collides(world.model.tree_replace(world.house_fields(
        jax.tree.map(lambda a: a[1], batch))), jnp.asarray(p))) for p in poses]
    want = [bool(collides(one.model.tree_replace(one.house_fields(small)), jnp.asarray(p)))
            for p in poses]
    assert got == want and any(got) and not all(got)
