"""A step-cost model of the episode loop: what a run's time would be for given episode lengths.

A step of the compiled loop costs a fixed part plus a part per row of the block that holds its
running episodes (the sparse steps' blocks: the batch, 1/2, 1/4, ...; ``sparse_batch.tiers``
with ratio 2). Fitted to the tail profile of 4,096 H100 episodes (geometric
detector, map controller): 10 ms + 12.3 us per row. Driven by episode lengths (a results.jsonl's
``num_steps``, resampled), it predicts whole batches and streamed runs (``batches.sim_stream``:
a slot whose episode ended takes the next one at the end of its chunk), and what changes to the
chunk length, the block sizes or the admission order would do. A prediction, not a timing.

Usage: ``python -m experiments.bench.step_model RESULTS.jsonl --chunks 50,10 --levels 3,4`` (for
example ``docs/runs/2026-12-22-h100/objnav_geometric/results.jsonl``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np


@dataclasses.dataclass(frozen=True)
class StepCost:
    """fixed_ms + row_us * (rows of the smallest of ``levels`` halving blocks holding the running
    episodes) / 1000, per step with any episode running."""

    fixed_ms: float = 10.0
    row_us: float = 12.3
    levels: int = 3

    def __call__(self, running: int, slots: int) -> float:
        if running == 0:
            return 0.0
        block = slots
        for k in range(1, self.levels):
            if running <= -(-slots // 2 ** k):
                block = -(-slots // 2 ** k)
        return self.fixed_ms + self.row_us * block / 1000


def streamed(lengths, slots: int, chunk: int, cost: StepCost) -> tuple[int, float]:
    """(sequential steps, seconds) of episodes of ``lengths`` (run order) through ``slots``
    slots, refilled at chunk ends; ``slots`` >= len(lengths) is one whole batch."""
    queue = list(np.asarray(lengths, int))
    left = np.zeros(slots, int)
    held = np.zeros(slots, bool)
    steps, ms = 0, 0.0
    while True:
        free = np.flatnonzero(~held)[: len(queue)]
        left[free] = queue[: free.size]
        held[free] = True
        del queue[: free.size]
        if not held.any():
            return steps, ms / 1000
        for _ in range(chunk):
            running = held & (left > 0)
            if not running.any():
                break
            ms += cost(int(running.sum()), slots)
            steps += 1
            left[running] -= 1
        held &= left > 0


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", help="a results.jsonl whose num_steps give the lengths")
    p.add_argument("--runs", default="16384/4096,8192/4096,4096/4096",
                   help="episodes/slots pairs")
    p.add_argument("--chunks", default="50,10")
    p.add_argument("--levels", default="3,4")
    p.add_argument("--orders", default="run",
                   help="admission orders: run (as drawn), geodesic (longest geodesic distance "
                        "first), length (longest episode first: an oracle)")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    rows = [json.loads(line) for line in open(a.results)]
    pool = np.array([r["num_steps"] for r in rows])
    geodesic = np.array([r["geodesic_distance"] for r in rows])
    rng = np.random.default_rng(a.seed)
    out = []
    print("episodes  slots  chunk  levels     order  sequential steps  predicted s  "
          "agent-steps/s")
    for run in a.runs.split(","):
        n, slots = (int(v) for v in run.split("/"))
        drawn = rng.integers(0, pool.size, n)
        keys = {"run": np.arange(n), "geodesic": -geodesic[drawn], "length": -pool[drawn]}
        for order in a.orders.split(","):
            lengths = pool[drawn][np.argsort(keys[order], kind="stable")]
            for chunk in (int(c) for c in a.chunks.split(",")):
                for levels in (int(v) for v in a.levels.split(",")):
                    steps, sec = streamed(lengths, slots, chunk, StepCost(levels=levels))
                    out.append(dict(episodes=n, slots=slots, chunk=chunk, levels=levels,
                                    order=order, steps=steps, seconds=sec,
                                    rate=lengths.sum() / sec))
                    print(f"{n:8d} {slots:6d} {chunk:6d} {levels:7d} {order:>9s} {steps:17d} "
                          f"{sec:12.1f} {lengths.sum() / sec:14,.0f}")
    return out


if __name__ == "__main__":
    main()
