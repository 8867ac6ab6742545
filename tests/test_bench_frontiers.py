"""experiments.bench.bench_frontiers on a tiny batch: every path runs on rendered keyframes, the
network in groups (3 frames, at most 2 at once) in bfloat16, and each row prints as it is
measured."""
from experiments.bench import bench_frontiers
def test_rows_print_as_measured(capsys):
    bench_frontiers.main(["--batch-sizes", "3", "--resolution", "48x36", "--encoders",
                          "resnet18", "--input-size", "64", "--repeats", "1",
                          "--network-frames", "2", "--dtypes", "bfloat16"])
    lines = capsys.readouterr().out.splitlines()
    assert "at most 2 frames per network call" in lines[0]
    assert lines[1:3] == bench_frontiers.HEADER.splitlines()
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in lines[3:]]
    assert [r[1] for r in rows] == ["geometric", "network resnet18 bfloat16",
                                 "learned resnet18 bfloat16"]
    assert all(r[0] == "3" and float(r[2].replace(",", "")) > 0 and float(r[3]) > 0
               and float(r[5].replace(",", "")) > 0 for r in rows)
