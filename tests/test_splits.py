"""Splits as data: loading, validation, houses furnished from a split, episodes per split."""
import gzip
import json

import numpy as np
import pytest

from sims import episodes as ep_lib
from sims import splits
from sims.export import export_world
from sims.furniture import group_categories
from sims.generator import generate_house
from sims.house import CATEGORIES, GOAL_CATEGORIES, ROOM_TYPES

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
])
def test_a_bad_split_file_is_a_clear_error(tmp_path, monkeypatch, edit, message):
    d = json.loads((splits.SPLIT_DIR / "hm3d-like.json").read_text())
    edit(d)
    (tmp_path / "broken.json").write_text(json.dumps(d))
    monkeypatch.setattr(splits, "SPLIT_DIR", tmp_path)
    splits.load_split.cache_clear()
    try:
        with pytest.raises(ValueError, match=message):
            splits.load_split("broken")
    finally:
        splits.load_split.cache_clear()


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
    return ep_lib.make_episodes("mp3d-like", 0, range(2),
                                ep_lib.EpisodeConfig(episodes_per_house=6))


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
    from experiments import runner
    cfg = runner.RunConfig(split="mp3d-like", episodes=4)
    chunks, rows, _ = runner.select_episodes(cfg, ep_lib.EpisodeConfig())
    truth, start, meta = runner.episode_inputs(chunks, rows)
    for n, (c, i) in enumerate(rows):
        eps = chunks[c]
        assert CATEGORIES[truth.goal[n]] == meta[n]["object_category"] == eps.goal_text[i]
        np.testing.assert_array_equal(truth.goal_field[n], eps.goal_field[i])
        np.testing.assert_array_equal(truth.goal_mask[n], eps.goal_mask[i])
        assert (truth.house.obj_category[n][truth.house.obj_valid[n]] == truth.goal[n]).any()


def test_split_stats_agree_with_the_episodes():
    from experiments.split_stats import format_stats, split_stats
    s = split_stats("hm3d-like", houses=2, seed=3)
    eps = ep_lib.make_episodes("hm3d-like", 3, range(2))
    d0 = eps.d0[eps.feasible]
    assert s["episodes"] == len(eps.feasible) and s["feasible"] == len(d0)
    assert s["geodesic_median"] == pytest.approx(float(np.median(d0)))
    assert s["rooms_mean"] == pytest.approx(float(eps.houses.room_valid.sum(1).mean()))
    assert sum(s["categories"].values()) == len(d0)
    assert sum(s["room_types"].values()) == int(eps.houses.room_valid.sum())
    assert f"hm3d-like v{splits.load_split('hm3d-like').version}" in format_stats(s)


def test_benchmark_episode_count_comes_from_the_split():
    from experiments.cli import build_parser, episode_count
    args = build_parser().parse_args(["run", "--episodes", "benchmark", "--split", "mp3d-like"])
    assert episode_count(args.episodes, args.split) == 2195
    args = build_parser().parse_args(["run", "--episodes", "benchmark"])
    assert episode_count(args.episodes, args.split) == 2000
    assert episode_count(build_parser().parse_args(["run", "--episodes", "7"]).episodes,
                         "hm3d-like") == 7
