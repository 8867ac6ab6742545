"""experiments.bench.step_model: the streamed schedule's steps against a hand count, and the CLI."""
import json

from experiments.bench import step_model as sm
def test_streamed_steps_and_cost_by_hand():
    flat = sm.StepCost(fixed_ms=1.0, row_us=0.0)
    # one batch: as long as its longest episode
    assert sm.streamed([3, 5, 2], 4, 50, flat) == (5, 0.005)
    # two slots, 2-step chunks: [4, 1] start; the 1 ends in chunk 1, its slot waits, takes the 3
    # at step 2 (steps 3-5), the 4 ends at step 4: 5 sequential steps
    assert sm.streamed([4, 1, 3], 2, 2, flat)[0] == 5
    # with 1-step chunks the 3 starts at step 1 and ends with the 4
    assert sm.streamed([4, 1, 3], 2, 1, flat)[0] == 4
    # blocks: 1 of 8 running sits in the 2-row block (levels 3: 8, 4, 2)
    rows = sm.StepCost(fixed_ms=0.0, row_us=1000.0, levels=3)
    assert rows(1, 8) == 2.0 and rows(5, 8) == 8.0 and rows(0, 8) == 0.0


def test_cli_rows(tmp_path, capsys):
    f = tmp_path / "results.jsonl"
    f.write_text("".join(json.dumps(dict(num_steps=s, geodesic_distance=g)) + "\n"
                         for s, g in [(10, 1.0), (40, 5.0), (500, 3.0), (25, 2.0)]))
    rows = sm.main([str(f), "--runs", "64/16", "--chunks", "10", "--levels", "3",
                    "--orders", "run,length"])
    assert [r["order"] for r in rows] == ["run", "length"]
    # longest first never drains later than the run order
    assert rows[1]["steps"] <= rows[0]["steps"] and all(r["rate"] > 0 for r in rows)
    assert "length" in capsys.readouterr().out
