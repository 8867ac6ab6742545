"""`ofjax bench sim` on a tiny batch: both paths timed, memory plan reported, table printed."""
import math

from experiments.bench_sim import MEMORY_BUDGET, bench_sim, format_table


def test_bench_sim_rows_and_table():
    rows = bench_sim((2,), width=16, height=12, repeats=1)
    (row,) = rows
    for key in ("fast_steps_per_s", "fast_rays_per_s", "ref_steps_per_s", "ref_rays_per_s"):
        assert math.isfinite(row[key]) and row[key] > 0, key
    assert row["speedup_steps"] == row["fast_steps_per_s"] / row["ref_steps_per_s"]
    assert row["fast_bytes_per_env"] > 16 * 12 * 4  # at least its own depth image
    assert row["fast_max_batch"] == int(MEMORY_BUDGET // row["fast_bytes_per_env"])
    table = format_table(rows)
    assert "fast_max_batch" in table and table.splitlines()[2].split()[0] == "2"
