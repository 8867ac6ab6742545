"""`ofjax run` with a real VLM backend: the loopback chat server, the cache, both modes, hf."""
import json

import pytest

from experiments import cli
from experiments.bench.chat_server import ChatServer, closed_port_url

RUN = ["run", "--episodes", "3", "--max-steps", "24", "--plots", "0", "--no-progress",
       "--resolution", "64x48"]
TIMING = {"loop_seconds", "compile_seconds"}


def _rows(out):
    with open(out / "results.jsonl") as f:
        return [json.loads(line) for line in f]


def _summary(out):
    with open(out / "summary.json") as f:
        return json.load(f)


def test_lockstep_runs_agree_and_replay_from_the_cache(tmp_path, capsys):
    faults = {"429": 0.1, "500": 0.1, "drop": 0.05}
    with ChatServer(faults=faults, retry_after=0.01) as server:
        args = RUN + ["--vlm", "openai", "--vlm-url", server.url, "--vlm-model", "sim-vlm"]
        assert cli.main(args + ["--out", str(tmp_path / "a"), "--vlm-cache", ""]) == 0
        calls = len(server.log)
        assert cli.main(args + ["--out", str(tmp_path / "b"),
                                "--vlm-cache", str(tmp_path / "cache")]) == 0
        fresh = len(server.log) - calls
        assert cli.main(args + ["--out", str(tmp_path / "c"),
                                "--vlm-cache", str(tmp_path / "cache")]) == 0
        # the third run asked the server nothing but its check (each run's first request)
        assert {d for _, d, _ in server.log[calls + fresh:]} == {server.log[0][1]}
    a, b, c = (_rows(tmp_path / x) for x in "abc")
    assert a == b == c  # same episodes, same answers: the same results, bit for bit
    assert all(r["prompt_set"] == "paper@v1" and r["vlm_model"] == "sim-vlm" for r in a)
    svc = [_summary(tmp_path / x)["vlm_service"] for x in "abc"]
    assert svc[0]["queue"]["retries"] > 0 and svc[0]["queue"]["failed"] == 0
    assert svc[0]["loop"]["frontier_queries"] > 0 and svc[0]["loop"]["unreadable"] == 0
    assert svc[2]["queue"]["cache_hits"] == svc[2]["queue"]["queries"] > 0
    assert sum(r["vlm_queries"] for r in a) == svc[0]["loop"]["frontier_queries"] + \
        svc[0]["loop"]["presence_queries"]


def test_overlapped_mode_merges_late_answers_with_history(tmp_path):
    # An episode asks again only once its last answer is in, and how many steps an answer takes
    # depends on the loop's speed: 48 steps (8 keyframes) leave room for three queries, so for
    # a history of two, even where an answer takes up to two keyframe intervals.
    run = RUN[:RUN.index("--max-steps") + 1] + ["48"] + RUN[RUN.index("--max-steps") + 2:]
    with ChatServer(latency=0.15) as server:
        args = run + ["--vlm", "openai", "--vlm-url", server.url, "--vlm-model", "sim-vlm",
                      "--vlm-mode", "overlapped", "--vlm-cache", "", "--out", str(tmp_path),
                      "--prompt-set", "paper_history", "--vlm-history", "2"]
        assert cli.main(args) == 0
        images = server.images_per_request
    loop = _summary(tmp_path)["vlm_service"]["loop"]
    assert loop["frontier_queries"] > 0 and loop["staleness_max"] >= 1  # answers came late
    assert len(_rows(tmp_path)) == 3
    assert _rows(tmp_path)[0]["prompt_set"] == "paper_history@v1"
    assert max(images) == 3 and images[2] > 0  # keyframe + up to two past keyframes


def test_hf_backend_runs_the_loop_and_its_garbage_is_counted(tmp_path):
    pytest.importorskip("transformers")
    from hf_tiny import build_tiny_vlm  # tests/ is on sys.path under pytest
    model = build_tiny_vlm(tmp_path / "tiny")
    args = RUN[:4] + ["8"] + RUN[5:] + ["--vlm", "hf", "--vlm-model", str(model),
                                        "--vlm-concurrency", "4", "--vlm-cache", "",
                                        "--out", str(tmp_path / "run")]
    assert cli.main(args) == 0
    svc = _summary(tmp_path / "run")["vlm_service"]
    asked = svc["loop"]["frontier_queries"]
    assert asked > 0 and svc["queue"]["answered"] == asked + svc["loop"]["presence_queries"]
    assert svc["loop"]["unreadable"] == asked  # a random model never writes a readable answer
    assert len(svc["loop"]["parse_failures"]) > 0


def test_external_vlm_flags_are_checked(capsys):
    assert cli.main(RUN + ["--vlm", "openai"]) == 2
    assert "--vlm-url" in capsys.readouterr().err
    assert cli.main(RUN + ["--vlm", "openai,oracle", "--vlm-url", "u", "--vlm-model", "m"]) == 2
    assert cli.main(RUN + ["--vlm", "hf", "--vlm-model", "m", "--prompt-set", "nope"]) == 2
    assert "paper" in capsys.readouterr().err
    assert cli.main(RUN + ["--vlm", "hf", "--vlm-model", "m", "--vlm-history", "2"]) == 2
    assert "paper_history" in capsys.readouterr().err



def test_a_server_that_cannot_answer_stops_the_run_before_it_starts(tmp_path, capsys,
                                                                     monkeypatch):
    """One line naming the URL and the cause, exit status 2, before any episode is generated
    or compiled and before the run folder is written."""
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    out = tmp_path / "run"
    openai = lambda url, model="sim-vlm": RUN + [  # noqa: E731
        "--vlm", "openai", "--vlm-url", url, "--vlm-model", model, "--out", str(out)]
    with closed_port_url() as closed, ChatServer(models=("sim-vlm",)) as listed, \
            ChatServer(api_key="k") as keyed:
        cases = [(openai(closed), f"VLM server {closed}: unreachable (Connection refused)"),
                 (openai(listed.url, "nope"), f"VLM server {listed.url}: does not serve model "
                                              f"'nope' (it lists: sim-vlm;"),
                 (openai(keyed.url), f"VLM server {keyed.url}: wants an API key (HTTP 401: "
                                     f"Incorrect API key provided.); put it in $OPENAI_API_KEY")]
        for args, line in cases:
            assert cli.main(args) == 2
            err = capsys.readouterr().err
            assert err.startswith(f"ofjax: error: {line}") and err.count("\n") == 1, err
            assert not out.exists()
        monkeypatch.setenv("OPENAI_API_KEY", "wrong")
        assert cli.main(openai(keyed.url)) == 2
        assert "refused the API key in $OPENAI_API_KEY (HTTP 401" in capsys.readouterr().err
        assert listed.log == keyed.log == []  # no query was ever asked
    assert cli.main(openai(closed) + ["--vlm-extra-body", "{top_k: 20}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ofjax: error: --vlm-extra-body is not JSON") and err.count("\n") == 1
    assert cli.main(openai(closed) + ["--vlm-extra-body", "[1]"]) == 2
    assert "must be a JSON object" in capsys.readouterr().err


def test_a_failing_server_stops_the_run_and_resume_finishes_it(tmp_path, capsys):
    """Two batches of three: the first batch's answers come from the cache, every query of the
    second fails. The run stops (exit 1, one line) with the first batch's rows kept; --resume
    against the healed server finishes it, as an uninterrupted run would have."""
    six = RUN[:2] + ["6"] + RUN[3:] + ["--batch", "3"]
    with ChatServer() as server:
        args = six + ["--vlm", "openai", "--vlm-url", server.url, "--vlm-model", "sim-vlm"]
        cache = ["--vlm-cache", str(tmp_path / "cache")]
        assert cli.main(args + ["--vlm-cache", "", "--out", str(tmp_path / "whole")]) == 0
        first = RUN + args[len(six):] + cache + ["--out", str(tmp_path / "first")]
        assert cli.main(first) == 0  # the first batch's answers, into the cache
        server.faults = {"500": 1.0}
        stopped = args + cache + ["--out", str(tmp_path / "stopped"),
                                  "--set", "run.vlm_failure_min_queries=8"]
        assert cli.main(stopped) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("ofjax: error: ")
        assert "VLM queries failed after retries" in err and "most often: http_500" in err
        assert f"continue with --resume --out {tmp_path / 'stopped'}" in err
        whole = sorted(_rows(tmp_path / "whole"), key=lambda r: r["index"])
        assert sorted(_rows(tmp_path / "stopped"), key=lambda r: r["index"]) == whole[:3]
        assert not (tmp_path / "stopped" / "summary.json").exists()
        server.faults = {}
        assert cli.main(stopped + ["--resume"]) == 0
    assert _rows(tmp_path / "stopped") == _rows(tmp_path / "whole")
    summary = _summary(tmp_path / "stopped")
    assert summary["resumed_episodes"] == 3 and summary["vlm_service"]["queue"]["failed"] == 0


def test_simulated_vlm_through_the_service_reproduces_the_compiled_loop(tmp_path):
    """The simulated backend behind the serving interface: the same answers, now as model text
    through the queue and the parser, give the compiled loop's results exactly."""
    args = RUN + ["--vlm", "semantic"]
    assert cli.main(args + ["--out", str(tmp_path / "compiled")]) == 0
    assert cli.main(args + ["--vlm-service", "--out", str(tmp_path / "service")]) == 0
    compiled, service = _rows(tmp_path / "compiled"), _rows(tmp_path / "service")
    drop = lambda rows: [{k: v for k, v in r.items() if k not in ("vlm_model", "prompt_set")}
                         for r in rows]  # noqa: E731
    assert drop(service) == drop(compiled)
    svc = _summary(tmp_path / "service")["vlm_service"]
    assert svc["backend"] == "sim" and svc["model"] == "semantic"
    assert svc["queue"]["answered"] == svc["queue"]["queries"] > 0
    assert svc["loop"]["unreadable"] == 0 and svc["loop"]["failed"] == 0
