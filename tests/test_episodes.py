"""Deterministic ObjectNav episodes: repeatability, feasibility rules, infeasible counting."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims import episodes, navgrid
from sims.generator import toy_house
from sims.house import GOAL_CATEGORIES

# two houses per device call: one compilation serves every test of the session
CFG = episodes.EpisodeConfig(episodes_per_house=4, house_batch=2).for_split("hm3d-like")
HOUSE_SEED_VAL_0_0 = 4138658922


@pytest.fixture(scope="module")
def eps():
    return episodes.make_episodes("hm3d-like", 7, [0, 3], CFG)


def test_same_arguments_same_episodes(eps):
    """Also in other device batches (3 fields a call: the last call padded) and with the
    stages timed."""
    timings = {}
    again = episodes.make_episodes("hm3d-like", 7, [0, 3], dataclasses.replace(CFG, field_batch=3),
                                   timings=timings)
    assert set(timings) == {"houses", "grids", "goals", "fields", "starts", "closest"}
    assert all(t >= 0 for t in timings.values())
    for f in dataclasses.fields(episodes.Episodes):
        a, b = getattr(eps, f.name), getattr(again, f.name)
        if f.name == "houses":
            assert all(np.array_equal(x, y) for x, y in zip(vars(a).values(), vars(b).values()))
        else:
            assert np.array_equal(np.asarray(a), np.asarray(b)), f.name


def test_house_seed_is_stable_and_distinct():
    assert episodes.house_seed("val", 7, 0) == episodes.house_seed("val", 7, 0)
    seeds = {episodes.house_seed(s, k, i) for s in ("val", "train") for k in (0, 1)
             for i in range(3)}
    assert len(seeds) == 12
    # pinned: the derivation must not change between runs, processes or versions
    assert episodes.house_seed("val", 0, 0) == HOUSE_SEED_VAL_0_0


def test_record_layout(eps):
    n = 2 * CFG.episodes_per_house
    assert eps.start_pose.shape == (n, 3) and eps.d0.shape == (n,)
    assert list(eps.house_ids) == [0, 3]
    assert eps.scene_id[:4] == ["hm3d-like/house_00000"] * 4
    assert eps.scene_id[4] == "hm3d-like/house_00003"
    assert len(set(eps.episode_id)) == n and eps.episode_id[4] == "12"
    assert eps.goal_field.shape == (n,) + CFG.nav.shape
    assert eps.goal_mask.shape == (n, CFG.house.max_objects) and len(eps.goal) == n
    assert eps.view_points.shape == (2, CFG.house.max_objects) + CFG.nav.shape


def test_feasible_episodes_follow_the_rules(eps):
    res = CFG.nav.resolution
    assert eps.feasible.any()
    for n in np.flatnonzero(eps.feasible):
        b, c = eps.house_index[n], eps.category[n]
        assert eps.goal_text[n] == GOAL_CATEGORIES[c]
        assert np.isfinite(eps.d0[n]) and eps.d0[n] >= CFG.min_start_distance
        assert -np.pi <= eps.start_pose[n, 2] < np.pi
        i, j = np.asarray(navgrid.world_to_cell(jnp.asarray(eps.start_pose[n, :2]),
                                                eps.houses.bounds[b, :2], res))
        assert eps.nav[b, i, j]
        # d0 is the DistanceToGoal lookup at the start ...
        d = navgrid.distance_at(eps.goal_field[n], eps.start_pose[n, :2],
                                eps.houses.bounds[b, :2], res)
        assert float(d) == pytest.approx(eps.d0[n], rel=1e-5)
        # ... and the closest instance is of the goal category and has view points
        o = eps.closest_object[n]
        assert eps.houses.obj_category[b, o] == c and eps.view_points[b, o].any()
        a = eps.houses.obj_aabb[b, o]
        centre = 0.5 * (a[:3] + a[3:])
        want = np.linalg.norm(centre - np.array([*eps.start_pose[n, :2], 0.0]))
        assert eps.euclidean[n] == pytest.approx(want, rel=1e-5)


def test_goal_field_is_geodesic_to_the_category_view_points(eps):
    b, c = 0, int(eps.object_category[0])
    h = eps.houses
    # a plain goal admits every valid instance of its category that has a view point
    want = h.obj_valid[b] & (h.obj_category[b] == c) & eps.view_points[b].any(axis=(1, 2))
    np.testing.assert_array_equal(eps.goal_mask[0], want)
    mask = (eps.view_points[b] & want[:, None, None]).any(axis=0)
    field = np.asarray(jax.jit(episodes.goal_field, static_argnums=2)(
        jnp.asarray(eps.nav[b]), mask, CFG.nav.resolution))
    np.testing.assert_allclose(field, eps.goal_field[0], rtol=1e-6)
    assert np.all(field[mask] == 0.0)


def test_infeasible_episodes_are_counted():
    # two houses, like the fixture, so the compiled device work is reused; no start is 100 m
    # from a goal in the toy house, and the bare house has no goal object at all
    toy = toy_house(CFG.house)
    bare = dataclasses.replace(toy, obj_valid=np.zeros_like(toy.obj_valid))
    e = CFG.episodes_per_house
    far = dataclasses.replace(CFG, min_start_distance=100.0)
    out = episodes.make_episodes("hm3d-like", 0, [0, 1], far, houses=[toy, bare])
    assert out.num_infeasible == 2 * e and not out.feasible.any()
    assert np.all(out.category[:e] >= 0) and out.goal_text[:e] != [""] * e
    assert np.all(out.category[e:] == -1) and out.goal_text[e:] == [""] * e
    assert np.all(np.isinf(out.d0)) and np.all(out.closest_object == -1)
