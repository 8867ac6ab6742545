"""Simulated VLM / segmenter backends against plain NumPy readings of the same ground truth."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims.perception import (VLM_KINDS, EpisodeTruth, SimSegmenter, SimVLM,
                                  floor_appearance, lookalike_matrix, perception_params, room_at,
                                  room_category_prior, room_type_given_category,
                                  semantic_evidence)
from sims import episodes as ep_lib
from sims.house import CATEGORIES, ROOM_TYPES
from sims import splits
from sims.generator import ROOM_TEXTURES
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
                         vlm_kind=jnp.int32(0), driver=jnp.int32(0),
                         perception=perception_params())
    return truth, eps.start_pose[i]


def answering(truth, kind, **perception):
    return truth.replace(vlm_kind=jnp.int32(VLM_KINDS.index(kind)),
                         perception=perception_params(**perception))


NO_VIEW = jnp.zeros((30, 40), jnp.int32)  # a frame of background only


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
                                      jnp.asarray(pos), jnp.ones(11, bool), NO_VIEW))
    at = lambda q: float(distance_at(truth.goal_field, jnp.asarray(q), truth.grid_origin, 0.1))
    progress = np.array([at(start[:2]) - at(q[:2]) for q in pos])
    expected = 1.0 / (1.0 + np.exp(-progress / vlm.progress_scale))
    np.testing.assert_allclose(p, expected, rtol=1e-4, atol=1e-5)
    assert np.all(np.diff(p[np.argsort(progress)]) >= -1e-6)


def _floor_reference():
    """P(room type | floor of type t) from the floor materials, in loops."""
    floor = [ROOM_TEXTURES[t][0] for t in ROOM_TYPES]
    out = np.zeros((len(floor), len(floor)))
    for t, mine in enumerate(floor):
        share = [r for r, other in enumerate(floor) if other == mine]
        out[t, share] = 1.0 / len(share)
    return out


def _evidence_reference(house, goal, goal_mask, goal_room, pos, inst, split="hm3d-like",
                        radius=2.0, stride=4, in_view=0.95, other=0.02, room_cue=0.0):
    """``semantic_evidence`` in plain NumPy loops."""
    seen = set(np.unique(inst[::stride, ::stride])) - {0}
    prior = room_category_prior(split)
    given = room_type_given_category(split)
    floor = _floor_reference()
    out = []
    for f in pos:
        room = int(room_at(jax.tree.map(jnp.asarray, house), jnp.asarray(f[:2])))
        cues = []
        for o in range(len(house.obj_valid)):
            if not house.obj_valid[o] or o + 1 not in seen:
                continue
            c = 0.5 * (house.obj_aabb[o, :2] + house.obj_aabb[o, 3:5])
            if np.hypot(*(c - f[:2])) <= radius or (room >= 0 and house.obj_room[o] == room):
                cues.append(o)
        w = room_cue if room >= 0 else 0.0
        if not cues and w == 0:
            out.append(0.5)
        elif any(goal_mask[o] for o in cues):
            out.append(in_view)
        else:
            votes = [given[house.obj_category[o]] for o in cues]
            total = np.sum(votes, axis=0) if cues else np.zeros(len(ROOM_TYPES))
            if w > 0:
                total = total + w * floor[house.room_type[room]]
            p_type = total / (len(cues) + w)
            p_goal = np.array([prior[r, goal] if goal_room < 0 or r == goal_room else other
                               for r in range(prior.shape[0])])
            out.append(float(p_type @ p_goal))
    return np.array(out)


def test_semantic_evidence_matches_a_plain_reference(episode):
    """Random frames (some objects of the house in view, at random places) and random frontier
    positions, plain goals and in_room goals."""
    truth, _ = episode
    house = jax.tree.map(np.asarray, truth.house)
    rng = np.random.default_rng(0)
    valid = np.flatnonzero(house.obj_valid)
    for trial in range(6):
        inst = np.zeros((48, 64), np.int32)
        for o in rng.choice(valid, size=min(len(valid), 8), replace=False):
            i, j = rng.integers(0, 40), rng.integers(0, 56)
            inst[i:i + rng.integers(1, 9), j:j + rng.integers(1, 9)] = o + 1
        rooms = np.flatnonzero(house.room_valid)
        pos = np.concatenate([rng.uniform(house.room_rect[rooms, :2].min(0),
                                          house.room_rect[rooms, 2:].max(0), (12, 2)),
                              np.zeros((12, 1))], -1).astype(np.float32)
        goal_room = -1 if trial % 2 == 0 else int(house.room_type[rng.choice(rooms)])
        room_cue = (0.0, 1.0, 0.4)[trial % 3]
        t = truth.replace(goal_room=jnp.int32(goal_room),
                          perception=perception_params(vlm_room_cue=room_cue))
        got = np.asarray(semantic_evidence(t, jnp.asarray(pos), jnp.asarray(inst), "hm3d-like",
                                           2.0, 4, 0.95, 0.02))
        want = _evidence_reference(house, int(truth.goal), np.asarray(truth.goal_mask),
                                   goal_room, pos, inst, room_cue=room_cue)
        np.testing.assert_allclose(got, want, atol=1e-5)


def test_floor_appearance_confuses_the_types_that_share_a_floor_material():
    np.testing.assert_allclose(floor_appearance(), _floor_reference(), atol=1e-7)
    bath, kitchen = ROOM_TYPES.index("bathroom"), ROOM_TYPES.index("kitchen")
    assert floor_appearance()[bath, bath] == floor_appearance()[bath, kitchen] == 0.5


def test_floor_cue_reads_the_room_under_the_mark_only(episode):
    """With objects out of view, a frontier's answer follows its own room's floor: changing the
    type of every other room leaves it as it was; changing its own room's type to one with
    another floor material moves it."""
    truth, _ = episode
    truth = answering(truth, "semantic", vlm_room_cue=1.0)
    house = jax.tree.map(np.asarray, truth.house)
    rooms = np.flatnonzero(house.room_valid)
    k = int(rooms[0])
    r = house.room_rect[k]
    mark = jnp.asarray([[(r[0] + r[2]) / 2, (r[1] + r[3]) / 2, 0.0]], jnp.float32)
    def ask(t):
        return float(semantic_evidence(t, mark, NO_VIEW, "hm3d-like", 2.0, 4, 0.95, 0.02)[0])
    p = ask(truth)
    others = np.arange(len(house.room_type)) != k
    shuffled = truth.replace(house=truth.house.replace(room_type=jnp.where(
        others, (truth.house.room_type + 1) % len(ROOM_TYPES), truth.house.room_type)))
    assert ask(shuffled) == p
    floor = [ROOM_TEXTURES[t][0] for t in ROOM_TYPES]
    other_floor = next(t for t in range(len(ROOM_TYPES))
                       if floor[t] != floor[int(house.room_type[k])])
    moved = truth.replace(house=truth.house.replace(
        room_type=truth.house.room_type.at[k].set(other_floor)))
    prior = room_category_prior("hm3d-like")[:, int(truth.goal)]
    np.testing.assert_allclose(ask(moved), _floor_reference()[other_floor] @ prior, atol=1e-6)
    assert 0.0 <= p <= 1.0


def test_semantic_answers_only_from_what_is_in_view(episode):
    """Nothing in view: every frontier gets 0.5, whatever the rooms behind them hold; the same
    frame gives the same answers after the house's unseen rooms change type."""
    truth, _ = episode
    truth = answering(truth, "semantic", vlm_room_cue=0.0)  # the floor cue: the test above
    vlm = SimVLM(noise_logit=0.0)
    house = jax.tree.map(np.asarray, truth.house)
    rooms = np.flatnonzero(house.room_valid)
    centres = np.stack([(house.room_rect[rooms, 0] + house.room_rect[rooms, 2]) / 2,
                        (house.room_rect[rooms, 1] + house.room_rect[rooms, 3]) / 2,
                        np.zeros(len(rooms))], -1).astype(np.float32)
    ask = lambda t, inst: np.asarray(vlm.frontier_probs(  # noqa: E731
        jax.random.PRNGKey(0), t, jnp.zeros(2), jnp.asarray(centres),
        jnp.ones(len(rooms), bool), inst))
    np.testing.assert_allclose(ask(truth, NO_VIEW), 0.5, atol=2e-3)
    # one object in view: only frontiers in its room or near it have a cue
    o = int(np.flatnonzero(house.obj_valid)[0])
    inst = NO_VIEW.at[10:20, 10:20].set(o + 1)
    p = ask(truth, inst)
    seen_room = house.obj_room[o]
    other = [k for k, r in enumerate(rooms) if r != seen_room and np.hypot(
        *(centres[k, :2] - 0.5 * (house.obj_aabb[o, :2] + house.obj_aabb[o, 3:5]))) > 2.0]
    np.testing.assert_allclose(p[other], 0.5, atol=2e-3)
    unseen = np.array([r != seen_room for r in range(len(house.room_type))])
    shuffled = truth.replace(house=truth.house.replace(room_type=jnp.where(
        unseen, (truth.house.room_type + 1) % 3, truth.house.room_type)))
    np.testing.assert_allclose(ask(shuffled, inst), p, atol=1e-6)


def test_quality_zero_is_one_half_and_one_the_backend(episode):
    """q = 0: 0.5 for every frontier and kind; q = 1: the backend's answer; between, without
    the quality noise, the backend's logit scaled by q."""
    truth, start = episode
    pos = jnp.asarray(np.concatenate([np.asarray(start[None, :2]) + np.linspace(-2, 2, 7)[:, None],
                                      np.zeros((7, 1))], -1).astype(np.float32))
    valid = jnp.ones(7, bool)
    ask = lambda vlm, kind, q: np.asarray(vlm.frontier_probs(  # noqa: E731
        jax.random.PRNGKey(3), answering(truth, kind, vlm_quality=q), jnp.asarray(start[:2]),
        pos, valid, NO_VIEW))
    for kind in VLM_KINDS:
        np.testing.assert_array_equal(ask(SimVLM(), kind, 0.0), 0.5)
    quiet = SimVLM(quality_noise=0.0)
    full = ask(quiet, "oracle", 1.0)
    logit = np.log(full) - np.log1p(-full)
    for q in (0.25, 0.5, 0.75):
        np.testing.assert_allclose(ask(quiet, "oracle", q), 1 / (1 + np.exp(-q * logit)),
                                   rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(ask(SimVLM(), "oracle", 1.0), full)


def test_constant_and_invalid_slots_are_one_half(episode):
    truth, start = episode
    valid = jnp.array([True, False, True])
    for kind in VLM_KINDS:
        p = SimVLM().frontier_probs(jax.random.PRNGKey(1), answering(truth, kind),
                                    jnp.asarray(start[:2]), jnp.zeros((3, 3)), valid, NO_VIEW)
        assert float(p[1]) == 0.5
    p = SimVLM().frontier_probs(jax.random.PRNGKey(1), answering(truth, "constant"),
                                jnp.asarray(start[:2]), jnp.zeros((3, 3)), valid, NO_VIEW)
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

    seg = SimSegmenter()
    exact = truth.replace(perception=perception_params(seg_miss=0.0, seg_false=0.0))
    labels = np.asarray(seg(key, exact, jnp.asarray(inst)))
    assert (labels[5:15, 5:15] == 1).all() and (labels[inst != goal_ids[0]] == 0).all()
    blind = truth.replace(perception=perception_params(seg_miss=1.0, seg_false=0.0))
    assert (np.asarray(seg(key, blind, jnp.asarray(inst))) == 0).all()


def test_verification_errors_at_their_rates(episode):
    """verify_false_reject of the answers with the goal in view are no, verify_false_accept of
    those without are yes (over 4,000 keys, within 4 standard errors)."""
    truth, _ = episode
    goal_ids = [o + 1 for o in np.flatnonzero(np.asarray(truth.goal_mask))]
    present = jnp.zeros((30, 40), jnp.int32).at[5:15, 5:15].set(goal_ids[0])
    depth = jnp.full((30, 40), 2.0)
    t = truth.replace(perception=perception_params(verify_false_accept=0.2,
                                                   verify_false_reject=0.3))
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    ask = jax.vmap(lambda k, inst: SimVLM().presence(k, t, inst, depth), in_axes=(0, None))
    no_when_present = float(np.mean(np.asarray(ask(keys, present)) < 0.5))
    yes_when_absent = float(np.mean(np.asarray(ask(keys, NO_VIEW)) > 0.5))
    se = lambda p: 4 * np.sqrt(p * (1 - p) / len(keys))  # noqa: E731
    assert abs(no_when_present - 0.3) < se(0.3)
    assert abs(yes_when_absent - 0.2) < se(0.2)


def test_segmenter_false_detections_and_mask_shift(episode):
    """seg_false = 1 returns every visible look-alike as the goal and nothing else; a shifted
    mask is the mask moved by at most the shift, clipped at the image's edge."""
    truth, _ = episode
    house = jax.tree.map(np.asarray, truth.house)
    looks = lookalike_matrix()[int(truth.goal)][house.obj_category] & house.obj_valid
    if not looks.any():
        pytest.skip("no look-alike of the goal in this house")
    other = int(np.flatnonzero(looks)[0]) + 1
    unrelated = [o + 1 for o in np.flatnonzero(house.obj_valid & ~looks
                                               & (house.obj_category != int(truth.goal)))]
    inst = np.zeros((40, 60), np.int32)
    inst[10:20, 10:25] = other
    if unrelated:
        inst[25:35, 30:40] = unrelated[0]
    seg = SimSegmenter()
    t = truth.replace(perception=perception_params(seg_miss=0.0, seg_false=1.0))
    labels = np.asarray(seg(jax.random.PRNGKey(0), t, jnp.asarray(inst)))
    np.testing.assert_array_equal(labels > 0, inst == other)
    shifted = truth.replace(perception=perception_params(seg_false=1.0, seg_mask_shift=0.1))
    reach = round(0.1 * 60)
    moved_any = False
    for k in range(8):
        lab = np.asarray(seg(jax.random.PRNGKey(k), shifted, jnp.asarray(inst)))
        ii, jj = np.nonzero(lab)
        assert len(ii) == 150  # 10 x 15 px, moved whole: the box stays inside the image
        di, dj = ii.min() - 10, jj.min() - 10
        assert abs(di) <= reach and abs(dj) <= reach
        np.testing.assert_array_equal(lab[10 + di:20 + di, 10 + dj:25 + dj], 1)
        moved_any |= bool(di or dj)
    assert moved_any


def test_perception_params_reject_unknown_fields_and_bad_rates():
    with pytest.raises(ValueError, match="unknown perception field"):
        perception_params(seg_mis=0.1)
    with pytest.raises(ValueError, match=r"not in \[0, 1\]"):
        perception_params(seg_miss=1.5)


def test_confusions_only_with_lookalikes():
    m = lookalike_matrix()
    assert m.shape == (len(CATEGORIES), len(CATEGORIES))
    assert not m[np.arange(len(CATEGORIES)), np.arange(len(CATEGORIES))].any()
    assert m[CATEGORIES.index("toilet"), CATEGORIES.index("sink")]
    # every goal of every split has a look-alike, so false positives can happen for all
    for name in splits.available():
        assert m[list(splits.load_split(name).goal_ids)].any(axis=1).all(), name
