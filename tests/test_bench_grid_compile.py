"""experiments/bench/bench_grid_compile: each of episode generation's programs compiles, runs and
gives the numbers the table prints."""
from experiments.bench import bench_grid_compile


def test_every_program_is_timed(capsys):
    rows = bench_grid_compile.main(["--houses", "1", "--repeats", "1"])
    assert [r["program"] for r in rows] == ["navigable", "visibility",
                                           "grids (navigable + view points)", "geodesic fields"]
    assert all(r["compile_s"] > 0 and r["run_s"] > 0 for r in rows)
    out = capsys.readouterr().out
    assert "1 houses a call" in out and out.count("\n| ") == len(rows) + 1
