"""`ofjax prompts`: one run per prompt set on the same episodes, intervals, paired differences,
the shared answer cache, and bad input refused in one line."""
import json
import sqlite3

import pytest

from experiments import cli

from experiments.studies import stats
from experiments.bench.chat_server import ChatServer
from experiments.eval.report import read_jsonl
from ofjax.serving.cache import cache_key
from ofjax.serving.query import Query

TINY = ["--set", "run.episodes=3", "--set", "run.max_steps=24", "--set", "run.width=64",
        "--set", "run.height=48", "--set", "run.plots=0", "--no-progress"]
SIM = TINY + ["--set", "run.vlm=oracle", "--set", "run.vlm_service=true"]
# SIM through the flags `prompts` shares with `run`
SIM_FLAGS = ["--episodes", "3", "--max-steps", "24", "--resolution", "64x48", "--set",
             "run.plots=0", "--no-progress", "--set", "run.vlm=oracle", "--set",
             "run.vlm_service=true"]


def _rows(path):
    return read_jsonl(path / "results.jsonl")


def _study(path):
    with open(path / "prompts.json") as f:
        return json.load(f)


def _key(r):
    return r["episode_id"], r["scene_id"], r["vlm"], r["method"]


def test_two_sets_same_episodes_intervals_and_paired_differences(tmp_path, capsys):
    out = tmp_path / "study"
    assert cli.main(["prompts", "hm3d-like", "--prompt-sets", "paper,no_reasons", "--out",
                  str(out)] + SIM_FLAGS) == 0
    printed = capsys.readouterr().out
    assert f"prompt study: {out}" in printed and "dSR vs paper" in printed
    paper, other = _rows(out / "paper"), _rows(out / "no_reasons")
    assert [_key(r) for r in paper] == [_key(r) for r in other] and len(paper) == 3
    assert {r["prompt_set"] for r in paper} == {"paper@v1"}
    assert {r["prompt_set"] for r in other} == {"no_reasons@v1"}
    study = _study(out)
    assert study["prompt_sets"] == ["paper", "no_reasons"]
    assert study["config"]["prompt_set"] == "paper" and study["config"]["vlm_service"]
    assert [study["config"][k] for k in ("episodes", "max_steps", "width", "height")] == [
        3, 24, 64, 48]
    for name, rows in (("paper", paper), ("no_reasons", other)):
        s = study["per_set"][name]
        assert s["episodes"] == 3
        assert s["success_rate"] == pytest.approx(
            list(stats.proportion_ci([r["success"] for r in rows])), nan_ok=True)
        assert s["spl"] == pytest.approx(list(stats.mean_ci([r["spl"] for r in rows])))
        # the simulated service keeps no answer cache: every query reaches the backend
        assert s["queries"] > 0 and s["cache_hits"] == 0 and s["calls"] > 0
    assert set(study["paired_differences"]) == {"no_reasons"}
    by_key = {_key(r): r for r in other}
    for m in ("success", "spl"):
        want = stats.paired_difference([r[m] for r in paper], [by_key[_key(r)][m] for r in paper])
        assert study["paired_differences"]["no_reasons"][m] == pytest.approx(want)
    # the simulated VLM answers from ground truth whatever the prompt: the same episodes
    drop = lambda rows: [{k: v for k, v in r.items() if k != "prompt_set"}  # noqa: E731
                         for r in rows]
    assert drop(paper) == drop(other)
    assert study["paired_differences"]["no_reasons"]["spl"]["mean"] == 0.0
    # an OUT that holds a study is refused before any run
    assert cli.main(["prompts", "hm3d-like", "--prompt-sets", "paper,no_reasons", "--out",
                  str(out)] + SIM) == 2
    assert "already holds a prompt study" in capsys.readouterr().err


def test_cache_key_is_the_request():
    """The key is the request alone: the same prompt and image under two sets is one query."""
    q = Query("same prompt", (b"same image",))
    assert cache_key("openai", "m", {}, q) == cache_key("openai", "m", {}, q)
    assert cache_key("openai", "m", {}, q) != cache_key("openai", "m", {},
                                                        Query("other prompt", q.images))


def test_shared_queries_are_asked_once(tmp_path, capsys):
    """paper and paper_history (no history images) send identical requests: the second set is
    answered from the cache. A rerun of the study against the first study's cache asks the
    server nothing but the check before each run."""
    with ChatServer() as server:
        real = TINY + ["--set", "run.vlm=openai", "--set", f"run.vlm_url={server.url}",
                       "--set", "run.vlm_model=sim-vlm"]
        sets = ["--prompt-sets", "paper,paper_history"]
        assert cli.main(["prompts", "hm3d-like", *sets, "--out", str(tmp_path / "a")] + real) == 0
        calls = len(server.log)
        cache = tmp_path / "a" / "vlm_cache"
        assert cli.main(["prompts", "hm3d-like", *sets, "--out", str(tmp_path / "b"),
                      "--set", f"run.vlm_cache={cache}"] + real) == 0
        # the rerun asked the server nothing but each run's server check (its first request)
        check = server.log[0][1]
        assert [digest for _, digest, _ in server.log[calls:]] == [check, check]
    capsys.readouterr()
    a, b = _study(tmp_path / "a"), _study(tmp_path / "b")
    assert a["vlm_cache"] == b["vlm_cache"] == str(cache)
    first, second = a["per_set"]["paper"], a["per_set"]["paper_history"]
    assert first["queries"] == second["queries"] > 0
    assert first["cache_hits"] == 0 and first["calls"] > 0
    assert second["cache_hits"] == second["queries"] and second["calls"] == 0
    for s in b["per_set"].values():
        assert s["cache_hits"] == s["queries"] > 0 and s["calls"] == 0
    assert _rows(tmp_path / "a" / "paper") == _rows(tmp_path / "b" / "paper")
    with sqlite3.connect(cache / "answers.sqlite3") as db:  # one store, an answer per request
        stored = db.execute("SELECT COUNT(*) FROM answers").fetchone()[0]
    assert 0 < stored <= first["queries"] and not list(cache.rglob("*.json"))
    assert a["per_set"]["paper_history"]["spl"] == a["per_set"]["paper"]["spl"]


@pytest.mark.parametrize("extra, message", [
    (["--prompt-sets", "paper"] + SIM, "at least two"),
    (["--prompt-sets", "paper,nope"] + SIM, "available: no_reasons, numeric_only, paper"),
    (["--prompt-sets", "paper,paper"] + SIM, "listed twice"),
    (["--prompt-sets", "paper,no_reasons"] + TINY, "--set run.vlm_service=true"),
    (["--prompt-sets", "paper,no_reasons", "--set", "run.bogus=1"], "unknown field"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, extra, message):
    assert cli.main(["prompts", "hm3d-like", "--out", str(tmp_path / "s")] + extra) == 2
    err = capsys.readouterr().err
    assert err.startswith("ofjax: error: ") and err.count("\n") == 1 and message in err
    assert not (tmp_path / "s").exists()
