"""Code says what it does and why, not its history: no run dates, tracker numbers or session
names in the packages' code, comments, docstrings or file names (history belongs in commit
messages and the benchmark log). A dated run folder under docs/runs may be named as data."""
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("experiments", "ofjax", "sims", "policies", "robot", "sparse_batch", "weightio",
            "scripts", "tests", ".ci")
HISTORY = [
    re.compile(r"\b20\d\d-[01]\d-[0-3]\d\b"),  # a date
    re.compile(r"\b(?:issue|tracker|ticket)\s*#?\d+", re.I),  # a tracker number
    re.compile(r"\b\w+(?:teenth|tieth|first|second|third|fourth|fifth)\s+session\b", re.I),
    re.compile(r"\bsession\s+\d+\b", re.I),
]
# references to other projects' trackers are facts about them, not our history
ALLOWED = re.compile(r"docs/runs/\S*|google-deepmind/\S+ issue \d+|mujoco\S* issue \d+", re.I)


def _history(text: str) -> list[str]:
    text = ALLOWED.sub("", re.sub(r"\s+", " ", text))
    return [m.group(0) for p in HISTORY for m in p.finditer(text)]


def test_the_finder_on_synthetic_text():
    assert _history("measured 2026-12-22 in issue 7, the twentieth session") == [
        "2026-12-22", "issue 7", "twentieth session"]
    assert _history("see docs/runs/2026-12-22-h100/x.jsonl; cf. google-deepmind/mujoco\n"
                    "issue 1473; a 2,000-episode run; session = aiohttp.ClientSession()") == []


def _files():
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*")):
            text_file = path.suffix in (".py", ".sh", ".toml") or path.parent.name == ".ci"
            if path.is_file() and text_file and "__pycache__" not in path.parts \
                    and path != Path(__file__):
                yield path


@pytest.mark.parametrize("pkg", PACKAGES)
def test_no_history_in_code_or_file_names(pkg):
    found = {}
    for path in _files():
        if path.relative_to(REPO).parts[0] != pkg:
            continue
        rel = str(path.relative_to(REPO))
        hits = _history(rel) + _history(path.read_text(errors="replace"))
        if hits:
            found[rel] = hits
    assert not found, f"history in code (put it in the commit message or the log): {found}"
