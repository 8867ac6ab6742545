"""Where an env-step's time goes: physics, candidate lists, the cast, shading.

Columns: phys_mjx (``step_pose`` with MJX collisions, the reference), physics (``step_pose``
with the closed-form check used below), then programs ending after the sector lists, the cast,
the whole render and physics + render (step).

``python -m experiments.bench.bench_stages --batch-sizes 1024,4096 --blocks 8,16 --sectors 1,8``: for
each batch of distinct houses of a split, the median time of jitted vmapped programs that each
stop after one stage of ``sims.world.step_pose`` + ``sims.render.render``, so the differences
between rows are the stages' costs (XLA fuses differently when a program ends early, so they
are estimates).
"""
from __future__ import annotations

import argparse
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.bench_sim import median_seconds, _start_poses
from sims import render as R
from sims.generator import generate_houses
from sims.house import stack_houses
from sims.splits import load_split
from sims.world import World, collides_mjx, step_pose


def _stage_fns(cam: R.Camera, block: int, sector: int):
    """name -> f(model, house, pose, action) for programs that end after successive stages."""
    def lists(model, house, pose, action):
        return R._sector_lists(house, pose, cam, sector)

    def cast(model, house, pose, action):
        t, box, _, _ = R._cast(house, pose, cam, R.DEFAULT_CHUNK, block, sector)
        return t, box

    def frame(model, house, pose, action):
        return R.render(house, pose, cam, block=block, sector=sector)

    def phys_mjx(model, house, pose, action):
        return step_pose(model, pose, action, collides_mjx)[0]

    def physics(model, house, pose, action):
        return step_pose(model, pose, action)[0]

    def step(model, house, pose, action):
        new = step_pose(model, pose, action)[0]
        return new, R.render(house, new, cam, block=block, sector=sector)

    return dict(phys_mjx=phys_mjx, physics=physics, lists=lists, cast=cast, render=frame, step=step)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch-sizes", default="64")
    p.add_argument("--blocks", default="16")
    p.add_argument("--sectors", default="8")
    p.add_argument("--resolution", default="160x120")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--split", default="hm3d-like")
    args = p.parse_args(argv)
    sizes = [int(s) for s in args.batch_sizes.split(",")]
    blocks = [int(s) for s in args.blocks.split(",")]
    sectors = [int(s) for s in args.sectors.split(",")]
    width, height = (int(v) for v in args.resolution.split("x"))
    cam = R.Camera(width=width, height=height)
    spec = load_split(args.split).layout.spec
    world = World(spec)
    pool = generate_houses(range(max(sizes)), spec, args.split)
    print(f"device {jax.devices()[0].device_kind}  {width}x{height}  {spec.max_boxes} box slots")
    print(f"{'batch':>6} {'block':>5} {'sector':>6} "
          + " ".join(f"{k:>9}" for k in _stage_fns(cam, 1, 1))
          + "   (ms per batch)")
    for b in sizes:
        houses = stack_houses(pool[:b])
        model, in_axes = world.batched_model(houses)
        house = jax.tree_util.tree_map(jnp.asarray, houses)
        pose = jnp.asarray(_start_poses(houses, seed=b))
        action = jnp.asarray(np.random.default_rng(b).integers(1, 4, b), jnp.int32)
        args_ = (model, house, pose, action)
        for blk, sec in itertools.product(blocks, sectors):
            times = {}
            for name, fn in _stage_fns(cam, blk, sec).items():
                f = jax.jit(jax.vmap(fn, in_axes=(in_axes, 0, 0, 0)))
                times[name] = 1e3 * median_seconds(f, args_, args.repeats)
            print(f"{b:>6} {blk:>5} {sec:>6} " + " ".join(f"{v:>9.3f}" for v in times.values()),
                  flush=True)


if __name__ == "__main__":
    main()
