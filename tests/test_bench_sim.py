"""`ofjax bench sim` on a tiny batch: every path timed, memory plan reported, table printed."""
import math

from experiments.bench.bench_sim import MEMORY_BUDGET, PATHS, bench_sim, format_table


def test_bench_sim_rows_and_table():
    rows = bench_sim((2,), width=16, height=12, repeats=1)
    assert [r["path"] for r in rows] == list(PATHS)
    by_path = {r["path"]: r for r in rows}
    for row in rows:
        for key in ("steps_per_s", "rays_per_s"):
            assert math.isfinite(row[key]) and row[key] > 0, (row["path"], key)
        assert row["speedup_steps"] == row["steps_per_s"] / by_path["ref"]["steps_per_s"]
        assert row["bytes_per_env"] > 16 * 12 * 4  # at least its own depth image
        assert row["max_batch"] == int(MEMORY_BUDGET // row["bytes_per_env"])
    assert by_path["ref"]["speedup_rays"] == 1.0
    table = format_table(rows).splitlines()
    assert "max_batch" in table[1] and table[2].split()[:2] == ["2", "cand"]
