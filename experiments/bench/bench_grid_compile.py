"""`python -m experiments.bench.bench_grid_compile`: what episode generation's device programs cost
to compile and to run.

A cold ``ofjax run`` makes its episodes while the episode loop's chunk program compiles beside
them; the grids program (``sims.episodes._house_grids``: the navigable grid and the view points
of a batch of houses) compiled for 15-28 s on GPUs whose whole chunk program took 22-37 s
(BENCHMARKS.md's log). This compiles each part of it on ``--houses`` houses of a split, alone and
in one process, and prints the XLA compile time and the median of ``--repeats`` runs after a
warm-up, so a change to a part can be judged by its own numbers (the navigable test, the
view-point visibility, the whole grids program, the geodesic-field program on the episodes'
goal view points).

Usage: ``python -m experiments.bench.bench_grid_compile --houses 64 --split hm3d-like``.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from experiments.bench.bench_sim import median_seconds
from sims import episodes as ep_lib
from sims import navgrid
from sims.generator import generate_houses
from sims.house import stack_houses


def _time(fn, args, repeats: int) -> dict:
    """{"compile_s", "run_s"}: ``fn`` jitted, lowered and compiled once, then run."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    return {"compile_s": compile_s, "run_s": median_seconds(compiled, args, repeats)}


def bench(houses: int, split: str = "hm3d-like", seed: int = 0, repeats: int = 3) -> list[dict]:
    """One row per program: {"program", "compile_s", "run_s"} on ``houses`` houses."""
    cfg = ep_lib.EpisodeConfig().for_split(split)
    batch = stack_houses(generate_houses(
        [ep_lib.house_seed(split, seed, k) for k in range(houses)], cfg.house, split))
    batch = jax.tree.map(jnp.asarray, batch)
    nav_cfg = cfg.nav
    nav, vp = ep_lib._house_grids(batch, nav_cfg)  # the fields' inputs, as episodes get them
    sources = jnp.any(vp, axis=1)  # every object's view points: one field per house
    res = nav_cfg.resolution
    programs = [
        ("navigable", jax.vmap(lambda h: navgrid.navigable(h, nav_cfg)), (batch,)),
        ("visibility", jax.vmap(lambda h, n: navgrid.visibility(h, n, nav_cfg)), (batch, nav)),
        ("grids (navigable + view points)", lambda h: ep_lib._house_grids(h, nav_cfg), (batch,)),
        ("geodesic fields", lambda n, s: ep_lib._geodesic_fields(n, s, res), (nav, sources)),
    ]
    return [{"program": name, **_time(fn, args, repeats)} for name, fn, args in programs]


def format_table(rows: list[dict], houses: int) -> str:
    lines = [f"{jax.devices()[0].device_kind}, {houses} houses a call",
             "| program | XLA compile s | run s (median) |", "|---|---|---|"]
    lines += [f"| {r['program']} | {r['compile_s']:.2f} | {r['run_s']:.3f} |" for r in rows]
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--houses", type=int, default=64)
    p.add_argument("--split", default="hm3d-like")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    rows = bench(args.houses, args.split, args.seed, args.repeats)
    print(format_table(rows, args.houses))
    return rows


if __name__ == "__main__":
    main()
