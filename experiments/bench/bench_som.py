"""`python -m experiments.bench.bench_som`: set-of-marks drawing and JPEG encoding throughput (host CPU).

For each resolution: B synthetic keyframes (smooth random colour fields, so JPEG sizes are
realistic), K frontier slots per frame (about 70% valid, centres uniform in the image) and, for
the "regions" rows, a region image per frame (a disc of random radius around each valid centre;
where discs overlap the later slot wins). Timed: ``draw_marks_batch`` on the whole batch
(marked images/s) and the same followed by ``encode_jpeg`` of every image (JPEG-encoded
images/s); each figure is the median of --repeats runs after one warm-up run. Single Python
thread; OpenCV may use its own threads inside a call.
"""
from __future__ import annotations

import argparse
import os
import re
import time

import cv2
import numpy as np

from ofjax.som import draw_marks_batch, encode_jpeg


def synthetic_batch(batch: int, width: int, height: int, slots: int, seed: int):
    """(rgb (B, H, W, 3) uint8, pix (B, K, 2) float32, valid (B, K) bool, regions (B, H, W)
    int32 slot ids, -1 elsewhere)."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (batch, max(2, height // 16), max(2, width // 16), 3),
                          dtype=np.uint8)
    rgb = np.stack([cv2.resize(c, (width, height), interpolation=cv2.INTER_CUBIC)
                    for c in coarse])
    pix = rng.uniform(0, [width, height], (batch, slots, 2)).astype(np.float32)
    valid = rng.random((batch, slots)) < 0.7
    radius = rng.uniform(0.05, 0.15, (batch, slots)) * min(width, height)
    regions = np.full((batch, height, width), -1, np.int32)
    for b, k in zip(*np.nonzero(valid)):
        centre = (int(pix[b, k, 0]), int(pix[b, k, 1]))
        cv2.circle(regions[b], centre, int(radius[b, k]), int(k), thickness=-1)
    return rgb, pix, valid, regions


def _median_rate(fn, count: int, repeats: int) -> float:
    """Median items/s of ``fn()`` (which handles ``count`` items) after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return count / float(np.median(times))


def bench_som(resolutions, batch: int, slots: int, repeats: int, quality: int,
              seed: int) -> list[dict]:
    """One row per (resolution, with/without regions): marked/s and JPEG-encoded images/s."""
    rows = []
    for width, height in resolutions:
        rgb, pix, valid, regions = synthetic_batch(batch, width, height, slots, seed)
        for reg in (None, regions):
            def marked():
                return draw_marks_batch(rgb, pix, valid, reg)[0]

            def encoded():
                return [encode_jpeg(image, quality) for image in marked()]

            rows.append({"resolution": f"{width}x{height}", "regions": reg is not None,
                         "batch": batch, "marked_per_s": _median_rate(marked, batch, repeats),
                         "jpeg_per_s": _median_rate(encoded, batch, repeats),
                         "jpeg_kib": np.mean([len(j) for j in encoded()]) / 1024})
    return rows


def format_table(rows) -> str:
    out = [f"set-of-marks throughput on {os.cpu_count()} CPU cores "
           f"(OpenCV threads: {cv2.getNumThreads()})",
           f"{'resolution':<12}{'regions':<9}{'batch':>6}{'marked/s':>11}{'+jpeg/s':>10}"
           f"{'KiB/jpeg':>10}"]
    for r in rows:
        out.append(f"{r['resolution']:<12}{'yes' if r['regions'] else 'no':<9}{r['batch']:>6}"
                   f"{r['marked_per_s']:>11.0f}{r['jpeg_per_s']:>10.0f}{r['jpeg_kib']:>10.1f}")
    return "\n".join(out)


def _resolution(text: str) -> tuple[int, int]:
    """(W, H) from "WxH"; kept local so a CPU benchmark does not import the simulator."""
    m = re.fullmatch(r"(\d+)x(\d+)", text.strip().lower())
    if not m or min(int(m.group(1)), int(m.group(2))) < 16:
        raise argparse.ArgumentTypeError(f"bad resolution {text!r}: expected WxH, each >= 16")
    return int(m.group(1)), int(m.group(2))


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(prog="python -m experiments.bench.bench_som",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--resolution", type=_resolution, nargs="+",
                        default=[(160, 120), (640, 480)], help="WxH, one or more")
    parser.add_argument("--slots", type=int, default=11, help="frontier slots K per frame")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--quality", type=int, default=90, help="JPEG quality")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rows = bench_som(args.resolution, args.batch, args.slots, args.repeats, args.quality,
                     args.seed)
    print(format_table(rows))
    return rows


if __name__ == "__main__":
    main()
