"""experiments.bench.bench_sparse_while on a tiny batch: every way's fields equal the dense loop's (the
script raises otherwise), a baseline tree's package loads beside this one, and the trip counts
follow the shares asked for."""
from pathlib import Path

import numpy as np

from experiments.bench import bench_sparse_while
REPO = Path(__file__).resolve().parents[1]


def test_tiny_run_with_this_tree_as_baseline(capsys):
    out = bench_sparse_while.main(["--batch", "40", "--size", "12", "--zero", "0.5,1.0",
                                   "--repeats", "1", "--baseline", str(REPO)])
    assert set(out) == {0.5, 1.0}
    assert all(set(r) == {"sparse", "dense", "baseline sparse"} and min(r.values()) > 0
               for r in out.values())
    assert "baseline sparse" in capsys.readouterr().out


def test_trip_counts():
    t = bench_sparse_while.trips(10_000, 0.9)
    assert t.dtype == np.int32 and t.min() == 0 and t.max() <= 48
    assert abs(np.mean(t == 0) - 0.9) < 0.02
    assert not bench_sparse_while.trips(100, 1.0).any()
