"""Smoke test of experiments/bench/bench_loop.py: rows, table and --json at a tiny size.

The full component set compiles ~14 programs (the loop step and chunk alone take ~25-35 s each
on a 2-core CPU), so this times a cheap subset on freshly reset episodes (warm_chunks=0, no
loop compile) to stay well under a minute.
"""
from __future__ import annotations

import json

import pytest

from experiments.bench import bench_loop
SUBSET = ("render", "presence_seg", "update_map", "relax_sweep")


def test_bench_loop_smoke(tmp_path):
    path = tmp_path / "rows.json"
    rows = bench_loop.main(["--batch", "2", "--width", "32", "--height", "24", "--repeats", "1",
                            "--warm-chunks", "0", "--components", *SUBSET,
                            "--json", str(path)])
    assert [r["component"] for r in rows] == list(SUBSET)
    for r in rows:
        assert r["batch"] == 2 and (r["width"], r["height"]) == (32, 24)
        assert r["ms"] > 0.0 and r["compile_s"] >= 0.0
        assert r["pct"] is None  # no chunk / step row to compare with
    assert rows[-1]["weight"] == 0.0  # a diagnostic, outside the step budget
    assert json.loads(path.read_text()) == rows
    assert "render" in bench_loop.format_table(rows)


def test_unknown_component():
    with pytest.raises(ValueError, match="unknown components"):
        bench_loop.bench_loop((2,), 32, 24, components=("nope",))
