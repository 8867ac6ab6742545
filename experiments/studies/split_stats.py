"""What a split's houses and episodes look like, beside the real benchmark's statistics.

``ofjax world stats --split NAME`` prints the split's figures (rooms and navigable area per
floor, objects per room and per square metre of navigable floor, instances of each goal
category per house and the share of houses holding one, the look-alike distractors, the
start-to-goal geodesic distance) next to those of the benchmark it stands in for, each with
its source (``sims/benchmark_stats.json``). A procedural house is one floor, so its figures
are per floor, as one HM3D v2 episode sees them.
"""
from __future__ import annotations

import collections
import json
import os

import numpy as np

from sims import episodes as ep_lib
from sims import vocabulary
from sims.house import CATEGORIES, ROOM_TYPES
from sims.splits import load_split

BENCHMARK_STATS = os.path.join(os.path.dirname(ep_lib.__file__), "benchmark_stats.json")
DISTRACTORS = ("picture", "cushion", "table")  # the look-alikes HM3D scenes hold most of


def benchmark_stats(split: str) -> dict:
    """The real benchmark's figures for ``split`` (its name before any ":subset"):
    {"benchmark": name, "figures": {figure: ([mean, median], source)}}."""
    with open(BENCHMARK_STATS) as f:
        table = json.load(f)
    return table.get(split.split(":")[0], {"benchmark": "none recorded", "figures": {}})


def split_stats(split: str, houses: int = 16, seed: int = 0) -> dict:
    """Statistics of the first ``houses`` houses of (split, seed) and their episodes.

    Returns a dict: split, version, houses, episodes, feasible, geodesic_median / geodesic_mean /
    geodesic_p90 (m, feasible episodes), euclidean_median (m), rooms_median, rooms_mean,
    room_types {name: count}, categories {goal name: episodes}, and figures {name: (mean,
    median)} over houses under the names of ``sims/benchmark_stats.json``.
    """
    definition = load_split(split)
    eps = ep_lib.make_episodes(split, seed, range(houses))
    h = eps.houses
    ok = eps.feasible
    d0 = eps.d0[ok]
    rooms = h.room_valid.sum(axis=1)
    types = collections.Counter(ROOM_TYPES[t] for k in range(houses)
                                for t in h.room_type[k][h.room_valid[k]])
    cats = collections.Counter(CATEGORIES[eps.object_category[i]] for i in np.flatnonzero(ok))
    res = ep_lib.EpisodeConfig().for_split(split).nav.resolution
    nav_m2 = eps.nav.sum(axis=(1, 2)) * res * res
    objects = h.obj_valid.sum(axis=1)
    per_house = dict(rooms_per_floor=rooms, navigable_m2_per_floor=nav_m2,
                     objects_per_room=objects / np.maximum(rooms, 1),
                     objects_per_m2=objects / np.maximum(nav_m2, 1e-9))
    base = np.array([CATEGORIES.index(vocabulary.base_of(c)) for c in CATEGORIES])
    for c in definition.goal_categories + DISTRACTORS:
        # a category with its open-vocabulary variants ("side table" is a table)
        count = (h.obj_valid & (base[h.obj_category] == CATEGORIES.index(c))).sum(axis=1)
        per_house[f"{c}_instances"] = count
        if c in definition.goal_categories:
            per_house[f"{c}_share"] = (count > 0).astype(float)
    figures = {k: (float(np.mean(v)), float(np.median(v))) for k, v in per_house.items()}
    figures["geodesic_m"] = (float(np.mean(d0)), float(np.median(d0)))
    return dict(
        split=split, version=definition.version, houses=houses, episodes=len(ok),
        feasible=int(ok.sum()),
        geodesic_median=float(np.median(d0)), geodesic_mean=float(np.mean(d0)),
        geodesic_p90=float(np.percentile(d0, 90)),
        euclidean_median=float(np.median(eps.euclidean[ok])),
        rooms_median=float(np.median(rooms)), rooms_mean=float(np.mean(rooms)),
        room_types=dict(sorted(types.items())),
        categories={c: cats.get(c, 0) for c in definition.goal_categories}, figures=figures)


def _pair(v) -> str:
    mean, median = v
    return f"{mean:.3g}" + ("" if median is None else f" / {median:.3g}")


def format_stats(s: dict) -> str:
    lines = [f"{s['split']} v{s['version']}: {s['houses']} houses, {s['feasible']}/{s['episodes']} "
             f"feasible episodes",
             f"  geodesic start-to-goal: median {s['geodesic_median']:.2f} m, mean "
             f"{s['geodesic_mean']:.2f} m, p90 {s['geodesic_p90']:.2f} m; euclidean median "
             f"{s['euclidean_median']:.2f} m",
             f"  rooms per house: median {s['rooms_median']:.1f}, mean {s['rooms_mean']:.2f}",
             "  room types: " + ", ".join(f"{k} {v}" for k, v in s["room_types"].items()),
             "  episodes per goal: " + ", ".join(f"{k} {v}" for k, v in s["categories"].items())]
    real = benchmark_stats(s["split"])
    lines += ["", f"figure (mean / median) | {s['split']} | {real['benchmark']} | source",
              "---|---|---|---"]
    for name, value in s["figures"].items():
        ref, source = real["figures"].get(name, (None, "not recorded"))
        lines.append(f"{name} | {_pair(value)} | {'-' if ref is None else _pair(ref)} | "
                     f"{source}")
    return "\n".join(lines)
