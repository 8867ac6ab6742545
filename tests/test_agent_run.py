"""``ofjax run --agent MODULE:FACTORY``: a user's own agent (the README's example file) through
the batched env, its rows, summary, tables and --resume; bad agent specs as one-line errors."""
import json
import re
from pathlib import Path

import pytest

from experiments import cli

from experiments.eval import report
REPO = Path(__file__).resolve().parents[1]
EXAMPLE = str(REPO / "examples" / "my_agent.py")
ARGS = ["--episodes", "3", "--max-steps", "40", "--resolution", "32x24", "--no-progress",
        "--batch", "2"]
ERROR_LINE = re.compile(r"^ofjax: error: .+\n$")


def test_the_example_agent_runs_writes_rows_and_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["run", "--agent", f"{EXAMPLE}:make_agent", *ARGS, "--out", str(out)]) in (
        0, None)
    rows = report.read_jsonl(str(out / "results.jsonl"))
    assert [r["index"] for r in rows] == [0, 1, 2]
    assert {r["method"] for r in rows} == {f"agent:{EXAMPLE}:make_agent"}
    assert all(1 <= r["num_steps"] <= 40 and r["failure_mode"] in report.FAILURE_MODES
               for r in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 3 and (out / "metrics.csv").exists()
    assert "agent:" in capsys.readouterr().out
    # the same seed gives the same rows: drop the last and resume
    lines = (out / "results.jsonl").read_text().splitlines(keepends=True)
    (out / "results.jsonl").write_text("".join(lines[:-1]))
    assert cli.main(["run", "--agent", f"{EXAMPLE}:make_agent", *ARGS, "--out", str(out),
                     "--resume"]) in (0, None)
    assert (out / "results.jsonl").read_text().splitlines(keepends=True) == lines
    # a folder holding a run is refused without --resume
    assert cli.main(["run", "--agent", f"{EXAMPLE}:make_agent", *ARGS, "--out", str(out)]) == 2
    assert "already holds a run" in capsys.readouterr().err


@pytest.mark.parametrize("spec, message", [
    ("no_colon", "MODULE:FACTORY"),
    ("no_such_module_anywhere:make", "cannot import"),
    (f"{EXAMPLE}:no_such_factory", "no callable no_such_factory"),
    (f"{EXAMPLE}:State", "no init or act"),
])
def test_a_bad_agent_is_a_one_line_error_and_leaves_no_folder(tmp_path, capsys, spec, message):
    out = tmp_path / "run"
    assert cli.main(["run", "--agent", spec, *ARGS, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert ERROR_LINE.match(err) and message in err, err
    assert not out.exists()


def test_agent_excludes_a_method_and_an_external_vlm(tmp_path, capsys):
    for extra in (["--method", "nearest_frontier"], ["--vlm", "oracle,semantic"]):
        assert cli.main(["run", "--agent", f"{EXAMPLE}:make_agent", *ARGS, *extra,
                         "--out", str(tmp_path / "r")]) == 2
        assert "--agent runs one agent" in capsys.readouterr().err


def test_openfrontier_as_an_agent_on_the_env_gives_the_fused_loops_rows(tmp_path):
    """The method as an agent (``robot.openfrontier``: init / act on the env's observations,
    stepped by ``jit(vmap)`` of env + agent) and ``ofjax run --method openfrontier`` (the same
    functions in one fused program) give the same rows on the same episodes."""
    args = ["--episodes", "3", "--max-steps", "60", "--resolution", "64x48", "--batch", "2",
            "--no-progress", "--plots", "0"]
    assert cli.main(["run", "--agent", "robot.openfrontier:make_agent", *args,
                     "--out", str(tmp_path / "agent")]) in (0, None)
    assert cli.main(["run", *args, "--out", str(tmp_path / "loop")]) in (0, None)
    agent = report.read_jsonl(str(tmp_path / "agent" / "results.jsonl"))
    fused = report.read_jsonl(str(tmp_path / "loop" / "results.jsonl"))
    keys = ("episode_id", "success", "spl", "soft_spl", "num_steps", "path_length",
            "distance_to_goal", "collisions", "paper_success", "failure_mode")
    assert [[r[k] for k in keys] for r in agent] == [[r[k] for k in keys] for r in fused]
    # and those rows are what the loop gave before the env and the step were split out of it
    # (the same run on the tree before: its results.jsonl byte-identical to this one's)
    assert [(r["episode_id"], r["success"], r["num_steps"], r["collisions"], r["failure_mode"],
             round(r["spl"], 4), round(r["path_length"], 3), round(r["distance_to_goal"], 3))
            for r in fused] == BEFORE_THE_SPLIT


BEFORE_THE_SPLIT = [("0", 0, 60, 0, "max_steps", 0.0, 8.25, 14.743),
                    ("1", 1, 32, 0, "success", 0.8816, 2.75, 0.025),
                    ("2", 0, 48, 0, "false_positive", 0.0, 7.0, 0.396)]
