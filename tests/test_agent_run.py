"""``ofjax run --agent MODULE:FACTORY``: a user's own agent (the README's example file) through
the batched env, its rows, summary, tables and --resume; bad agent specs as one-line errors."""
import json
import re
from pathlib import Path

import pytest

from experiments import cli, report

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
