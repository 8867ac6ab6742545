"""experiments.bench.bench_run on a tiny batch: a whole-method row per (setup, batch), agent-steps
counted from the episodes' own steps, the streamed-vs-batch-by-batch row, and the setup names
checked."""
import pytest

from experiments.bench import bench_run
def test_one_tiny_row(capsys):
    rows = bench_run.main(["--batch-sizes", "2", "--setups", "geometric+map", "--max-steps",
                           "6", "--repeats", "1", "--resolution", "48x36"])
    assert [(r["setup"], r["batch"], r["resolution"]) for r in rows] == [
        ("geometric+map", 2, "48x36")]
    r = rows[0]
    assert 0 < r["agent_steps"] <= 2 * 6 and r["agent_steps_per_s"] > 0
    assert r["steps_per_episode"] == r["agent_steps"] / 2
    assert bench_run.format_row(r) in capsys.readouterr().out


def test_streamed_vs_batch_by_batch_row(capsys):
    rows = bench_run.main(["--batch-sizes", "2", "--setups", "geometric+map", "--max-steps",
                           "6", "--repeats", "1", "--resolution", "48x36",
                           "--stream-episodes", "5"])
    (r,) = rows
    assert (r["batch"], r["episodes"]) == (2, 5)
    # both ways took the same agent-steps (bench_stream raises otherwise)
    assert 0 < r["agent_steps"] <= 5 * 6 and r["steps_per_episode"] == r["agent_steps"] / 5
    assert r["speedup"] == r["batches_seconds"] / r["seconds"] > 0
    assert "batch by batch" in bench_run.format_row(r)
    # 2 slots, 5 episodes: the drain starts at the first chunk end whose freed slots outnumber
    # the episodes left, after some steps and before the run ends
    assert 0 < r["full_agent_steps"] < r["agent_steps"]
    assert 0 < r["full_seconds"] < r["seconds"]
    assert r["full_agent_steps_per_s"] == pytest.approx(r["full_agent_steps"] / r["full_seconds"])
    assert r["chunks"] >= 3 and 0 < r["host_s"] < r["seconds"]
    assert r["admit_rows"] == 1 and r["admit_s"] > 0  # a block is a quarter of the 2 slots
    assert bench_run.format_row(r) in capsys.readouterr().out
    # the streamed way alone, in 4-step chunks: the same episodes take the same steps
    (one,) = bench_run.main(["--batch-sizes", "2", "--setups", "geometric+map", "--max-steps",
                             "6", "--repeats", "1", "--resolution", "48x36",
                             "--stream-episodes", "5", "--streamed-only", "--chunk-steps", "4"])
    assert one["agent_steps"] == r["agent_steps"] and one["chunk_steps"] == 4
    assert "batches_seconds" not in one and len(one["times"]) == 1
    assert "4-step chunks" in bench_run.format_row(one)


def test_unknown_setup_is_refused():
    with pytest.raises(SystemExit):
        bench_run.main(["--setups", "learned+map"])
    assert {s for s in bench_run.SETUPS if bench_run._learned(s)} == {
        "learned+pointnav", "learned-bf16+pointnav"}
