"""Episode set-up with and without the episode cache (``sims.episode_cache``).

``python -m experiments.bench.bench_episodes --episodes 64 [--split hm3d-like]``: selects the run's
episodes (``runner.select_episodes``, as ``ofjax run`` does) twice in one process with a new,
empty cache directory: the first time generates them and writes the cache, the second reads it
(the in-process memo cleared in between). Prints both times and the cache's size.

``--stages [--batches 64:256,64:1024]``: generates the houses of ``--episodes`` episodes without
the cache, twice per (houses per grid call : episodes per field call) in one process (the
first pass compiles, the second does not), and prints each stage's seconds
(``sims.episodes.make_episodes``'s ``timings``): where a cold run's episode set-up goes.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import tempfile
import time

import numpy as np

from experiments.eval import runner
from sims import episode_cache
from sims import episodes as ep_lib
from sims import objectnav_episodes


def bench_episodes(episodes: int, split: str = "hm3d-like", seed: int = 0) -> dict:
    """{"generate_s", "read_s", "cache_bytes", "episodes"} for ``episodes`` of ``split``."""
    cfg = runner.RunConfig(episodes=episodes, split=split, seed=seed, vlm="semantic",
                           progress=False)
    ep_cfg = ep_lib.EpisodeConfig(context=cfg.goal_context)
    directory = tempfile.mkdtemp(prefix="ofjax-bench-episodes-")
    old = os.environ.get(episode_cache.ENV)
    os.environ[episode_cache.ENV] = directory
    try:
        times = []
        for _ in range(2):
            objectnav_episodes.select.cache_clear()
            t0 = time.perf_counter()
            _, rows, _ = runner.select_episodes(cfg, ep_cfg)
            times.append(time.perf_counter() - t0)
        size = sum(os.path.getsize(os.path.join(directory, f)) for f in os.listdir(directory))
    finally:
        shutil.rmtree(directory, ignore_errors=True)
        if old is None:
            os.environ.pop(episode_cache.ENV)
        else:
            os.environ[episode_cache.ENV] = old
    return {"episodes": len(rows), "generate_s": times[0], "read_s": times[1],
            "cache_bytes": size}


def bench_stages(episodes: int, split: str = "hm3d-like", seed: int = 0,
                 batches=((None, None),)) -> list[dict]:
    """One row per ((house batch, field batch), pass): {"batches", "pass", stage: seconds,
    "total", "digest"}; the digest (of the goal fields, view points, starts and closest goals)
    is the same for every batch, or the batch changed the episodes. None: the backend's."""
    cfg = ep_lib.EpisodeConfig().for_split(split)
    houses = range(-(-episodes // cfg.episodes_per_house))
    rows = []
    for hb, fb in batches:
        one = ep_lib.EpisodeConfig(house_batch=hb, field_batch=fb)
        for label in ("compile+run", "run"):
            t = {}
            t0 = time.perf_counter()
            eps = ep_lib.make_episodes(split, seed, houses, one, timings=t)
            total = time.perf_counter() - t0
            digest = hashlib.sha256()
            for a in (eps.goal_field, eps.view_points, eps.start_pose, eps.closest_object):
                digest.update(np.ascontiguousarray(a).tobytes())
            used = one.for_split(split)
            rows.append({"batches": f"{used.house_batch}:{used.field_batch}", "pass": label,
                         **t, "total": total, "digest": digest.hexdigest()[:12]})
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m experiments.bench.bench_episodes",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--split", default="hm3d-like")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--stages", action="store_true",
                        help="time each stage of episode generation (no cache)")
    parser.add_argument("--batches", default="",
                        help="with --stages: comma-separated HOUSES:EPISODES, houses per grid "
                             "call and episodes per field call (default: the backend's)")
    args = parser.parse_args(argv)
    if args.stages:
        batches = tuple(tuple(int(x) for x in b.split(":")) for b in args.batches.split(",")
                        if b) or ((None, None),)
        rows = bench_stages(args.episodes, args.split, args.seed, batches)
        names = [k for k in rows[0] if k not in ("batches", "pass", "digest")]
        print("| houses:episodes per call | pass | " + " | ".join(names) + " | digest |")
        print("|---|---|" + "---|" * len(names) + "---|")
        for r in rows:
            print(f"| {r['batches']} | {r['pass']} | "
                  + " | ".join(f"{r[k]:.2f}" for k in names) + f" | {r['digest']} |")
        return rows
    r = bench_episodes(args.episodes, args.split, args.seed)
    print(f"{r['episodes']} {args.split} episodes: generated and cached in {r['generate_s']:.1f} "
          f"s, read back in {r['read_s']:.2f} s; cache {r['cache_bytes'] / 1e6:.1f} MB")
    return r


if __name__ == "__main__":
    main()
