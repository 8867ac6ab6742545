"""`python -m experiments.bench.bench_sparse_while`: ``sparse_batch.while_loop`` on a planner-like loop.

B examples each relax an (N, N) float32 field for their own number of iterations: ``--zero``
of them none (a field already proven), most of the rest 1-2 and a fifth of the rest 3-48 (a
new goal), as the planner's relaxation loops see them. Each iteration is one 4-neighbour
Jacobi sweep (``mapping_planner.relax``'s shape of work). Timed per way, the ways
interleaved, median of ``--repeats`` after a warm-up: the sparse loop (levels 6, ratio 2, the
planner's), the dense one (``lax.while_loop`` under vmap: every example until the slowest
stops), and with ``--baseline DIR`` the sparse loop of the ``sparse_batch`` package in DIR (an
export of another commit), side by side. Every way's fields must equal the dense loop's.

Usage: ``python -m experiments.bench.bench_sparse_while --batch 256 --size 368 --zero 0.9``.
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import sparse_batch


def trips(batch: int, zero: float, seed: int = 0) -> np.ndarray:
    """(batch,) int32 iterations per example (see the module docstring)."""
    rng = np.random.default_rng(seed)
    busy = np.where(rng.random(batch) < 0.8, rng.integers(1, 3, batch),
                    rng.integers(3, 49, batch))
    return np.where(rng.random(batch) < zero, 0, busy).astype(np.int32)


def program(module, min_batch: int = 32):
    """jit(vmap) of one example's loop with ``module.while_loop``: (field, free, trips) ->
    field."""
    def one(d, free, n):
        def body(c, v):
            p = jnp.pad(v[0], 1, constant_values=jnp.inf)
            m = jnp.minimum(jnp.minimum(p[:-2, 1:-1], p[2:, 1:-1]),
                            jnp.minimum(p[1:-1, :-2], p[1:-1, 2:]))
            return jnp.where(c[0], jnp.minimum(v[0], m + 0.1), jnp.inf), v[1] + 1
        return module.while_loop(lambda c, v: v[1] < c[1], body, (d, jnp.int32(0)), (free, n),
                                 min_batch=min_batch, levels=6, ratio=2)[0]
    return jax.jit(jax.vmap(one))


def load_package(directory: str):
    """The ``sparse_batch`` package of another tree, under another module name."""
    path = os.path.join(directory, "sparse_batch", "__init__.py")
    spec = importlib.util.spec_from_file_location("sparse_batch_baseline", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def bench(batch: int, size: int, zero: float, repeats: int, baseline: str = "") -> dict:
    """{way: median seconds}; raises if a way's fields differ from the dense loop's."""
    rng = np.random.default_rng(1)
    args = (jnp.asarray(rng.random((batch, size, size), np.float32)),
            jnp.asarray(rng.random((batch, size, size)) > 0.2), jnp.asarray(trips(batch, zero)))
    ways = {"sparse": program(sparse_batch), "dense": program(sparse_batch, 1 << 30)}
    if baseline:
        ways["baseline sparse"] = program(load_package(baseline))
    ref = jax.block_until_ready(ways["dense"](*args))
    for name, f in ways.items():
        if not bool(jnp.array_equal(jax.block_until_ready(f(*args)), ref)):
            raise AssertionError(f"{name}: fields differ from the dense loop's")
    times = {name: [] for name in ways}
    for _ in range(repeats):
        for name, f in ways.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(t) for name, t in times.items()}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--size", type=int, default=368, help="N: cells per side")
    p.add_argument("--zero", default="0.9,0.5", help="shares of examples with no iteration")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--baseline", default="", help="a tree whose sparse_batch to time beside")
    a = p.parse_args(argv)
    print(f"{jax.devices()[0].device_kind}, B={a.batch}, N={a.size}, median of {a.repeats}")
    out = {}
    for zero in (float(z) for z in a.zero.split(",")):
        out[zero] = r = bench(a.batch, a.size, zero, a.repeats, a.baseline)
        cells = "  ".join(f"{k} {1e3 * v:.1f} ms ({r['dense'] / v:.2f}x dense)"
                          for k, v in r.items())
        print(f"zero {zero:.2f}, mean trips {trips(a.batch, zero).mean():.1f}: {cells}",
              flush=True)
    return out


if __name__ == "__main__":
    main()
