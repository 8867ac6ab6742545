"""`python -m experiments.bench_frontiers`: frontier detection throughput, geometric vs learned.

For each batch size B: B keyframes rendered at the episodes' start poses (real houses of the
split, ``runner.select_episodes`` as ``ofjax run`` builds them, at the sensor resolution), then
timed as one jitted batched call each:

  geometric   ofjax.frontiers.detect, vmapped over the frames
  network     FrontierNet alone (crop + resize to S x S, the U-Net), at most
              ``--network-frames`` frames at once (``frontiernet.predict_bounded``)
  learned     ofjax.learned_frontiers.detect: the network (so bounded), decoding and
              post-processing

for each ``--encoders`` entry (random weights: the arithmetic does not depend on them, and the
post-processing works on fixed-shape arrays). Each figure is the median of ``--repeats`` timed
calls (``jax.block_until_ready``) after compilation and one warm-up call, as frames/s. Rows
print as they are measured, so a size that runs out of memory keeps the ones before it.

Usage: ``python -m experiments.bench_frontiers --batch-sizes 256,1024 --resolution 160x120``.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from experiments.bench_sim import median_seconds
from experiments.runner import RunConfig, episode_inputs, select_episodes
from ofjax import frontiernet as fnet
from ofjax import frontiers as geo
from ofjax import learned_frontiers
from sims import episodes as ep_lib
from sims.render import Camera, camera_pose, intrinsics, render


def keyframes(batch: int, cam: Camera, seed: int = 0):
    """(rgb (B, H, W, 3) uint8, depth (B, H, W) m, T_wc (B, 4, 4), K (3, 3)) at B start poses."""
    cfg = RunConfig(episodes=batch, seed=seed)
    chunks, rows, _ = select_episodes(cfg, ep_lib.EpisodeConfig())
    truth, start, _ = episode_inputs(chunks, rows)
    frame = jax.jit(jax.vmap(lambda h, p: render(h, p, cam)))(truth.house, jnp.asarray(start))
    T_wc = jax.vmap(lambda p: camera_pose(p, cam))(jnp.asarray(start))
    return frame.rgb, frame.depth, T_wc, jnp.asarray(intrinsics(cam))


def _timed(fn, args, repeats: int) -> tuple[float, float]:
    """(compile + first call s, median s of ``repeats`` later calls) of the jitted ``fn``."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0, median_seconds(fn, args, repeats)


def bench(batch_sizes, cam: Camera, encoders, input_size: int, repeats: int,
          network_frames: int, on_row=None) -> list[dict]:
    """One row per (batch, path): {"batch", "path", "frames_per_s", "ms", "compile_s"};
    ``on_row(row)`` as each is measured (a later size that fails keeps the earlier ones)."""
    rows = []
    post = learned_frontiers.LearnedFrontierConfig(network_frames=network_frames)
    geometric = jax.jit(jax.vmap(lambda r, d, t, k: geo.detect(r, d, t, k),
                                 in_axes=(0, 0, 0, None)))
    nets = {e: fnet.FrontierNetConfig(encoder=e, input_size=input_size) for e in encoders}
    variables = {e: fnet.init_variables(jax.random.key(0), c) for e, c in nets.items()}
    for b in batch_sizes:
        rgb, depth, T_wc, K = keyframes(b, cam)
        paths = [("geometric", geometric, (rgb, depth, T_wc, K))]
        for e, c in nets.items():
            def network(v, r, d, c=c):
                return fnet.predict_bounded(v, fnet.network_input(*fnet.crop_frames(r, d, c)),
                                            c, network_frames)

            def learned(v, r, d, t, k, c=c):
                return learned_frontiers.detect(v, r, d, t, k, c, post)

            paths += [(f"network {e}", jax.jit(network), (variables[e], rgb, depth)),
                      (f"learned {e}", jax.jit(learned), (variables[e], rgb, depth, T_wc, K))]
        for name, fn, args in paths:
            first, s = _timed(fn, args, repeats)
            rows.append({"batch": b, "path": name, "frames_per_s": b / s, "ms": 1e3 * s,
                         "compile_s": first})
            if on_row is not None:
                on_row(rows[-1])
    return rows


HEADER = ("| batch | path | frames/s | ms per batch | compile + first call (s) |\n"
          "|---|---|---|---|---|")


def table_row(r: dict) -> str:
    return (f"| {r['batch']:,} | {r['path']} | {r['frames_per_s']:,.0f} | {r['ms']:.2f} | "
            f"{r['compile_s']:.1f} |")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch-sizes", default="256,1024")
    p.add_argument("--resolution", default="160x120", help="WxH of the sensor")
    p.add_argument("--encoders", default="resnet34,resnet18")
    p.add_argument("--input-size", type=int, default=fnet.FrontierNetConfig().input_size)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--network-frames", type=int,
                   default=learned_frontiers.LearnedFrontierConfig().network_frames,
                   help="most frames through FrontierNet at once (bounds its memory)")
    args = p.parse_args(argv)
    width, height = (int(v) for v in args.resolution.lower().split("x"))
    print(f"device: {jax.devices()[0].device_kind}, {args.resolution}, network input "
          f"{args.input_size}, at most {args.network_frames} frames per network call")
    print(HEADER, flush=True)
    bench([int(b) for b in args.batch_sizes.split(",")], Camera(width=width, height=height),
          args.encoders.split(","), args.input_size, args.repeats, args.network_frames,
          on_row=lambda r: print(table_row(r), flush=True))


if __name__ == "__main__":
    main()
