"""What a split's houses and episodes look like: the figures that calibrate it against its
benchmark (FACTS section 9: median start-to-goal geodesic distance, rooms per house)."""
from __future__ import annotations

import collections

import numpy as np

from sims import episodes as ep_lib
from sims.house import CATEGORIES, ROOM_TYPES
from sims.splits import load_split


def split_stats(split: str, houses: int = 16, seed: int = 0) -> dict:
    """Statistics of the first ``houses`` houses of (split, seed) and their episodes.

    Returns a dict: split, version, houses, episodes, feasible, geodesic_median / geodesic_mean /
    geodesic_p90 (m, feasible episodes), euclidean_median (m), rooms_median, rooms_mean,
    room_types {name: count}, categories {goal name: episodes}.
    """
    definition = load_split(split)
    eps = ep_lib.make_episodes(split, seed, range(houses))
    ok = eps.feasible
    d0 = eps.d0[ok]
    rooms = eps.houses.room_valid.sum(axis=1)
    types = collections.Counter(ROOM_TYPES[t] for h in range(houses)
                                for t in eps.houses.room_type[h][eps.houses.room_valid[h]])
    cats = collections.Counter(CATEGORIES[eps.object_category[i]] for i in np.flatnonzero(ok))
    return dict(
        split=split, version=definition.version, houses=houses, episodes=len(ok),
        feasible=int(ok.sum()),
        geodesic_median=float(np.median(d0)), geodesic_mean=float(np.mean(d0)),
        geodesic_p90=float(np.percentile(d0, 90)),
        euclidean_median=float(np.median(eps.euclidean[ok])),
        rooms_median=float(np.median(rooms)), rooms_mean=float(np.mean(rooms)),
        room_types=dict(sorted(types.items())),
        categories={c: cats.get(c, 0) for c in definition.goal_categories})


def format_stats(s: dict) -> str:
    lines = [f"{s['split']} v{s['version']}: {s['houses']} houses, {s['feasible']}/{s['episodes']} "
             f"feasible episodes",
             f"  geodesic start-to-goal: median {s['geodesic_median']:.2f} m, mean "
             f"{s['geodesic_mean']:.2f} m, p90 {s['geodesic_p90']:.2f} m; euclidean median "
             f"{s['euclidean_median']:.2f} m",
             f"  rooms per house: median {s['rooms_median']:.1f}, mean {s['rooms_mean']:.2f}",
             "  room types: " + ", ".join(f"{k} {v}" for k, v in s["room_types"].items()),
             "  episodes per goal: " + ", ".join(f"{k} {v}" for k, v in s["categories"].items())]
    return "\n".join(lines)
