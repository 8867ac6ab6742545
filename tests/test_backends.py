"""Simulated VLM / segmenter backends against plain NumPy readings of the same ground truth."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.backends import (VLM_KINDS, EpisodeTruth, SimSegmenter, SimVLM,
                                  lookalike_matrix, room_at, room_category_prior)
from sims import episodes as ep_lib
from sims.house import CATEGORIES, ROOM_TYPES
from sims import splits
from sims.navgrid import distance_at


@pytest.fixture(scope="module")
def episode():
    eps = ep_lib.make_episodes("hm3d-like", 3, [0], ep_lib.EpisodeConfig(episodes_per_house=1))
    i = int(np.flatnonzero(eps.feasible)[0])
    house = jax.tree.map(lambda v: jnp.asarray(v[eps.house_index[i]]), eps.houses)
    cat = int(eps.category[i])
    truth = EpisodeTruth(house=house, goal_field=jnp.asarray(eps.goal_field[i]),
                         grid_origin=house.bounds[:2], goal=jnp.int32(cat),
                         goal_mask=jnp.asarray(eps.goal_mask[i]), goal_room=jnp.int32(-1),
                         vlm_kind=jnp.int32(0), driver=jnp.int32(0))
    return truth, eps.start_pose[i]


def answering(truth, kind):
    return truth.replace(vlm_kind=jnp.int32(VLM_KINDS.index(kind)))


def test_prior_is_a_probability_table_with_the_generator_s_rules():
    p = room_category_prior()
    assert p.shape == (len(ROOM_TYPES), len(CATEGORIES))
    assert (p >= 0).all() and (p <= 1).all()
    r = ROOM_TYPES.index
    c = CATEGORIES.index
    assert p[r("bathroom"), c("toilet")] > 0.9 and p[r("bedroom"), c("toilet")] == 0.0
    assert p[r("bedroom"), c("bed")] > 0.9 and p[r("kitchen"), c("bed")] == 0.0
    assert (p[:, c("plant")] > 0).sum() >= 3  # plants are not tied to one room type


def test_oracle_prefers_frontiers_with_geodesic_progress(episode):
    truth, start = episode
    truth = answering(truth, "oracle")
    vlm = SimVLM()
    field = np.asarray(truth.goal_field)
    ii, jj = np.nonzero(np.isfinite(field))
    xy = np.asarray(truth.grid_origin) + (np.stack([jj, ii], -1) + 0.5) * 0.1
    rng = np.random.default_rng(0)
    pick = rng.choice(len(xy), 11, replace=False)
    pos = np.concatenate([xy[pick], np.zeros((11, 1))], -1).astype(np.float32)
    p = np.asarray(vlm.frontier_probs(jax.random.PRNGKey(0), truth, jnp.asarray(start[:2]),
                                      jnp.asarray(pos), jnp.zeros(11), jnp.ones(11, bool)))
    at = lambda q: float(distance_at(truth.goal_field, jnp.asarray(q), truth.grid_origin, 0.1))
    progress = np.array([at(start[:2]) - at(q[:2]) for q in pos])
    expected = 1.0 / (1.0 + np.exp(-progress / vlm.progress_scale))
    np.testing.assert_allclose(p, expected, rtol=1e-4, atol=1e-5)
    assert np.all(np.diff(p[np.argsort(progress)]) >= -1e-6)


def test_semantic_reads_the_room_behind_the_frontier(episode):
    truth, _ = episode
    truth = answering(truth, "semantic")
    house = jax.tree.map(np.asarray, truth.house)
    vlm = SimVLM(noise_logit=0.0)
    rooms = np.flatnonzero(house.room_valid)
    centres = np.array([[(house.room_rect[r, 0] + house.room_rect[r, 2]) / 2,
                         (house.room_rect[r, 1] + house.room_rect[r, 3]) / 2, 0.0]
                        for r in rooms], np.float32)
    # A frontier 0.75 m west of each room centre, pointing east: the room behind it is that room.
    pos = centres - np.array([vlm.lookahead, 0, 0], np.float32)
    p = np.asarray(vlm.frontier_probs(jax.random.PRNGKey(0), truth, jnp.zeros(2),
                                      jnp.asarray(pos), jnp.zeros(len(rooms)),
                                      jnp.ones(len(rooms), bool)))
    prior = room_category_prior()[house.room_type[rooms], int(truth.goal)]
    np.testing.assert_allclose(p, prior, atol=2e-3)
    assert [int(room_at(truth.house, jnp.asarray(c[:2]))) for c in centres] == list(rooms)


def test_constant_and_invalid_slots_are_one_half(episode):
    truth, start = episode
    valid = jnp.array([True, False, True])
    for kind in VLM_KINDS:
        p = SimVLM().frontier_probs(jax.random.PRNGKey(1), answering(truth, kind),
                                    jnp.asarray(start[:2]), jnp.zeros((3, 3)), jnp.zeros(3), valid)
        assert float(p[1]) == 0.5
    p = SimVLM().frontier_probs(jax.random.PRNGKey(1), answering(truth, "constant"),
                                jnp.asarray(start[:2]), jnp.zeros((3, 3)), jnp.zeros(3), valid)
    np.testing.assert_array_equal(np.asarray(p), 0.5)


def test_presence_and_segmenter_follow_the_semantic_channel(episode):
    truth, _ = episode
    house = jax.tree.map(np.asarray, truth.house)
    goal = int(truth.goal)
    goal_ids = [o + 1 for o in np.flatnonzero(np.asarray(truth.goal_mask))]
    other = [o + 1 for o in np.flatnonzero(house.obj_valid & (house.obj_category != goal))]
    inst = np.zeros((30, 40), np.int32)
    inst[5:15, 5:15] = goal_ids[0]
    inst[20:25, 20:30] = other[0]
    depth = np.full((30, 40), 2.0, np.float32)
    vlm = SimVLM()
    key = jax.random.PRNGKey(0)
    assert float(vlm.presence(key, truth, jnp.asarray(inst), jnp.asarray(depth))) > 0.9
    far = np.where(inst == goal_ids[0], 6.0, depth).astype(np.float32)  # beyond 5 m: absent
    assert float(vlm.presence(key, truth, jnp.asarray(inst), jnp.asarray(far))) < 0.1

    exact = SimSegmenter(p_miss=0.0, p_confuse=0.0)
    labels = np.asarray(exact(key, truth, jnp.asarray(inst)))
    assert (labels[5:15, 5:15] == 1).all() and (labels[inst != goal_ids[0]] == 0).all()
    assert (np.asarray(SimSegmenter(p_miss=1.0, p_confuse=0.0)(key, truth,
                                                               jnp.asarray(inst))) == 0).all()


def test_confusions_only_with_lookalikes():
    m = lookalike_matrix()
    assert m.shape == (len(CATEGORIES), len(CATEGORIES))
    assert not m[np.arange(len(CATEGORIES)), np.arange(len(CATEGORIES))].any()
    assert m[CATEGORIES.index("toilet"), CATEGORIES.index("sink")]
    # every goal of every split has a look-alike, so false positives can happen for all
    for name in splits.available():
        assert m[list(splits.load_split(name).goal_ids)].any(axis=1).all(), name
