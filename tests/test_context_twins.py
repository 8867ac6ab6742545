"""`ofjax run --goal-context 1 --context-twins`: each goal with a relation also runs told only
its category, scored against the same instances (the paper's "plant" against "plant in the
bathroom"), and the calibration claims read the pairs."""
import json
import re

from experiments import cli
from experiments.eval import report
from experiments.studies import calibration_targets, paper_report

# test_agent_run's fused-loop flags: the same chunk program
ARGS = ["--episodes", "3", "--max-steps", "60", "--resolution", "64x48", "--batch", "2",
        "--no-progress", "--plots", "0"]


def test_twins_run_beside_their_originals_and_the_claim_pairs_them(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["run", *ARGS, "--goal-context", "1", "--context-twins",
                     "--method", "openfrontier,exploration_only", "--out", str(out)]) in (0, None)
    rows = report.read_jsonl(str(out / "results.jsonl"))
    for method in ("openfrontier", "exploration_only"):
        mine = [r for r in rows if r["method"] == method]
        goal = {r["episode_id"]: r for r in mine if r["told"] == "goal"}
        twins = [r for r in mine if r["told"] == "category"]
        assert len(goal) == 3 and twins
        for t in twins:
            g = goal[t["episode_id"]]
            assert g["relation"] == t["relation"] != "none"
            assert t["scene_id"] == g["scene_id"]
            assert t["geodesic_distance"] == g["geodesic_distance"]  # scored on the same field
            assert t["goal_text"] == t["object_category"].replace("_", " ") != g["goal_text"]
    summary = json.loads((out / "summary.json").read_text())
    for rates in summary["context_twins"].values():
        assert rates["goal"]["episodes"] == rates["category"]["episodes"] > 0
    printed = capsys.readouterr().out
    assert "told the goal / only its category" in printed
    # the benchmark's episodes and the twins in tables of their own, never pooled
    parts = summary["per_variant"]
    assert len(parts) == 4
    for method in ("openfrontier", "exploration_only"):
        label = next(k for k in parts if k.split()[0] == method
                     and not k.endswith(report.TOLD_CATEGORY))
        twin_table = parts[label + report.TOLD_CATEGORY]
        assert parts[label]["episodes"] == 3
        assert twin_table["episodes"] == sum(r["method"] == method and r["told"] == "category"
                                        for r in rows)
        assert label + report.TOLD_CATEGORY in printed
    assert summary["episodes"] == 3
    metrics = (out / "metrics.csv").read_text()
    assert sum(f"{report.TOLD_CATEGORY},all," in line for line in metrics.splitlines()) == 2
    variants = {paper_report.normalize_row(r, {}, "run")["variant"] for r in rows}
    assert variants == {"openfrontier", "exploration_only", "openfrontier" + report.TOLD_CATEGORY,
                        "exploration_only" + report.TOLD_CATEGORY}
    table = calibration_targets.claims({}, None, rows)
    figures = [row for row in table.rows if row[0] == "context goals change the route"]
    # each method's gain, and openfrontier's minus exploration_only's
    assert len(figures) == 3 and all(f"n={len(twins)}" in row[2] for row in figures)


def test_twins_need_goals_with_relations(tmp_path, capsys):
    assert cli.main(["run", *ARGS, "--context-twins", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert re.search(r"--context-twins needs goals with relations", err)
    assert not (tmp_path / "x").exists()
