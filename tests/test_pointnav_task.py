"""sims.pointnav_task: episode rules, the polar goal, habitat's reward, success and auto-reset."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims import pointnav_task as pt
from sims.render import Camera
from sims.world import MOVE_FORWARD, TURN_LEFT, World

CFG = pt.PointNavTaskConfig(camera=Camera(width=32, height=32), max_steps=12,
                            episodes_per_house=3)


@pytest.fixture(scope="module")
def eps():
    return pt.make_pointnav_episodes("hm3d-like", 0, range(2), CFG)


def test_episodes_follow_the_rules(eps):
    b, e = eps.d0.shape
    assert (b, e) == (2, CFG.episodes_per_house) and eps.field.shape[:2] == (b, e)
    assert np.all((eps.d0 >= CFG.min_distance - 0.1) & (eps.d0 <= CFG.max_distance + 0.1))
    euclid = np.linalg.norm(eps.goal - eps.start_pose[..., :2], axis=-1)
    assert np.all(eps.d0 >= CFG.min_ratio * euclid - 0.1)
    for i in range(b):
        for j in range(e):
            cell = ((eps.goal[i, j] - eps.houses.bounds[i, :2]) / eps.res).astype(int)[::-1]
            assert eps.field[i, j][tuple(cell)] == 0.0  # the field is distance to this goal
            assert eps.nav[i][tuple(cell)]


def test_same_arguments_same_pool(eps):
    again = pt.make_pointnav_episodes("hm3d-like", 0, range(2), CFG)
    np.testing.assert_array_equal(again.start_pose, eps.start_pose)
    np.testing.assert_array_equal(again.goal, eps.goal)


def _one_house(eps, i):
    pool = pt.HousePool.from_episodes(eps)
    pool = jax.tree.map(lambda x: x[i], pool)
    model, _ = World.for_houses(eps.houses).batched_model(jax.tree.map(lambda x: x[i],
                                                                       eps.houses))
    return pool, model


def test_reward_is_progress_plus_slack_and_success_pays(eps):
    pool, model = _one_house(eps, 0)
    s = pt.reset(pool, jax.random.PRNGKey(0), eps.res)
    step = jax.jit(lambda s, a: pt.step(model, pool, s, a, CFG, eps.res))
    for action in (MOVE_FORWARD, TURN_LEFT, MOVE_FORWARD, MOVE_FORWARD):
        d_prev = float(s.metrics.dtg)
        s, reward, done, info = step(s, jnp.int32(action))
        progress = d_prev - float(s.metrics.dtg)
        assert np.isclose(float(reward), CFG.slack_reward + progress, atol=1e-5)
        assert not bool(done) and not bool(info["success"])
    # STOP at the goal itself: success, and the next state is a fresh episode.
    at_goal = s.replace(pose=jnp.concatenate([pool.goal[s.episode], s.pose[2:]]),
                        metrics=s.metrics.replace(dtg=jnp.float32(0.05)))
    nxt, reward, done, info = step(at_goal, jnp.int32(pt.STOP))
    assert bool(done) and bool(info["success"]) and float(info["spl"]) > 0
    assert np.isclose(float(reward), CFG.slack_reward + CFG.success_reward + 0.05, atol=1e-4)
    assert int(nxt.t) == 0 and float(nxt.metrics.path_length) == 0.0


def test_stop_far_from_the_goal_fails_and_the_step_limit_ends_episodes(eps):
    pool, model = _one_house(eps, 1)
    s = pt.reset(pool, jax.random.PRNGKey(1), eps.res)
    step = jax.jit(lambda s, a: pt.step(model, pool, s, a, CFG, eps.res))
    _, reward, done, info = step(s, jnp.int32(pt.STOP))
    assert bool(done) and not bool(info["success"]) and float(info["spl"]) == 0.0
    for t in range(CFG.max_steps):
        s, _, done, _ = step(s, jnp.int32(TURN_LEFT))
        assert bool(done) == (t == CFG.max_steps - 1)


def test_observation_and_vmap_over_houses(eps):
    pool = pt.HousePool.from_episodes(eps)
    s = jax.jit(jax.vmap(pt.reset, (0, 0, None)))(pool, jax.random.split(jax.random.PRNGKey(2), 2),
                                                  eps.res)
    obs = jax.jit(jax.vmap(lambda p, s: pt.observe(p, s, CFG)))(pool, s)
    assert obs["depth"].shape == (2, 32, 32) and obs["pose"].shape == (2, 3)
    assert np.all(np.asarray(obs["depth"]) >= 0) and np.any(np.asarray(obs["depth"]) > 0)
    np.testing.assert_array_equal(obs["goal"], pool.goal[jnp.arange(2), s.episode])


def test_a_house_without_room_for_episodes_is_an_error():
    cfg = dataclasses.replace(CFG, min_distance=500.0, max_distance=600.0, max_tries=3)
    with pytest.raises(ValueError, match="min_distance=500"):
        pt.make_pointnav_episodes("hm3d-like", 0, range(1), cfg)


def test_reward_stays_finite_off_the_grid(eps):
    """A pose whose DistanceToGoal is inf (off the grid, which the physics allows) before and
    after a step gives the slack reward, not nan (one nan reward poisons a whole PPO update);
    stepping there from a finite distance costs the clipped -1."""
    pool, model = _one_house(eps, 0)
    s = pt.reset(pool, jax.random.PRNGKey(0), eps.res)
    off = pool.replace(field=jnp.full_like(pool.field, jnp.inf))
    step = jax.jit(lambda p, s, a: pt.step(model, p, s, a, CFG, eps.res))
    s2, reward, _, _ = step(off, s, jnp.int32(TURN_LEFT))
    assert np.isclose(float(reward), CFG.slack_reward - 1.0)
    assert np.isinf(float(s2.metrics.dtg))
    _, reward, _, _ = step(off, s2, jnp.int32(TURN_LEFT))
    assert np.isclose(float(reward), CFG.slack_reward)
