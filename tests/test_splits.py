"""Splits as data: loading, validation, houses furnished from a split, episodes per split."""
import gzip
import json

import numpy as np
import pytest

from sims import episodes as ep_lib
from sims import furniture, objectnav_episodes, splits, vocabulary
from sims.export import export_world
from sims.furniture import group_categories
from sims.generator import generate_house, toy_house
from sims.house import CATEGORIES, GOAL_CATEGORIES, ROOM_TYPES, HouseSpec

# FACTS section 9: MP3D ObjectNav task category ids
MP3D_IDS = ("chair table picture cabinet cushion sofa bed chest_of_drawers plant sink toilet "
            "stool towel tv_monitor shower bathtub counter fireplace gym_equipment seating "
            "clothes").split()


def test_the_benchmark_splits_are_defined():
    assert {"hm3d-like", "mp3d-like"} <= set(splits.available())
    hm3d, mp3d = splits.load_split("hm3d-like"), splits.load_split("mp3d-like")
    assert hm3d.goal_categories == GOAL_CATEGORIES and hm3d.default_episodes == 2000
    assert mp3d.goal_categories == tuple(MP3D_IDS) and mp3d.default_episodes == 2195
    assert all(CATEGORIES[i] == c for i, c in zip(mp3d.goal_ids, mp3d.goal_categories))


def test_unknown_split_names_the_known_ones():
    with pytest.raises(ValueError, match="hm3d-like"):
        splits.load_split("nope-like")


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["goal_categories"].append("dragon"), "dragon"),
    (lambda d: d["room_priors"]["bedroom"].append(["throne", 0.5, "wall"]), "throne"),
    (lambda d: d["room_priors"]["bedroom"].append(["bed", 1.5, "wall"]), "1.5"),
    (lambda d: d["room_priors"].pop("office"), "office"),
    (lambda d: d.pop("version"), "version"),
    (lambda d: d["house_presence"].update(plant=1.5), "house_presence"),
    (lambda d: d["house_presence"].update(dragon=0.5), "dragon"),
])
def test_a_bad_split_file_is_a_clear_error(tmp_path, monkeypatch, edit, message):
    with pytest.raises(ValueError, match=message):
        _load_edited(tmp_path, monkeypatch, "hm3d-like", edit, "broken")


def _load_edited(tmp_path, monkeypatch, source: str, edit, name: str):
    """``load_split(name)`` of a copy of split file ``source`` changed by ``edit(d)``, saved as
    broken.json in a directory of its own."""
    d = json.loads((splits.SPLIT_DIR / f"{source}.json").read_text())
    edit(d)
    (tmp_path / "broken.json").write_text(json.dumps(d))
    monkeypatch.setattr(splits, "SPLIT_DIR", tmp_path)
    splits.load_split.cache_clear()
    try:
        return splits.load_split(name)
    finally:
        splits.load_split.cache_clear()


def test_house_presence_decides_which_houses_hold_a_category(tmp_path, monkeypatch):
    """A category of presence 0 is in no house; at hm3d-like's 0.5 (HM3D v2 val: 18 of 36
    scenes hold a plant) some houses hold one and some do not."""
    plant = CATEGORIES.index("plant")

    def plants(split, seeds):
        return [bool(((h.obj_category == plant) & h.obj_valid).any())
                for h in (generate_house(s, split=split) for s in seeds)]

    d = json.loads((splits.SPLIT_DIR / "hm3d-like.json").read_text())
    assert d["house_presence"] == {"plant": 0.5}
    d["house_presence"] = {"plant": 0.0}
    (tmp_path / "no-plants.json").write_text(json.dumps(d))
    monkeypatch.setattr(splits, "SPLIT_DIR", tmp_path)
    splits.load_split.cache_clear()
    try:
        assert not any(plants("no-plants", range(12)))
    finally:
        monkeypatch.undo()
        splits.load_split.cache_clear()
    held = plants("hm3d-like", range(12))
    assert 0 < sum(held) < len(held)


def test_mp3d_like_houses_hold_all_21_categories_and_follow_room_priors():
    seen, in_room = set(), {}
    mp3d = splits.load_split("mp3d-like")
    for seed in range(40):
        h = generate_house(seed, split="mp3d-like")
        cats = [CATEGORIES[c] for c in h.obj_category[h.obj_valid]]
        assert len(set(cats) & set(mp3d.goal_categories)) >= mp3d.min_goal_categories
        seen |= set(cats)
        for c, r in zip(cats, h.obj_room[h.obj_valid]):
            in_room.setdefault(c, set()).add(int(h.room_type[r]))
    assert set(MP3D_IDS) <= seen
    # objects only appear in room types whose priors can yield them
    for c, rooms in in_room.items():
        allowed = {ROOM_TYPES.index(r) for r, groups in mp3d.room_priors.items()
                   if any(c in group_categories(g) for g, _, _ in groups)}
        assert rooms <= allowed, (c, rooms, allowed)


def test_same_split_seed_index_same_house_and_splits_differ():
    a, b = generate_house(7, split="mp3d-like"), generate_house(7, split="mp3d-like")
    np.testing.assert_array_equal(a.box_pos, b.box_pos)
    np.testing.assert_array_equal(a.obj_category, b.obj_category)
    c = generate_house(7, split="hm3d-like")
    assert not np.array_equal(a.obj_category, c.obj_category)


@pytest.fixture(scope="module")
def mp3d_episodes():
    return ep_lib.make_episodes("mp3d-like", 0, range(1),
                                ep_lib.EpisodeConfig(episodes_per_house=8))


def test_mp3d_episodes_use_the_splits_task_ids(mp3d_episodes):
    eps = mp3d_episodes
    goal_ids = np.asarray(splits.load_split("mp3d-like").goal_ids)
    assert eps.goal_field.shape[0] == len(eps.feasible)
    ok = eps.feasible
    assert ok.any()
    np.testing.assert_array_equal(eps.object_category[ok], goal_ids[eps.category[ok]])
    assert [eps.goal_text[i] for i in np.flatnonzero(ok)] == \
        [MP3D_IDS[c] for c in eps.category[ok]]
    for n in np.flatnonzero(ok):
        b, house = eps.house_index[n], eps.houses
        assert (house.obj_category[b][house.obj_valid[b]] == eps.object_category[n]).any()
        assert house.obj_category[b][eps.closest_object[n]] == eps.object_category[n]


def test_mp3d_export_carries_the_splits_category_ids(tmp_path):
    paths = export_world(0, tmp_path, split="mp3d-like")
    with gzip.open(paths["episodes"], "rt") as f:
        data = json.load(f)
    assert data["category_to_task_category_id"] == {c: i for i, c in enumerate(MP3D_IDS)}
    for key, goals in data["goals_by_category"].items():
        assert all(g["object_category"] in MP3D_IDS for g in goals)
        assert {key} == {f"house_00000_{g['object_category']}" for g in goals}
    assert all(e["object_category"] in MP3D_IDS for e in data["episodes"])


def test_runner_inputs_match_goal_objects_and_fields_on_mp3d():
    from experiments.eval import runner
    cfg = runner.RunConfig(split="mp3d-like", episodes=4)
    chunks, rows, _ = runner.select_episodes(cfg, ep_lib.EpisodeConfig())
    truth, start, meta = objectnav_episodes.episode_inputs(chunks, rows)
    for n, (c, i) in enumerate(rows):
        eps = chunks[c]
        assert CATEGORIES[truth.goal[n]] == meta[n]["object_category"] == eps.goal_text[i]
        np.testing.assert_array_equal(truth.goal_field[n], eps.goal_field[i])
        np.testing.assert_array_equal(truth.goal_mask[n], eps.goal_mask[i])
        assert (truth.house.obj_category[n][truth.house.obj_valid[n]] == truth.goal[n]).any()


def test_split_stats_agree_with_the_episodes():
    from experiments.studies.split_stats import format_stats, split_stats
    s = split_stats("hm3d-like", houses=1, seed=3)
    eps = ep_lib.make_episodes("hm3d-like", 3, range(1))
    d0 = eps.d0[eps.feasible]
    assert s["episodes"] == len(eps.feasible) and s["feasible"] == len(d0)
    assert s["geodesic_median"] == pytest.approx(float(np.median(d0)))
    assert s["rooms_mean"] == pytest.approx(float(eps.houses.room_valid.sum(1).mean()))
    assert sum(s["categories"].values()) == len(d0)
    assert sum(s["room_types"].values()) == int(eps.houses.room_valid.sum())
    assert f"hm3d-like v{splits.load_split('hm3d-like').version}" in format_stats(s)
    h = eps.houses
    objects = h.obj_valid.sum(1)
    assert s["figures"]["objects_per_room"][0] == pytest.approx(
        float((objects / h.room_valid.sum(1)).mean()))
    chairs = (h.obj_valid & (h.obj_category == CATEGORIES.index("chair"))).sum(1)
    assert s["figures"]["chair_instances"] == pytest.approx((chairs.mean(), np.median(chairs)))


def test_world_stats_print_the_benchmark_s_figures_with_their_sources():
    """Every figure the split reports that the benchmark file records is printed beside it,
    with its source tag; every recorded figure is one the split reports."""
    from experiments.studies.split_stats import benchmark_stats, format_stats, split_stats
    s = split_stats("hm3d-like", houses=1, seed=3)
    real = benchmark_stats("hm3d-like")
    assert set(real["figures"]) <= set(s["figures"])
    text = format_stats(s)
    for name, (_, source) in real["figures"].items():
        line = next(ln for ln in text.splitlines() if ln.startswith(name + " |"))
        assert source in line and source[:3] in ("[C]", "[V]", "[M]")
    assert benchmark_stats("ovon-like:val_unseen")["benchmark"] == "HM3D-OVON val"


def test_benchmark_episode_count_comes_from_the_split():
    from experiments.cli import build_parser
    from experiments.cli_args import episode_count
    args = build_parser().parse_args(["run", "--episodes", "benchmark", "--split", "mp3d-like"])
    assert episode_count(args.episodes, args.split) == 2195
    args = build_parser().parse_args(["run", "--episodes", "benchmark"])
    assert episode_count(args.episodes, args.split) == 2000
    assert episode_count(build_parser().parse_args(["run", "--episodes", "7"]).episodes,
                         "hm3d-like") == 7


# --------------------------------------------------------------------------- ovon-like

def test_ovon_like_subsets_follow_ovons_rules():
    names = {k: set(splits.load_split(f"ovon-like:{k}").goal_categories)
             for k in ("train", "val_seen", "val_seen_synonyms", "val_unseen")}
    assert len(set().union(*names.values())) >= 150  # open vocabulary: at least 150 names
    assert names["val_seen"] <= names["train"] and names["val_seen_synonyms"] <= names["train"]
    assert not names["val_unseen"] & names["train"]
    assert all(vocabulary.synonyms(n) for n in names["val_seen_synonyms"])
    assert splits.load_split("ovon-like").name == "ovon-like:val_unseen"  # the paper's subset
    ovon = splits.load_split("ovon-like:val_seen")
    assert ovon.default_episodes == 3000 and ovon.success_distance == 0.25
    assert "ovon-like:val_unseen" in splits.available()
    with pytest.raises(ValueError, match="ovon-like:val_seen"):
        splits.load_split("ovon-like:test")


@pytest.mark.parametrize("edit, message", [
    (lambda d: d["subsets"]["val_unseen"].append(d["subsets"]["train"][0]), "val_unseen names in"),
    (lambda d: d["subsets"]["val_seen"].append(d["subsets"]["val_unseen"][0]), "not in train"),
    (lambda d: d["subsets"]["val_seen_synonyms"].append(d["subsets"]["val_unseen"][0]),
     "val_seen_synonyms names not in train"),
    (lambda d: d["subsets"]["train"].append("unicorn"), "unicorn"),
])
def test_a_bad_ovon_file_is_a_clear_error(tmp_path, monkeypatch, edit, message):
    with pytest.raises(ValueError, match=message):
        _load_edited(tmp_path, monkeypatch, "ovon-like", edit, "broken:val_seen")


def test_a_name_without_synonyms_cannot_be_a_synonym_goal(tmp_path, monkeypatch):
    monkeypatch.setattr(vocabulary, "synonyms", lambda n: () if n == "sofa" else ("x",))
    with pytest.raises(ValueError, match="without synonyms"):
        _load_edited(tmp_path, monkeypatch, "ovon-like",
                     lambda d: d["subsets"]["val_seen_synonyms"].append("sofa"), "broken:val_seen")


def test_ovon_houses_hold_vocabulary_objects_built_from_their_base():
    unseen = splits.load_split("ovon-like:val_unseen")
    found = set()
    for seed in range(3):
        h = generate_house(seed, split=unseen.name)
        cats = {CATEGORIES[c] for c in h.obj_category[h.obj_valid]}
        assert len(cats & set(unseen.goal_categories)) >= unseen.min_goal_categories
        found |= cats & set(vocabulary.NAMES)
        for o in np.flatnonzero(h.obj_valid):  # built, and below the ceiling
            boxes = h.box_valid & (h.box_inst == o + 1)
            assert boxes.any()
            assert (h.box_pos[boxes, 2] + h.box_half[boxes, 2]).max() <= 2.45 + 1e-5
    assert len(found) >= 20


def test_scaled_parts_keep_their_base_shape():
    rng = np.random.default_rng(3)
    parts = furniture.PART_BUILDERS["picture"](rng)
    out = furniture.scaled(parts, (2.0, 1.0, 1.5))
    z0 = min(lo[2] for _, lo, _ in parts)
    for (_, lo, hi), (_, lo2, hi2) in zip(parts, out):
        np.testing.assert_allclose([lo2[0], hi2[0]], [2 * lo[0], 2 * hi[0]])
        np.testing.assert_allclose([lo2[1], hi2[1]], [lo[1], hi[1]])
        np.testing.assert_allclose(lo2[2], z0 + 1.5 * (lo[2] - z0))  # grows up from its hook
        assert hi2[2] <= furniture.MAX_PART_Z


def test_synonym_goals_say_a_synonym_and_count_the_category():
    toy = toy_house(HouseSpec())
    chair, toilet = CATEGORIES.index("chair"), CATEGORIES.index("toilet")  # toilet: loo, wc
    house = toy.replace(obj_category=np.where(toy.obj_category == chair, toilet, toy.obj_category))
    reachable = house.obj_valid.copy()
    rng = np.random.default_rng(0)
    words = {ep_lib._draw_goal(rng, house, reachable, (toilet,), 0.0, True)[1].text
             for _ in range(20)}
    assert words == set(vocabulary.synonyms("toilet")) and len(words) == 2  # each, nothing else
    _, goal, mask = ep_lib._draw_goal(rng, house, reachable, (toilet,), 0.0, True)
    assert goal.category == toilet and mask.any()
    np.testing.assert_array_equal(mask, house.obj_valid & (house.obj_category == toilet))
    _, plain, _ = ep_lib._draw_goal(rng, house, reachable, (toilet,), 0.0, False)
    assert plain.text == "toilet" and plain.name == ""
    # the split's flag reaches the episodes
    assert splits.load_split("ovon-like:val_seen_synonyms").synonym_goals
    assert not splits.load_split("ovon-like:val_seen").synonym_goals
