"""Episode set-up with and without the episode cache (``sims.episode_cache``).

``python -m experiments.bench_episodes --episodes 64 [--split hm3d-like]``: selects the run's
episodes (``runner.select_episodes``, as ``ofjax run`` does) twice in one process with a new,
empty cache directory: the first time generates them and writes the cache, the second reads it
(the in-process memo cleared in between). Prints both times and the cache's size.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time

from experiments import runner
from sims import episode_cache
from sims import episodes as ep_lib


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
            runner._select_episodes.cache_clear()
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


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench_episodes",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--split", default="hm3d-like")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    r = bench_episodes(args.episodes, args.split, args.seed)
    print(f"{r['episodes']} {args.split} episodes: generated and cached in {r['generate_s']:.1f} "
          f"s, read back in {r['read_s']:.2f} s; cache {r['cache_bytes'] / 1e6:.1f} MB")
    return r


if __name__ == "__main__":
    main()
