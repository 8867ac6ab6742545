"""Goals with context: relations against plain per-object loops, episodes that count only the
instances a relation admits, painted furniture, and the simulated VLM reading the relation."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims.perception import EpisodeTruth, SimVLM, perception_params
from sims import episodes as ep_lib
from sims import objectnav_episodes
from sims import goals
from sims.furniture import COLOURED_PARTS
from sims.generator import generate_house
from sims.house import CATEGORIES, COLOURS, ROOM_TYPES

CFG = ep_lib.EpisodeConfig(episodes_per_house=6, house_batch=2, context=1.0)


def _satisfies_loop(house, goal):
    """The relation read object by object, without arrays."""
    out = []
    for k in range(len(house.obj_valid)):
        ok = bool(house.obj_valid[k]) and house.obj_category[k] == goal.category
        if ok and goal.relation == "in_room":
            ok = house.room_type[house.obj_room[k]] == goal.arg
        if ok and goal.relation == "near":
            a = house.obj_aabb[k]
            near = False
            for j in range(len(house.obj_valid)):
                if house.obj_valid[j] and house.obj_category[j] == goal.arg:
                    b = house.obj_aabb[j]
                    gx = max(b[0] - a[3], a[0] - b[3], 0.0)
                    gy = max(b[1] - a[4], a[1] - b[4], 0.0)
                    near |= float(np.hypot(gx, gy)) <= goals.NEAR_M + 1e-6
            ok = near
        if ok and goal.relation == "colour":
            ok = house.obj_colour[k] == goal.arg
        out.append(ok)
    return np.array(out)


@pytest.fixture(scope="module")
def houses():
    return [generate_house(s) for s in range(4)]


def test_relations_match_a_per_object_reading(houses):
    kinds = set()
    for h in houses:
        for c in sorted(set(h.obj_category[h.obj_valid].tolist())):
            for g in [goals.Goal(c)] + goals.context_goals(h, c, h.obj_valid):
                np.testing.assert_array_equal(goals.satisfies(h, g), _satisfies_loop(h, g),
                                              err_msg=g.text)
                assert goals.satisfies(h, g).any()
                kinds.add(g.relation)
    assert kinds == set(goals.RELATIONS)


def test_goal_text():
    plant, bathroom = CATEGORIES.index("plant"), ROOM_TYPES.index("bathroom")
    assert goals.Goal(plant, "in_room", bathroom).text == "plant in the bathroom"
    tv = CATEGORIES.index("tv_monitor")
    assert goals.Goal(CATEGORIES.index("chair"), "near", tv).text == "chair near a tv monitor"
    red = [n for n, _ in COLOURS].index("red")
    assert goals.Goal(CATEGORIES.index("sofa"), "colour", red).text == "the red sofa"
    assert goals.Goal(tv).text == "tv_monitor"  # plain goals keep habitat's category name
    with pytest.raises(ValueError, match="unknown relation"):
        goals.satisfies(generate_house(0), goals.Goal(plant, "under"))


def test_painted_objects_wear_their_colour(houses):
    painted = 0
    for h in houses:
        for k in np.flatnonzero(h.obj_valid & (h.obj_colour >= 0)):
            assert CATEGORIES[h.obj_category[k]] in COLOURED_PARTS
            boxes = h.box_valid & (h.box_inst == k + 1)
            want = np.array(COLOURS[h.obj_colour[k]][1])
            # the painted parts (at least one box) sit within jitter and shading of the paint
            err = np.abs(h.box_rgba[boxes, :3] - want).max(axis=1)
            assert (err < 0.25).any()
            painted += 1
    assert painted >= 4


@pytest.fixture(scope="module")
def context_episodes():
    return ep_lib.make_episodes("hm3d-like", 1, range(2), CFG)


def test_context_episodes_count_only_admitted_instances(context_episodes):
    eps = context_episodes
    res = CFG.for_split("hm3d-like").nav.resolution
    ok = np.flatnonzero(eps.feasible)
    assert len(ok) >= 8
    relations = {eps.goal[n].relation for n in ok}
    assert relations - {"none"}, "context=1 should give relations"
    for n in ok:
        b, g = eps.house_index[n], eps.goal[n]
        house = jax.tree.map(lambda v: v[b], eps.houses)
        reachable = eps.view_points[b].any(axis=(1, 2))
        np.testing.assert_array_equal(eps.goal_mask[n], goals.satisfies(house, g) & reachable)
        assert eps.goal_text[n] == g.text and eps.object_category[n] == g.category
        # the field is zero exactly on the admitted instances' view points
        vp = (eps.view_points[b] & eps.goal_mask[n][:, None, None]).any(axis=0)
        np.testing.assert_array_equal(eps.goal_field[n] == 0.0, vp & eps.nav[b])
        assert eps.goal_mask[n][eps.closest_object[n]]
        i, j = ((eps.start_pose[n, 1::-1] - eps.houses.bounds[b, 1::-1]) / res).astype(int)
        assert eps.goal_field[n, i, j] == pytest.approx(eps.d0[n])


def test_category_twins_keep_the_episode_and_tell_only_the_category(context_episodes):
    eps = context_episodes
    chunks, rows = [eps], [(0, n) for n in np.flatnonzero(eps.feasible)]
    truth, start, meta = objectnav_episodes.episode_inputs(chunks, rows)
    twins, twin_start, twin_meta, of = objectnav_episodes.category_twins(
        chunks, rows, truth, start, meta)
    assert 0 < len(of) <= len(rows) and len(twin_meta) == len(of)
    for t, n in enumerate(of):
        b, g = eps.house_index[rows[n][1]], eps.goal[rows[n][1]]
        house = jax.tree.map(lambda v: v[b], eps.houses)
        reachable = eps.view_points[b].any(axis=(1, 2))
        category = goals.satisfies(house, goals.Goal(g.category)) & reachable
        assert g.relation != "none"
        # scored as the original: the same start, house and DistanceToGoal field ...
        np.testing.assert_array_equal(twin_start[t], start[n])
        np.testing.assert_array_equal(twins.goal_field[t], truth.goal_field[n])
        np.testing.assert_array_equal(twins.house.obj_aabb[t], truth.house.obj_aabb[n])
        assert twins.goal[t] == truth.goal[n]
        # ... told only the category: all its reachable instances, no room named
        np.testing.assert_array_equal(twins.goal_mask[t], category)
        assert truth.goal_mask[n].sum() < category.sum()
        assert not (truth.goal_mask[n] & ~twins.goal_mask[t]).any()
        assert twins.goal_room[t] == -1
        assert twin_meta[t]["goal_text"] == goals.Goal(g.category, name=g.name).text
        assert twin_meta[t]["told"] == "category"
        assert twin_meta[t]["relation"] == g.relation == meta[n]["relation"]
        assert twin_meta[t]["episode_id"] == meta[n]["episode_id"]
    # an episode left out is one whose relation admits every reachable instance of its category
    for n in sorted(set(range(len(rows))) - set(of.tolist())):
        b, g = eps.house_index[rows[n][1]], eps.goal[rows[n][1]]
        house = jax.tree.map(lambda v: v[b], eps.houses)
        category = (goals.satisfies(house, goals.Goal(g.category))
                    & eps.view_points[b].any(axis=(1, 2)))
        assert g.relation == "none" or truth.goal_mask[n].sum() == category.sum()


def test_context_episodes_are_reproducible(context_episodes):
    again = ep_lib.make_episodes("hm3d-like", 1, range(2), CFG)
    assert again.goal_text == context_episodes.goal_text
    np.testing.assert_array_equal(again.start_pose, context_episodes.start_pose)


def test_presence_follows_the_relation(houses):
    """"plant in the bathroom": a plant in view is a yes only if it stands in a bathroom."""
    for h in houses:
        plant = CATEGORIES.index("plant")
        rooms = {int(h.room_type[h.obj_room[k]]): k
                 for k in np.flatnonzero(h.obj_valid & (h.obj_category == plant))}
        if len(rooms) >= 2:
            break
    else:
        pytest.skip("no house with plants in two room types")
    (r_in, k_in), (_, k_out) = list(rooms.items())[:2]
    goal = goals.Goal(plant, "in_room", r_in)
    house = jax.tree.map(jnp.asarray, h)
    truth = EpisodeTruth(house=house, goal_field=jnp.zeros((4, 4)), grid_origin=jnp.zeros(2),
                         goal=jnp.int32(plant), goal_mask=jnp.asarray(goals.satisfies(h, goal)),
                         goal_room=jnp.int32(r_in), vlm_kind=jnp.int32(0), driver=jnp.int32(0),
                         perception=perception_params())
    vlm, key = SimVLM(), jax.random.PRNGKey(0)
    depth = jnp.full((30, 40), 2.0)
    for k, want in ((k_in, True), (k_out, False)):
        inst = jnp.zeros((30, 40), jnp.int32).at[5:20, 5:20].set(k + 1)
        assert (float(vlm.presence(key, truth, inst, depth)) > 0.5) == want
