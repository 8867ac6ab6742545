"""sims.objectnav: the ObjectNav environment's contract (one episode, vmap outside): episodes,
reset, observe, step with habitat's actions, metrics, the oracle's action; ended episodes
frozen; the simulated perception reading an observation."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims.house import CATEGORIES
from sims.objectnav import (MOVE_FORWARD, STOP, TURN_LEFT, ObjectNav, SimulatedPerception)
from sims.render import intrinsics

ENV = ObjectNav(width=32, height=24, max_steps=120)
N = 4


@pytest.fixture(scope="module")
def episodes():
    return ENV.episodes(N, seed=0)


def _rollout(env, episodes, policy, steps):
    """A plain Python loop over jit(vmap) of the env's functions; returns the final state
    and the actions taken (steps, N)."""
    state = jax.jit(jax.vmap(env.reset))(episodes, jax.random.split(jax.random.PRNGKey(0), N))
    step, act = jax.jit(jax.vmap(env.step)), jax.jit(jax.vmap(policy))
    actions = []
    for _ in range(steps):
        a = act(state)
        actions.append(np.asarray(a))
        state = step(state, a)
    return state, np.stack(actions)


def test_episodes_and_observations(episodes):
    info = ENV.episode_info(N, seed=0)
    assert len(info) == N and episodes.start.shape == (N, 3)
    assert [CATEGORIES[g] for g in episodes.truth.goal] == [i["object_category"] for i in info]
    state = jax.jit(jax.vmap(ENV.reset))(episodes, jax.random.split(jax.random.PRNGKey(0), N))
    obs = jax.jit(jax.vmap(ENV.observe))(state)
    assert obs.rgb.shape == (N, 24, 32, 3) and obs.rgb.dtype == jnp.uint8
    assert obs.depth.shape == (N, 24, 32) and obs.depth.dtype == jnp.float32
    assert obs.T_wc.shape == (N, 4, 4) and obs.K.shape == (N, 3, 3)
    np.testing.assert_allclose(obs.K[0], intrinsics(ENV.camera))
    np.testing.assert_allclose(obs.T_wc[:, :2, 3], episodes.start[:, :2], atol=1e-6)
    assert (obs.depth >= 0).all() and (obs.depth <= ENV.camera.max_depth).all()
    assert (obs.t == 0).all() and not state.done.any()
    # at the start the agent is at the geodesic distance the episode file records
    d0 = np.array([i["geodesic_distance"] for i in info])
    dtg = jax.jit(jax.vmap(ENV.metrics))(state)["distance_to_goal"]
    np.testing.assert_allclose(dtg, d0, rtol=1e-5)


def test_the_oracle_reaches_every_goal_and_ended_episodes_stay(episodes):
    state, actions = _rollout(ENV, episodes, ENV.oracle_action, ENV.max_steps)
    m = jax.jit(jax.vmap(ENV.metrics))(state)
    assert state.done.all() and (m["success"] == 1).all() and (m["collisions"] == 0).all(), m
    assert ((m["spl"] > 0.5) & (m["spl"] <= 1)).all(), m["spl"]
    # each episode's last action was STOP and its step count is where it stopped
    stopped = np.argmax(actions == STOP, axis=0)
    np.testing.assert_array_equal(m["num_steps"], stopped + 1)
    # stepping an ended episode changes nothing
    again = jax.jit(jax.vmap(ENV.step))(state, jnp.full(N, MOVE_FORWARD, jnp.int32))
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(again)):
        np.testing.assert_array_equal(a, b)


def test_step_limit_turns_and_blocked_moves():
    env = ObjectNav(width=32, height=24, max_steps=5)
    eps = env.episodes(N, seed=0)
    state, _ = _rollout(env, eps, lambda s: jnp.int32(TURN_LEFT), 5)
    m = jax.jit(jax.vmap(env.metrics))(state)
    assert state.done.all() and (m["num_steps"] == 5).all() and (m["success"] == 0).all()
    # five 30-degree left turns in place: the heading moved by 150 degrees, the agent did not
    np.testing.assert_allclose(state.pose[:, :2], eps.start[:, :2])
    turned = np.mod(state.pose[:, 2] - eps.start[:, 2] + np.pi, 2 * np.pi) - np.pi
    np.testing.assert_allclose(turned, np.deg2rad(150.0), atol=1e-5)
    assert (m["path_length"] == 0).all()
    # walking straight into the house's walls: some forward steps are blocked, none passes
    state, _ = _rollout(ObjectNav(width=32, height=24, max_steps=60), eps,
                        lambda s: jnp.int32(MOVE_FORWARD), 60)
    m = jax.jit(jax.vmap(env.metrics))(state)
    assert (m["collisions"] > 0).all()
    assert (m["path_length"] <= 0.25 * (60 - m["collisions"]) + 1e-4).all()


def test_simulated_perception_reads_the_observation(episodes):
    state = jax.jit(jax.vmap(ENV.reset))(episodes, jax.random.split(jax.random.PRNGKey(1), N))
    obs = jax.jit(jax.vmap(ENV.observe))(state)
    sim = ENV.simulated_perception
    assert isinstance(sim, SimulatedPerception)
    k = 5
    pos = jnp.zeros((N, k, 3)).at[..., :2].set(episodes.start[:, None, :2] + 1.0)
    valid = jnp.zeros((N, k), bool).at[:, :2].set(True)
    probs = jax.jit(jax.vmap(sim.frontier_probs))(obs, pos, valid)
    assert probs.shape == (N, k) and ((probs >= 0) & (probs <= 1)).all()
    np.testing.assert_allclose(probs[:, 2:], 0.5)  # invalid slots read "unseen"
    masks = jax.jit(jax.vmap(sim.target_masks))(obs)
    assert masks.shape == (N, 24, 32) and masks.dtype == jnp.int32
    presence = jax.jit(jax.vmap(sim.presence))(obs)
    assert presence.shape == (N,) and ((presence > 0) & (presence < 1)).all()
    # the noise keys advance with every step, so two frames are not answered alike
    turned = jax.jit(jax.vmap(ENV.step))(state, jnp.full(N, TURN_LEFT, jnp.int32))
    later = jax.jit(jax.vmap(ENV.observe))(turned)
    assert not np.array_equal(obs.sim.keys, later.sim.keys)


@pytest.mark.parametrize("kwargs, message", [
    (dict(split="nope-like"), "hm3d-like"),
    (dict(vlm="gpt"), "semantic"),
    (dict(perception=(("seg_false", 2.0),)), "seg_false"),
    (dict(width=4), "width"),
])
def test_bad_settings_are_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ObjectNav(**kwargs)
