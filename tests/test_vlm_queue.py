"""The VLM queue and the OpenAI-compatible backend against a real loopback HTTP server."""
import hashlib
import itertools
import json
import multiprocessing
import os
import signal
import sqlite3
import time

import cv2
import numpy as np
import pytest

from experiments.bench.chat_server import (FAULTS, ChatServer, closed_port_url,
                                     expected_frontier_answer, expected_presence)
from ofjax.serving.cache import FORMAT, AnswerCache, cache_key
from ofjax.serving.openai_backend import (OpenAIBackend, OpenAIConfig, check_server,
                                          error_message, refused_parameter, retry_after_seconds)
from ofjax.serving.query import BackendError, Query, ServiceUnusable
from ofjax.serving.queue import QueueConfig, VLMQueue

LABELS = ["A", "B", "C"]
SCHEMA = {"type": "object", "required": LABELS,
          "properties": {k: {"type": "object", "required": ["probability"],
                             "properties": {"probability": {"type": "number"}}} for k in LABELS}}
FAST = dict(backoff_base=0.02, backoff_cap=0.2)


def _images(n, seed=0):
    rng = np.random.default_rng(seed)
    return [cv2.imencode(".jpg", rng.integers(0, 256, (12, 16, 3), np.uint8))[1].tobytes()
            for _ in range(n)]


def _frontier_queries(n, seed=0, schema=SCHEMA):
    prompt = "Assume the labeled frontiers A, B, C represent possible places to go."
    return [Query(prompt, (im,), schema) for im in _images(n, seed)]


def _probs(text):
    return {k: v["probability"] for k, v in json.loads(text).items()}


def _queue(server, cache=None, timeout=2.0, **cfg):
    backend = OpenAIBackend(OpenAIConfig(server.url, "sim-vlm", timeout=timeout))
    return VLMQueue(backend, QueueConfig(**{**FAST, "timeout": timeout, **cfg}), cache)


def test_answers_are_the_servers_and_the_key_is_sent_not_kept(monkeypatch):
    monkeypatch.setenv("OFJAX_TEST_KEY", "s3cret")
    queries = _frontier_queries(6) + [Query("Is a plant in view?", (im,), None, "presence")
                                      for im in _images(2, seed=1)]
    with ChatServer(api_key="s3cret") as server:
        backend = OpenAIBackend(OpenAIConfig(server.url, "sim-vlm", api_key_env="OFJAX_TEST_KEY"))
        with VLMQueue(backend, QueueConfig(**FAST)) as q:
            results = [f.result(timeout=10) for f in q.submit_many(queries)]
            assert "s3cret" not in json.dumps(backend.params()) + q.key(queries[0])
    for query, r in zip(queries[:6], results[:6]):
        assert r.ok and r.attempts == 1
        assert _probs(r.text) == expected_frontier_answer(list(query.images), LABELS)
    for query, r in zip(queries[6:], results[6:]):
        assert json.loads(r.text)[0]["probability"] == expected_presence(list(query.images))
    # Without the key the server refuses (401): not retryable, so one call and a reason.
    with ChatServer(api_key="s3cret") as server, _queue(server) as q:
        r = q.submit(queries[0]).result(timeout=10)
    assert not r.ok and r.reason == "http_401" and r.attempts == 1


def test_every_fault_at_once_no_lost_query_bounded_retries():
    faults = {name: 0.05 for name in FAULTS}  # 45% of all requests hit some fault
    queries = _frontier_queries(150, seed=2)
    with ChatServer(capacity=16, latency=0.01, faults=faults, hang=1.0) as server:
        with _queue(server, timeout=0.4, max_concurrency=24, max_attempts=10) as q:
            futures = q.submit_many(queries)
            results = [f.result(timeout=60) for f in futures]
            m = q.metrics()
        assert server.max_active <= 16
        assert {f for _, _, f in server.log} >= set(FAULTS)  # every fault was injected
    assert len(results) == len(queries) and m["answered"] + m["failed"] == len(queries)
    assert m["calls"] <= 10 * len(queries) and m["retries"] > 0
    for query, r in zip(queries, results):
        assert r.attempts <= 10
        if not r.ok:  # only after every attempt failed in a retryable way
            assert r.attempts == 10 and r.reason in ("http_429", "http_500", "http_503",
                                                     "timeout", "connection", "bad_response")
            continue
        expected = expected_frontier_answer(list(query.images), LABELS)
        try:
            got = _probs(r.text)
        except ValueError:
            continue  # a truncated answer: the parser's business
        if set(got) == set(LABELS) and all(0 <= p <= 1 for p in got.values()):
            assert got == expected  # every clean answer is the server's
    assert sum(r.ok for r in results) >= 0.98 * len(results)


def test_retry_after_is_honoured():
    with ChatServer(faults={"429": 1.0}, retry_after=0.4) as server:
        with _queue(server, max_attempts=3) as q:
            r = q.submit(_frontier_queries(1)[0]).result(timeout=10)
        times = [t for t, _, _ in server.log]
    assert not r.ok and r.reason == "http_429" and r.attempts == 3
    assert all(b - a >= 0.38 for a, b in zip(times, times[1:])), np.diff(times)


def test_timeout_is_retried_then_answered():
    query = _frontier_queries(1, seed=3)[0]
    with ChatServer(hang=2.0) as server:
        server.faults = {"timeout": 1.0}
        with _queue(server, timeout=0.3) as q:
            future = q.submit(query)
            time.sleep(0.5)  # the first call has timed out by now; later calls succeed
            server.faults = {}
            r = future.result(timeout=10)
    assert r.ok and r.attempts >= 2
    assert _probs(r.text) == expected_frontier_answer(list(query.images), LABELS)


def test_unreachable_server_fails_every_query_with_a_reason():
    with ChatServer() as server:
        url = server.url
    backend = OpenAIBackend(OpenAIConfig(url, "sim-vlm", timeout=0.5))
    with VLMQueue(backend, QueueConfig(max_attempts=2, **FAST)) as q:
        results = [f.result(timeout=10) for f in q.submit_many(_frontier_queries(5))]
    assert all(r.reason == "connection" and r.attempts == 2 for r in results)


def test_concurrency_cap_and_rate_limit():
    with ChatServer(capacity=64, latency=0.1) as server:
        with _queue(server, max_concurrency=5) as q:
            [f.result(timeout=20) for f in q.submit_many(_frontier_queries(20, seed=4))]
        assert server.max_active == 5
    with ChatServer(capacity=64) as server:
        with _queue(server, rate_limit=20.0) as q:
            t0 = time.monotonic()
            [f.result(timeout=20) for f in q.submit_many(_frontier_queries(21, seed=5))]
            elapsed = time.monotonic() - t0
    assert elapsed >= 0.95  # 21 calls at 20 per second: the last starts after 1 s


def test_close_ends_waiting_queries_as_cancelled():
    with ChatServer(capacity=1, latency=0.3) as server:
        q = _queue(server, max_concurrency=1)
        futures = q.submit_many(_frontier_queries(6, seed=6))
        time.sleep(0.1)
        q.close()
    results = [f.result(timeout=5) for f in futures]
    assert all(r.reason == "cancelled" for r in results[1:])
    with pytest.raises(RuntimeError):
        q.submit(_frontier_queries(1)[0])


def test_cache_replays_a_run_without_calling_the_server(tmp_path):
    queries = _frontier_queries(12, seed=7)
    with ChatServer() as server:
        with _queue(server, AnswerCache(tmp_path)) as q:
            first = [f.result(timeout=10).text for f in q.submit_many(queries)]
        calls = len(server.log)
        with _queue(server, AnswerCache(tmp_path)) as q:
            again = [f.result(timeout=10) for f in q.submit_many(queries)]
            assert q.metrics()["cache_hits"] == 12
        assert len(server.log) == calls == 12
    assert [r.text for r in again] == first and all(r.cached and r.attempts == 0 for r in again)


def test_cache_key_covers_backend_model_params_and_the_request():
    query = _frontier_queries(1)[0]
    other = Query(query.prompt, _images(1, seed=9), query.schema)

    def key(q=query, url="http://x/v1", **cfg):
        b = OpenAIBackend(OpenAIConfig(url, **{"model": "m", **cfg}))
        return cache_key(b.name, b.model, b.params(), q)

    keys = {key(), key(model="m2"), key(temperature=0.7), key(q=other),
            key(q=Query(query.prompt, query.images, None)),
            key(q=Query(query.prompt + " ", query.images, query.schema))}
    assert len(keys) == 6
    assert key(url="http://y/v1") == key()  # the same model elsewhere answers the same


def test_corrupt_cache_entries_are_detected_not_trusted(tmp_path):
    cache = AnswerCache(tmp_path)
    keys = [f"{i:02x}" + "0" * 62 for i in range(3)]
    for k in keys:
        cache.put(k, f"answer {k[:2]}")
    with sqlite3.connect(cache.file) as db:  # text changed behind the checksum's back
        db.execute("UPDATE answers SET text = 'tampered' WHERE key = ?", (keys[0],))
    assert [cache.get(k) for k in keys] == [None, "answer 01", "answer 02"]
    assert cache.stats.corrupt == 1 and cache.stats.hits == 2 and cache.stats.misses == 1
    cache.put(keys[0], "fresh")
    assert cache.get(keys[0]) == "fresh"
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "answers.sqlite3").write_text("not a database, " * 100)
    with pytest.raises(ServiceUnusable, match="answers.sqlite3 is not a readable SQLite"):
        AnswerCache(tmp_path / "other")


def test_cache_is_bounded_and_evicts_the_least_recently_used(tmp_path):
    key = lambda i: f"{i:064x}"  # noqa: E731
    entry = 64 + 36  # bytes of one entry: the key and a 36-byte answer
    cache = AnswerCache(tmp_path, max_bytes=4 * entry)
    for i in range(4):
        cache.put(key(i), f"answer {i}".ljust(36))
    assert cache.get(key(0)) is not None  # 0 is now the most recently used: 1 goes first
    cache.put(key(4), "answer 4".ljust(36))
    cache.put(key(5), "answer 5".ljust(36))
    assert cache.stats.evictions == 2
    assert [cache.get(key(i)) is not None for i in range(6)] == [True, False, False, True,
                                                                True, True]
    cache.put(key(0), "x" * 36)  # a rewrite of a stored key changes no count
    cache.put(key(9), "y" * 1000)  # larger than the whole bound: not stored, nothing evicted
    cache.close()
    again = AnswerCache(tmp_path, max_bytes=4 * entry)  # the bound and the order persist
    assert again.get(key(9)) is None and again.stats.evictions == 0
    again.put(key(6), "answer 6".ljust(36))
    assert [again.get(key(i)) is not None for i in (3, 4, 5, 0, 6)] == [False, True, True,
                                                                       True, True]
    with sqlite3.connect(again.file) as db:
        assert db.execute("SELECT SUM(size) FROM answers").fetchone()[0] == 4 * entry


def test_cache_reads_answers_of_the_one_file_per_answer_layout(tmp_path):
    key = "ab" + "1" * 62
    old = tmp_path / "ab" / f"{key}.json"
    old.parent.mkdir()
    old.write_text(json.dumps({"format": FORMAT, "key": key, "text": "old answer",
                               "sha256": hashlib.sha256(b"old answer").hexdigest()}))
    cache = AnswerCache(tmp_path)
    assert cache.get(key) == "old answer" and cache.stats.hits == 1
    old.unlink()
    assert AnswerCache(tmp_path).get(key) == "old answer"  # copied into the store
    assert cache.get("ab" + "2" * 62) is None and cache.stats.misses == 1


def _write_many(root, worker):
    cache = AnswerCache(root)
    for i in range(200):
        cache.put(f"{i % 20:02x}" + "a" * 62, f"answer {i % 20}")  # 20 keys, many writers
        cache.put(f"{worker:02x}{i:04x}" + "b" * 58, "mine")


def test_cache_is_safe_under_concurrent_writer_processes(tmp_path):
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_write_many, args=(str(tmp_path), w)) for w in range(3)]
    for p in procs:
        p.start()
    cache = AnswerCache(tmp_path)
    seen = []
    while any(p.is_alive() for p in procs):  # read while they write: never a torn entry
        seen += [cache.get(f"{i:02x}" + "a" * 62) for i in range(20)]
    for p in procs:
        p.join()
        assert p.exitcode == 0
    assert all(s is None or s.startswith("answer ") for s in seen) and cache.stats.corrupt == 0
    assert [cache.get(f"{i:02x}" + "a" * 62) for i in range(20)] == [f"answer {i}"
                                                                     for i in range(20)]
    assert all(cache.get(f"{w:02x}{i:04x}" + "b" * 58) == "mine"
               for w in range(3) for i in range(200))
    with sqlite3.connect(cache.file) as db:  # every answer once, and the byte count exact
        n, size = db.execute("SELECT COUNT(*), SUM(size) FROM answers").fetchone()
        assert n == 20 + 3 * 200
        assert db.execute("SELECT value FROM meta WHERE name = 'bytes'").fetchone()[0] == size


def _write_forever(root):
    cache = AnswerCache(root)
    for i in itertools.count():
        cache.put(f"{i:064x}", f"answer {i} " * 50)


def test_a_killed_writer_leaves_a_readable_store(tmp_path):
    proc = multiprocessing.get_context("spawn").Process(target=_write_forever,
                                                        args=(str(tmp_path),))
    proc.start()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # until it has written a few hundred answers
        time.sleep(0.2)
        if (tmp_path / "answers.sqlite3").exists():
            with sqlite3.connect(tmp_path / "answers.sqlite3", timeout=30) as db:
                # the file exists a moment before the writer has made its tables
                made = db.execute("SELECT COUNT(*) FROM sqlite_master WHERE type = 'table' "
                                  "AND name = 'answers'").fetchone()[0]
                if made and db.execute("SELECT COUNT(*) FROM answers").fetchone()[0] > 300:
                    break
    os.kill(proc.pid, signal.SIGKILL)  # mid-write, as likely as not
    proc.join()
    cache = AnswerCache(tmp_path)
    with sqlite3.connect(cache.file) as db:
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        keys = [k for (k,) in db.execute("SELECT key FROM answers")]
    assert len(keys) > 300
    assert all(cache.get(k) == f"answer {int(k, 16)} " * 50 for k in keys)
    assert cache.stats.corrupt == 0
    cache.put("f" * 64, "after")  # and writable
    assert cache.get("f" * 64) == "after"



def _check(url, model="sim-vlm", key_env="OFJAX_TEST_KEY"):
    return check_server(OpenAIBackend(OpenAIConfig(url, model, api_key_env=key_env,
                                                   timeout=5.0)))


def test_check_names_the_url_and_why_a_server_cannot_be_used(monkeypatch):
    with closed_port_url() as url, pytest.raises(
            ServiceUnusable, match=rf"^VLM server {url}: unreachable \(Connection refused\)$"):
        _check(url)
    monkeypatch.setenv("OFJAX_TEST_KEY", "s3cret")
    with ChatServer(models=("sim-vlm", "other")) as server:
        assert _check(server.url) == []
        with pytest.raises(ServiceUnusable, match=r"does not serve model 'nope' \(it lists: "
                                                  r"other, sim-vlm; .*http_404"):
            _check(server.url, "nope")
        with pytest.raises(ServiceUnusable, match="has no chat completions endpoint at "
                                                  f"{server.url}/x/chat/completions"):
            _check(server.url + "/x")  # a wrong root: no /models either
    with ChatServer(models=("sim-vlm",), list_models=False) as server:  # a 404 on the request
        assert _check(server.url) == []
        with pytest.raises(ServiceUnusable, match=r"does not serve model 'nope' \(HTTP 404: "
                                                  r"The model `nope` does not exist.\)"):
            _check(server.url, "nope")
    with ChatServer(api_key="other") as server:  # /models not served: the request tells
        with pytest.raises(ServiceUnusable, match=r"refused the API key in \$OFJAX_TEST_KEY "
                                                  r"\(HTTP 401: Incorrect API key"):
            _check(server.url)
        with pytest.raises(ServiceUnusable, match=r"wants an API key \(HTTP 401: .*\); put "
                                                  r"it in \$OFJAX_UNSET_KEY"):
            _check(server.url, key_env="OFJAX_UNSET_KEY")
    with ChatServer(models=("sim-vlm",), api_key="other") as server:  # refused at /models
        with pytest.raises(ServiceUnusable, match="refused the API key"):
            _check(server.url)
        assert server.log == []
    with ChatServer(faults={"503": 1.0}) as server:  # failing now, maybe not later: it passes
        assert _check(server.url) == []


def test_refused_parameters_are_fixed_once_and_kept(tmp_path):
    queries = _frontier_queries(6, seed=10)
    with ChatServer(refuse=("max_tokens", "temperature")) as server:
        backend = OpenAIBackend(OpenAIConfig(server.url, "sim-vlm"))
        asked = backend.params()
        with VLMQueue(backend, QueueConfig(max_concurrency=1, **FAST),
                      AnswerCache(tmp_path)) as q:
            results = [f.result(timeout=10) for f in q.submit_many(queries)]
        assert server.refused == {"max_tokens": 1, "temperature": 1}  # then never again
        assert [sorted(f) for f in server.fields[2:]] == [["max_completion_tokens", "model"]] * 6
        assert all(f["max_completion_tokens"] == 512 for f in server.fields[2:])
        assert len(backend.adjustments) == 2 and backend.params()["temperature"] is None
        # the answers are filed under what was asked (the model's own temperature)
        fresh = OpenAIBackend(OpenAIConfig(server.url, "sim-vlm"))
        assert fresh.params() == asked and len(check_server(fresh)) == 2  # the check learns
        calls = len(server.log)
        with VLMQueue(fresh, QueueConfig(**FAST), AnswerCache(tmp_path)) as q:
            again = [f.result(timeout=10) for f in q.submit_many(queries)]
        assert len(server.log) == calls and all(r.cached for r in again)
    assert all(r.ok for r in results) and [r.text for r in again] == [r.text for r in results]
    for query, r in zip(queries, results):
        assert _probs(r.text) == expected_frontier_answer(list(query.images), LABELS)


def test_extra_body_fields_reach_the_server_and_the_key():
    extra = {"top_k": 20, "chat_template_kwargs": {"enable_thinking": False}}
    query = _frontier_queries(1, seed=11)[0]
    with ChatServer() as server:
        backend = OpenAIBackend(OpenAIConfig(server.url, "sim-vlm", extra_body=extra))
        with VLMQueue(backend, QueueConfig(**FAST)) as q:
            assert q.submit(query).result(timeout=10).ok
            plain = VLMQueue(OpenAIBackend(OpenAIConfig(server.url, "sim-vlm")))
            assert plain.key(query) != q.key(query)
            plain.close()
    assert server.fields == [{"model": "sim-vlm", "temperature": 0.0, "max_tokens": 512,
                              **extra}]


def test_server_error_messages_and_refusals_are_read():
    assert error_message(b'{"error": {"message": "The  model\\n`x` is gone"}}') == \
        "The model `x` is gone"
    assert error_message(b'{"error": "model \\"x\\" not found"}') == 'model "x" not found'
    assert error_message(b'{"detail": "Not Found"}') == "Not Found"
    assert error_message(b"<html>" + b"x" * 400) == "<html>" + "x" * 294
    refused = lambda err: refused_parameter(json.dumps({"error": err}).encode())  # noqa: E731
    assert refused({"message": "Unsupported value: 'temperature' does not support 0 with this "
                               "model.", "param": "temperature"}) == "temperature"
    assert refused("'max_tokens' is not supported, use 'max_completion_tokens'") == "max_tokens"
    # a limit that is too large is not an unsupported parameter: no renaming fixes it
    assert refused({"message": "max_tokens is too large: 10**6. This model supports at most "
                               "16384 completion tokens", "param": "max_tokens"}) is None
    assert refused({"message": "Unsupported parameter: 'max_completion_tokens'"}) is None


def test_retry_after_header_forms():
    assert retry_after_seconds("2") == 2.0 and retry_after_seconds("0.5") == 0.5
    assert retry_after_seconds(None) is None and retry_after_seconds("soon") is None
    assert retry_after_seconds("Wed, 21 Oct 2015 07:28:10 GMT", now=1445412480.0) == 10.0
    err = BackendError("http_429", retryable=True, retry_after=1.0)
    assert err.retryable and err.reason == "http_429"
