"""results.jsonl on disk: rows appended as episodes end, a torn last line cut on resume, and the
finished file put in episode order (or refused when rows are missing or doubled)."""
from __future__ import annotations

import json

import pytest

from experiments.eval import report
def _rows(order):
    return [dict(index=i, episode_id=str(i), spl=0.1 * i) for i in order]


def test_torn_last_line_is_cut_and_whole_lines_kept(tmp_path):
    path = tmp_path / "results.jsonl"
    assert report.cut_torn(str(path)) == []  # killed before any episode ended
    report.append_jsonl(str(path), _rows([3, 0]))
    whole = path.read_bytes()
    with open(path, "ab") as f:
        f.write(b'{"index": 1, "episo')
    lines = report.cut_torn(str(path))
    assert path.read_bytes() == whole
    assert report.row_indices(lines) == [3, 0]
    assert report.cut_torn(str(path)) == lines  # nothing more to cut


def test_rows_in_any_order_are_written_in_episode_order(tmp_path):
    path = tmp_path / "results.jsonl"
    report.append_jsonl(str(path), _rows([2, 0]))
    report.append_jsonl(str(path), _rows([3, 1]))
    report.write_in_order(str(path), path.read_bytes().split(b"\n")[:-1], 4)
    got = [json.loads(line) for line in path.read_text().splitlines()]
    assert got == _rows(range(4))
    assert not (tmp_path / "results.jsonl.tmp").exists()


@pytest.mark.parametrize("order, needle", [([0, 2], "missing [1]"), ([0, 1, 1, 2], "4 rows")])
def test_missing_or_doubled_rows_are_refused(tmp_path, order, needle):
    path = tmp_path / "results.jsonl"
    report.append_jsonl(str(path), _rows(order))
    before = path.read_bytes()
    with pytest.raises(RuntimeError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        report.write_in_order(str(path), before.split(b"\n")[:-1], 3)
    assert path.read_bytes() == before
