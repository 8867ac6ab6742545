"""ObjectNav episodes of a procedural split as device inputs: which episodes a run takes, and
their ground truth stacked with a leading episode axis.

``select`` takes the first feasible episodes of a split in house order (as a habitat episode
file lists them); ``episode_inputs`` stacks them into one ``EpisodeTruth`` batch, their start
poses and the host-side metadata of each (ids, goal text) that a results row carries.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from sims import episode_cache
from sims import episodes as ep_lib
from sims.house import CATEGORIES
from sims.perception import EpisodeTruth, PerceptionParams, perception_params
from sims.splits import load_split


@functools.lru_cache(maxsize=8)
def select(split: str, seed: int, count: int, categories: tuple = (),
           ep_cfg: ep_lib.EpisodeConfig = ep_lib.EpisodeConfig()):
    """The first ``count`` feasible episodes of the split (in house order) whose category is in
    ``categories`` (empty: any goal category of the split).

    Episodes are a function of (split, seed, ...), so runs in one process (a prompt study, an
    ablation over VLM settings) draw them once.

    Returns:
      (list of Episodes, one per round of houses drawn; rows: [(round, row in it)] of the
      episodes taken, in order; the number of infeasible episodes passed over). ValueError when
      the categories yield too few feasible episodes.
    """
    goals = load_split(split).goal_categories
    wanted = {goals.index(c) for c in categories} or set(range(len(goals)))
    per_round = max(1, -(-count // ep_cfg.episodes_per_house))
    houses, rows, excluded, start = [], [], 0, 0
    while len(rows) < count:
        if start > 50 * per_round + 1000:
            raise ValueError("could not find enough feasible episodes for these categories")
        eps = episode_cache.make_episodes(split, seed, range(start, start + per_round), ep_cfg)
        for i in range(len(eps.feasible)):
            if len(rows) >= count:
                break
            if not eps.feasible[i]:
                excluded += 1
            elif eps.category[i] in wanted:
                rows.append((len(houses), i))
        houses.append(eps)
        start += per_round
    return houses, rows, excluded


def default_perception(n: int) -> PerceptionParams:
    """The default perception for each of n episodes (leading axis n)."""
    return jax.tree.map(lambda v: np.full(n, v), perception_params())


def episode_inputs(chunks, rows):
    """Per-episode device inputs of ``select``'s result: (EpisodeTruth batch, start poses
    (N, 3), metadata list). Every episode gets the oracle VLM kind, the method's agent as its
    driver and the default perception; a run's variants set their own."""
    house = jax.tree.map(lambda *xs: np.stack(xs), *[
        jax.tree.map(lambda v, c=c, i=i: v[chunks[c].house_index[i]], chunks[c].houses)
        for c, i in rows])
    cat = np.array([chunks[c].object_category[i] for c, i in rows], np.int32)
    goals = [chunks[c].goal[i] for c, i in rows]
    room = np.array([g.arg if g.relation == "in_room" else -1 for g in goals], np.int32)
    fields = np.stack([chunks[c].goal_field[i] for c, i in rows])
    truth = EpisodeTruth(house=house, goal_field=fields, grid_origin=house.bounds[:, :2], goal=cat,
                         goal_mask=np.stack([chunks[c].goal_mask[i] for c, i in rows]),
                         goal_room=room, vlm_kind=np.zeros_like(cat), driver=np.zeros_like(cat),
                         perception=default_perception(len(rows)))
    start = np.stack([chunks[c].start_pose[i] for c, i in rows])
    meta = [dict(episode_id=chunks[c].episode_id[i], scene_id=chunks[c].scene_id[i],
                 object_category=CATEGORIES[chunks[c].object_category[i]],
                 goal_text=chunks[c].goal_text[i], relation=chunks[c].goal[i].relation,
                 geodesic_distance=float(chunks[c].d0[i])) for c, i in rows]
    return truth, start, meta


def category_twins(chunks, rows, truth: EpisodeTruth, start, meta):
    """The episodes of ``episode_inputs(chunks, rows)`` whose goal has a relation picking a
    strict subset of its category's reachable instances ("plant in the bathroom" in a house
    with plants elsewhere too), each told only its category ("plant"; the goal's own word for
    it) and scored as the original is: the same house, start and DistanceToGoal field, so
    success still means reaching an instance that satisfies the relation. The segmenter, the
    VLM's frontier scores and its verification see the category's reachable instances as the
    goal, as a plain goal's would.

    Beside the originals these measure how the relation changes the route (the paper's "plant"
    against "plant in the bathroom"): told the goal an agent reaches its instances at the
    original's SR; told only the category, at its twin's.

    Returns (twins' EpisodeTruth, start poses (M, 3), metadata with ``told`` "category";
    ``twin_of`` (M,) the originals' indices into ``meta``).
    """
    plain, twin_of = [], []
    for n, (c, i) in enumerate(rows):
        eps, goal = chunks[c], chunks[c].goal[i]
        b = eps.house_index[i]
        reachable = eps.view_points[b].any(axis=(1, 2)) & eps.houses.obj_valid[b]
        category = reachable & (eps.houses.obj_category[b] == goal.category)
        if goal.relation != "none" and truth.goal_mask[n].sum() < category.sum():
            plain.append(category)
            twin_of.append(n)
    twin_of = np.asarray(twin_of, np.int64)
    twins = jax.tree.map(lambda v: np.asarray(v)[twin_of], truth)
    twins = twins.replace(goal_mask=np.asarray(plain, bool).reshape(twins.goal_mask.shape),
                          goal_room=np.full(len(twin_of), -1, np.int32))
    twin_meta = []
    for n in twin_of:
        c, i = rows[n]
        goal = chunks[c].goal[i]
        told = dataclasses.replace(goal, relation="none", arg=-1).text
        twin_meta.append(dict(meta[n], goal_text=told, told="category"))
    return twins, np.asarray(start)[twin_of], twin_meta, twin_of
