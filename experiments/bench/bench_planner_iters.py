"""The compiled loop's step time against the planner's sweeps per relaxation iteration.

Each setting of ``PlannerConfig.sweeps_per_iter`` gets its own compiled chunk
(``experiments.eval.loop.batched``) over the same B hm3d-like episodes. All are advanced one warm
chunk (which compiles them), then each is timed ``repeats`` times from its warm state, the
settings interleaved so that a machine whose speed drifts affects them alike; the medians and
every repetition are printed (ms per loop step, agent-steps/s).

Usage: ``python -m experiments.bench.bench_planner_iters --batch 32 --sweeps 1,2,4 --repeats 4``.
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.eval import loop
from experiments.bench.bench_loop import _episodes
from experiments.eval.runner import RunConfig
from ofjax.manager import default_params
from sims.world import World


def bench(batch: int, sweeps: list[int], repeats: int, vlm: str = "semantic") -> dict:
    """{sweeps_per_iter: [ms per step of each repetition]} for ``batch`` episodes."""
    run_cfg = RunConfig(episodes=batch, width=160, height=120, vlm=vlm, progress=False)
    truth, start, keys = _episodes(run_cfg)
    base = run_cfg.loop_config(truth.goal_field.shape[-2:])
    model, axes = World.for_houses(truth.house).batched_model(truth.house)
    params = loop.LoopParams(default_params())
    warm = {}
    for k in sweeps:
        lcfg = dataclasses.replace(
            base, planner=dataclasses.replace(base.planner, sweeps_per_iter=k))
        reset_fn, chunk_fn = loop.batched(axes, lcfg)
        s = reset_fn(truth, jnp.asarray(start), jnp.asarray(keys))
        t0 = time.perf_counter()
        s, _ = jax.block_until_ready(chunk_fn(model, truth, s, params))
        print(f"sweeps_per_iter={k}: warm chunk with compile {time.perf_counter() - t0:.1f} s",
              flush=True)
        warm[k] = (chunk_fn, s, lcfg.chunk_steps)
    times = {k: [] for k in sweeps}
    for _ in range(repeats):
        for k, (chunk_fn, s, steps) in warm.items():
            t0 = time.perf_counter()
            jax.block_until_ready(chunk_fn(model, truth, s, params))
            times[k].append(1e3 * (time.perf_counter() - t0) / steps)
    return times


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--sweeps", default="1,2,4", help="sweeps_per_iter values")
    ap.add_argument("--repeats", type=int, default=4)
    args = ap.parse_args(argv)
    times = bench(args.batch, [int(k) for k in args.sweeps.split(",")], args.repeats)
    print(f"device {jax.devices()[0].device_kind}, batch {args.batch}")
    print("| sweeps per iteration | ms / step, each repetition | median ms / step | "
          "agent-steps/s (median) |")
    print("|---|---|---|---|")
    for k, ms in times.items():
        med = float(np.median(ms))
        print(f"| {k} | {' / '.join(f'{m:,.0f}' for m in ms)} | {med:,.0f} | "
              f"{args.batch * 1e3 / med:,.1f} |")
    return times


if __name__ == "__main__":
    main()
