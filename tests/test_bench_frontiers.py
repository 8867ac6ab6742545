"""experiments.bench_frontiers on a tiny batch: every path runs on rendered keyframes."""
from experiments import bench_frontiers
from sims.render import Camera


def test_rows_and_table(capsys):
    rows = bench_frontiers.bench([2], Camera(width=48, height=36), ["resnet18"], 64, repeats=1)
    assert [r["path"] for r in rows] == ["geometric", "network resnet18", "learned resnet18"]
    assert all(r["batch"] == 2 and r["frames_per_s"] > 0 and r["ms"] > 0 for r in rows)
    text = bench_frontiers.table(rows)
    assert text.count("\n") == 4 and "learned resnet18" in text
