"""What the segmenter sees in a split's houses, and the false-detection rate that matches a
published precision.

``python -m experiments.studies.perception_stats [--split hm3d-like] [--houses 16] [--frames 32]``
renders frames from uniformly random navigable poses (random yaw) of the split's first houses
and counts, per frame and goal category, the visible goal instances G and the visible
look-alikes L (``sims.perception.lookalike_matrix``): what the segmenter's per-frame rates act on. A
segmenter that misses a goal instance with ``seg_miss`` and returns a look-alike with
``seg_false`` then proposes targets with precision

    P = (1 - seg_miss) G / ((1 - seg_miss) G + seg_false L)

(means over frames), so the ``seg_false`` that gives a target precision P* is
``(1 - seg_miss) G (1 - P*) / (P* L)``. The targets are GroundingDINO's proposal precision on
HM3D per goal category (box threshold 0.4, the goal alone as caption: chair 83.5 %, bed 76.9,
toilet 71.4, couch 52.8, tv 23.4, potted plant 0.0; 43.6 % overall), from third-party logs
(`../shared/reference/CALIBRATION.md` section 3, tag [T]: the only figures found). A rate
above 1 means the houses hold too few look-alikes for that precision at any rate.
"""
from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from sims.perception import PERCEPTION_DEFAULTS, lookalike_matrix
from sims import episode_cache
from sims import episodes as ep_lib
from sims.house import CATEGORIES
from sims.render import Camera, render, visible_instances
from sims.splits import load_split

# GroundingDINO proposal precision on HM3D by goal category (CALIBRATION.md section 3, [T]).
PUBLISHED_PRECISION = {"chair": 0.835, "bed": 0.769, "toilet": 0.714, "sofa": 0.528,
                       "tv_monitor": 0.234, "plant": 0.0}
PUBLISHED_OVERALL = 0.436


def precision(g, l, seg_miss: float, seg_false: float):
    """Proposal precision of the segmenter's rates on frames with means g goal instances and
    l look-alikes in view (nan where it proposes nothing)."""
    g, l = np.asarray(g, np.float64), np.asarray(l, np.float64)
    tp, fp = (1.0 - seg_miss) * g, seg_false * l
    return np.where(tp + fp > 0, tp / np.maximum(tp + fp, 1e-12), np.nan)


def seg_false_for(g, l, seg_miss: float, target: float):
    """The ``seg_false`` whose ``precision`` is ``target`` (inf without look-alikes in view
    or for a target of 0)."""
    g, l = np.asarray(g, np.float64), np.asarray(l, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where((l > 0) & (target > 0),
                        (1.0 - seg_miss) * g * (1.0 - target) / (target * l), np.inf)


def frame_counts(split: str, houses: int, frames: int, seed: int = 0,
                 cam: Camera = Camera(width=160, height=120)) -> dict:
    """Per goal category of ``split``: {"goal": (F,) visible goal instances per frame,
    "lookalike": (F,) visible look-alikes}, over ``houses * frames`` frames."""
    eps = episode_cache.make_episodes(split, seed, range(houses),
                                      ep_lib.EpisodeConfig(episodes_per_house=1))
    h = eps.houses
    rng = np.random.default_rng(seed)
    poses, which = [], []
    for k in range(houses):
        ii, jj = np.nonzero(eps.nav[k])
        pick = rng.integers(0, len(ii), frames)
        res = ep_lib.EpisodeConfig().for_split(split).nav.resolution
        x = h.bounds[k, 0] + (jj[pick] + 0.5) * res
        y = h.bounds[k, 1] + (ii[pick] + 0.5) * res
        poses.append(np.stack([x, y, rng.uniform(-np.pi, np.pi, frames)], -1))
        which.append(np.full(frames, k))
    poses, which = np.concatenate(poses).astype(np.float32), np.concatenate(which)
    n_obj = h.obj_valid.shape[1]

    @jax.jit
    def seen(house, pose):
        return jax.vmap(lambda hh, p: visible_instances(render(hh, p, cam).inst, n_obj))(
            house, pose)

    visible = np.concatenate([
        np.asarray(seen(jax.tree.map(lambda v: jnp.asarray(v[which[s:s + 64]]), h),
                        jnp.asarray(poses[s:s + 64])))
        for s in range(0, len(poses), 64)])
    visible &= h.obj_valid[which]
    cats = h.obj_category[which]  # (F, O)
    looks = lookalike_matrix()
    out = {}
    for c in load_split(split).goal_categories:
        g = CATEGORIES.index(c)
        out[c] = {"goal": (visible & (cats == g)).sum(1),
                  "lookalike": (visible & looks[g][cats]).sum(1)}
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m experiments.studies.perception_stats",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--split", default="hm3d-like")
    parser.add_argument("--houses", type=int, default=16)
    parser.add_argument("--frames", type=int, default=32, help="frames per house")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    counts = frame_counts(args.split, args.houses, args.frames, args.seed)
    miss, false = PERCEPTION_DEFAULTS["seg_miss"], PERCEPTION_DEFAULTS["seg_false"]
    print(f"{args.split}: {args.houses} houses x {args.frames} frames (160x120, random "
          f"navigable poses); segmenter defaults seg_miss {miss}, seg_false {false}")
    print("| goal | goal instances in view / frame | look-alikes in view / frame | "
          "precision at the defaults | published precision | seg_false for it |")
    print("|---|---|---|---|---|---|")
    rows = {}
    for c, k in counts.items():
        g, l = float(k["goal"].mean()), float(k["lookalike"].mean())
        target = PUBLISHED_PRECISION.get(c, PUBLISHED_OVERALL)
        rows[c] = dict(goal=g, lookalike=l, precision=float(precision(g, l, miss, false)),
                       target=target, seg_false=float(seg_false_for(g, l, miss, target)))
        r = rows[c]
        print(f"| {c} | {g:.3f} | {l:.3f} | {r['precision']:.3f} | {target:.3f} | "
              f"{r['seg_false']:.3g} |")
    g = np.mean([r["goal"] for r in rows.values()])
    l = np.mean([r["lookalike"] for r in rows.values()])
    overall = dict(goal=float(g), lookalike=float(l),
                   precision=float(precision(g, l, miss, false)), target=PUBLISHED_OVERALL,
                   seg_false=float(seg_false_for(g, l, miss, PUBLISHED_OVERALL)))
    print(f"| all (categories equally) | {g:.3f} | {l:.3f} | {overall['precision']:.3f} | "
          f"{PUBLISHED_OVERALL:.3f} | {overall['seg_false']:.3g} |")
    rows["all"] = overall
    return rows


if __name__ == "__main__":
    main()
