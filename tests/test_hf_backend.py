"""The local Hugging Face backend on a tiny random LLaVA built offline (tests/hf_tiny.py).

The model's answers are garbage, which is the point: they must still come back one per query,
deterministically, the same batched as alone (left padding), and the parser must turn them into
probabilities. The event loop must keep running while the model generates.
"""
import asyncio
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from hf_tiny import build_tiny_vlm
from ofjax.answers import parse_frontier
from ofjax.prompts import frontier_prompt
from ofjax.serving.hf_backend import HFBackend
from ofjax.serving.query import BackendError, Query
from ofjax.som import encode_jpeg

MAX_NEW_TOKENS = 12
MAX_BATCH = 3
LABELS = (["A", "B"], ["A", "B", "C"], ["A"])


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return build_tiny_vlm(tmp_path_factory.mktemp("tiny_vlm"))


@pytest.fixture(scope="module")
def backend(model_dir):
    return HFBackend(model_dir, device="cpu", max_new_tokens=MAX_NEW_TOKENS, max_batch=MAX_BATCH)


def jpeg(rng, h, w):
    return encode_jpeg(rng.integers(0, 256, (h, w, 3), dtype=np.uint8))


@pytest.fixture(scope="module")
def queries():
    """Three frontier queries of different prompt lengths and image counts (1, 2, 1), so the
    batch needs padding."""
    rng = np.random.default_rng(0)
    images = [(jpeg(rng, 48, 64),), (jpeg(rng, 60, 40), jpeg(rng, 32, 32)), (jpeg(rng, 64, 64),)]
    targets = ["chair", "potted plant in the living room", "tv"]
    return [Query(frontier_prompt(labels, target), imgs)
            for labels, target, imgs in zip(LABELS, targets, images)]


def complete(backend, queries):
    return asyncio.run(backend.complete(queries))


def test_one_text_per_query_deterministic(backend, queries):
    texts = complete(backend, queries)
    assert len(texts) == len(queries) and all(isinstance(t, str) for t in texts)
    assert any(texts), "the random model should write something for the parser to read"
    assert complete(backend, queries) == texts


def test_batch_matches_queries_one_at_a_time(backend, queries):
    # Right padding would put pad tokens between a short prompt and its answer, changing it.
    assert complete(backend, queries) == [complete(backend, [q])[0] for q in queries]


def test_answers_depend_on_prompt_and_images(backend, queries):
    # Guards the tests above against a model that ignores its input.
    assert len(set(complete(backend, queries))) == len(queries)
    frames = [np.zeros((48, 64, 3), np.uint8), np.full((48, 64, 3), 255, np.uint8)]
    same_prompt = [Query(queries[0].prompt, (encode_jpeg(f),)) for f in frames]
    first, second = complete(backend, same_prompt)
    assert first != second


def test_garbage_answers_parse_to_probabilities(backend, queries):
    for labels, text in zip(LABELS, complete(backend, queries)):
        answer = parse_frontier(text, labels)
        assert list(answer.probs) == labels and answer.text == text
        assert all(isinstance(p, float) and 0.0 <= p <= 1.0 for p in answer.probs.values())
        assert answer.ok or answer.error


def test_params_and_empty_batch(backend):
    assert backend.params() == {"max_new_tokens": MAX_NEW_TOKENS, "do_sample": False,
                                "dtype": "float32"}
    assert backend.name == "hf" and backend.max_batch == MAX_BATCH
    assert complete(backend, []) == []


def test_more_than_max_batch_is_refused(backend, queries):
    with pytest.raises(ValueError, match="max_batch=3"):
        complete(backend, queries + queries[:1])


def test_bad_jpeg_is_refused(backend):
    with pytest.raises(ValueError, match="not a decodable JPEG"):
        complete(backend, [Query("hi", (b"not a jpeg",))])


def test_generation_failure_is_a_backend_error(backend, queries, monkeypatch):
    def boom(**_):
        raise RuntimeError("CUDA out of memory")

    monkeypatch.setattr(backend._model, "generate", boom)
    with pytest.raises(BackendError, match="out of memory") as err:
        complete(backend, queries[:1])
    assert err.value.reason == "hf_error" and not err.value.retryable


def test_event_loop_runs_while_generating(backend, queries):
    async def main():
        ticks, done = 0, False

        async def ticker():
            nonlocal ticks
            while not done:
                ticks += 1
                await asyncio.sleep(0)

        task = asyncio.create_task(ticker())
        await backend.complete(queries)
        done = True
        await task
        return ticks

    assert asyncio.run(main()) > 0


def test_concurrent_calls_are_serialised(backend, queries, monkeypatch):
    generate, active, peak = backend._model.generate, [0], [0]
    guard = threading.Lock()

    def counting_generate(**kwargs):
        with guard:
            active[0] += 1
            peak[0] = max(peak[0], active[0])
        time.sleep(0.05)  # widen the window an unlocked second call would enter
        try:
            return generate(**kwargs)
        finally:
            with guard:
                active[0] -= 1

    async def both():
        return await asyncio.gather(backend.complete(queries), backend.complete(queries[:1]))

    expected = [complete(backend, queries), complete(backend, queries[:1])]
    monkeypatch.setattr(backend._model, "generate", counting_generate)
    assert list(asyncio.run(both())) == expected
    assert peak[0] == 1


def test_cancelled_call_stops_generating(model_dir, queries, monkeypatch):
    long = HFBackend(model_dir, device="cpu", max_new_tokens=400, max_batch=1)
    generate, new_tokens, finished = long._model.generate, [], threading.Event()

    def recording_generate(**kwargs):
        out = generate(**kwargs)
        new_tokens.append(out.shape[1] - kwargs["input_ids"].shape[1])
        finished.set()
        return out

    monkeypatch.setattr(long._model, "generate", recording_generate)
    complete(long, queries[:1])
    finished.clear()
    with pytest.raises(asyncio.TimeoutError):
        asyncio.run(asyncio.wait_for(long.complete(queries[:1]), 0.2))
    assert finished.wait(30), "the cancelled generation did not end"
    full, cut = new_tokens
    assert full > 200, "the answer should be long enough for a cancellation to cut it"
    assert cut < full


def test_module_imports_without_torch_or_transformers():
    code = ("import sys, ofjax.serving.hf_backend\n"
            "print(sorted(m for m in ('torch', 'transformers') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def test_not_a_model_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a directory"):
        HFBackend(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="no config.json"):
        HFBackend(tmp_path)


def test_bad_arguments(model_dir):
    with pytest.raises(ValueError, match="dtype"):
        HFBackend(model_dir, device="cpu", dtype="float77")
    with pytest.raises(ValueError, match="max_batch"):
        HFBackend(model_dir, max_batch=0)


def test_same_seed_same_model(tmp_path, backend, queries):
    again = HFBackend(build_tiny_vlm(tmp_path / "again"), device="cpu",
                      max_new_tokens=MAX_NEW_TOKENS, max_batch=MAX_BATCH)
    assert complete(again, queries) == complete(backend, queries)


def test_on_the_gpu_when_present(model_dir, queries):
    torch = pytest.importorskip("torch")
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    gpu = HFBackend(model_dir, max_new_tokens=MAX_NEW_TOKENS, max_batch=MAX_BATCH)
    assert gpu.device.type == "cuda" and gpu.params()["dtype"] == "bfloat16"
    assert next(gpu._model.parameters()).device.type == "cuda"
    for labels, text in zip(LABELS, complete(gpu, queries)):
        assert 0.0 <= min(parse_frontier(text, labels).probs.values()) <= 1.0
    # float32 on the GPU: the batch must still equal its queries one at a time.
    exact = HFBackend(model_dir, dtype="float32", max_new_tokens=MAX_NEW_TOKENS,
                      max_batch=MAX_BATCH)
    assert complete(exact, queries) == [complete(exact, [q])[0] for q in queries]
