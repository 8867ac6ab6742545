"""The asynchronous query queue: keeps a VLM backend saturated and ends every query.

``VLMQueue(backend, cfg, cache)`` runs an asyncio event loop in a background thread. ``submit``
returns at once with a ``concurrent.futures.Future`` of a ``Result``, so the batched episode
loop never blocks on the network; it waits on the futures only where its scheduling mode says so
(``lockstep``: at each keyframe; ``overlapped``: never, it polls).

Workers (``max_concurrency`` of them) each take up to ``backend.max_batch`` waiting queries,
wait for the rate limiter and call the backend. A retryable failure (429, 5xx, timeout, dropped
connection) is retried after a full-jitter exponential backoff (uniform in [0, min(cap, base *
2^n)]), at least as long as the server's Retry-After; anything else fails the query at once.
Every query ends answered or failed with a reason, including when the queue is closed early
("cancelled") and when a backend raises something unexpected ("error: ..."): no query is lost.
Answers are written to the cache, and a cached query never reaches a worker. A query's cache
key holds the backend's parameters when it is submitted; a backend that changed its request on
the way (``openai_backend``: a parameter the server refused) has its answer stored under the
parameters it was answered with.
"""
from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import dataclasses
import random
import threading
import time

import numpy as np

from ofjax.serving.cache import AnswerCache, cache_key
from ofjax.serving.loop_thread import LoopThread
from ofjax.serving.query import Backend, BackendError, Query


@dataclasses.dataclass(frozen=True)
class QueueConfig:
    """Attributes:
      max_concurrency: backend calls in flight at once (servers batch continuously; cap here).
      rate_limit: backend calls started per second at most; 0 for no limit.
      max_attempts: calls per query at most (the first one and the retries).
      backoff_base, backoff_cap: s; the n-th retry waits uniform(0, min(cap, base * 2^(n-1))).
      timeout: s per call.
      seed: of the backoff jitter.
    """

    max_concurrency: int = 64
    rate_limit: float = 0.0
    max_attempts: int = 6
    backoff_base: float = 0.25
    backoff_cap: float = 30.0
    timeout: float = 120.0
    seed: int = 0

    def __post_init__(self):
        if self.max_concurrency < 1 or self.max_attempts < 1:
            raise ValueError("max_concurrency and max_attempts must be >= 1")
        if self.rate_limit < 0 or self.timeout <= 0 or self.backoff_base < 0:
            raise ValueError("rate_limit, backoff_base must be >= 0 and timeout > 0")


@dataclasses.dataclass(frozen=True)
class Result:
    """How a query ended.

    Attributes:
      text: the answer text; None when the query failed.
      reason: why it failed ("http_429", "timeout", "cancelled", ...); None when answered.
      attempts: backend calls made for it (0 for a cache hit).
      latency: s from submit to the end.
      cached: answered from the cache.
    """

    text: str | None
    reason: str | None
    attempts: int
    latency: float
    cached: bool = False

    @property
    def ok(self) -> bool:
        return self.reason is None


@dataclasses.dataclass
class _Item:
    query: Query
    key: str
    future: concurrent.futures.Future
    submitted: float  # time.monotonic()
    params: dict  # the backend's, in the key
    attempts: int = 0


class VLMQueue:
    """Submit queries from any thread; results arrive as futures (see the module docstring).

    Args:
      backend: the ``ofjax.serving.query.Backend`` to call.
      cfg: concurrency, rate limit, retries and timeout.
      cache: an ``AnswerCache`` or None.
    """

    def __init__(self, backend: Backend, cfg: QueueConfig = QueueConfig(),
                 cache: AnswerCache | None = None):
        self.backend, self.cfg, self.cache = backend, cfg, cache
        self._rng = random.Random(cfg.seed)
        self._lock = threading.Lock()
        self._latencies: list[float] = []
        self._counts = collections.Counter()
        self._reasons = collections.Counter()
        self._first = self._last = None
        self._closed = False
        self._io = LoopThread("vlm-queue")
        self._pending: asyncio.Queue = self._io.run(self._make_queue())
        self._next_start = 0.0
        for _ in range(cfg.max_concurrency):
            self._io.submit(self._worker())

    @staticmethod
    async def _make_queue():
        return asyncio.Queue()

    # -- submitting ---------------------------------------------------------------------------

    def key(self, query: Query, params: dict | None = None) -> str:
        """The cache key of ``query`` under ``params`` (default: the backend's now)."""
        params = self.backend.params() if params is None else params
        return cache_key(self.backend.name, self.backend.model, params, query)

    def submit(self, query: Query) -> concurrent.futures.Future:
        """Queues one query; returns a Future of its ``Result`` (never raises for the query's
        own failure: that is a Result with a reason)."""
        if self._closed:
            raise RuntimeError("the queue is closed")
        now = time.monotonic()
        with self._lock:
            self._counts["queries"] += 1
            self._first = now if self._first is None else self._first
        params = self.backend.params()
        item = _Item(query, self.key(query, params), concurrent.futures.Future(), now, params)
        text = self.cache.get(item.key) if self.cache is not None else None
        if text is not None:
            self._finish(item, text, None, cached=True)
        else:
            self._io.call_soon(self._pending.put_nowait, item)
        return item.future

    def submit_many(self, queries) -> list[concurrent.futures.Future]:
        return [self.submit(q) for q in queries]

    # -- serving ------------------------------------------------------------------------------

    async def _worker(self) -> None:
        while True:
            batch = [await self._pending.get()]
            while len(batch) < self.backend.max_batch and not self._pending.empty():
                batch.append(self._pending.get_nowait())
            try:
                await self._serve(batch)
            except asyncio.CancelledError:
                for item in batch:
                    self._finish(item, None, "cancelled")
                raise
            except Exception as err:  # noqa: BLE001 - a bug must fail the queries, not lose them
                for item in batch:
                    self._finish(item, None, f"error: {err!r}")

    async def _wait_rate(self) -> None:
        if self.cfg.rate_limit <= 0:
            return
        now = asyncio.get_running_loop().time()
        start = max(now, self._next_start)
        self._next_start = start + 1.0 / self.cfg.rate_limit
        await asyncio.sleep(start - now)

    def _backoff(self, retry: int, retry_after: float | None) -> float:
        cap = min(self.cfg.backoff_cap, self.cfg.backoff_base * 2.0 ** (retry - 1))
        delay = self._rng.uniform(0.0, cap)
        return max(delay, retry_after or 0.0)

    async def _serve(self, batch: list[_Item]) -> None:
        for attempt in range(1, self.cfg.max_attempts + 1):
            await self._wait_rate()
            for item in batch:
                item.attempts += 1
            with self._lock:
                self._counts["calls"] += 1
            try:
                texts = await asyncio.wait_for(
                    self.backend.complete([item.query for item in batch]), self.cfg.timeout)
                if len(texts) != len(batch) or not all(isinstance(t, str) for t in texts):
                    raise BackendError("bad_response", retryable=False,
                                       detail=f"{len(texts)} answers for {len(batch)} queries")
            except BackendError as e:
                err = e
            except (asyncio.TimeoutError, TimeoutError):
                err = BackendError("timeout", retryable=True)
            else:
                params = self.backend.params()
                for item, text in zip(batch, texts):
                    if self.cache is not None:
                        same = params == item.params
                        self.cache.put(item.key if same else self.key(item.query, params), text)
                    self._finish(item, text, None)
                return
            if not err.retryable or attempt == self.cfg.max_attempts:
                for item in batch:
                    self._finish(item, None, err.reason)
                return
            with self._lock:
                self._counts["retries"] += len(batch)
            await asyncio.sleep(self._backoff(attempt, err.retry_after))

    def _finish(self, item: _Item, text: str | None, reason: str | None,
                cached: bool = False) -> None:
        if item.future.done():
            return
        now = time.monotonic()
        result = Result(text=text, reason=reason, attempts=item.attempts,
                        latency=now - item.submitted, cached=cached)
        with self._lock:
            self._last = now
            if cached:
                self._counts["cache_hits"] += 1
            elif reason is None:
                self._counts["answered"] += 1
                self._latencies.append(result.latency)
            else:
                self._counts["failed"] += 1
                self._reasons[reason] += 1
        item.future.set_result(result)

    # -- metrics and shutdown -----------------------------------------------------------------

    def ended(self) -> tuple[int, int]:
        """(queries ended so far, how many of them failed): cheap enough to ask every step."""
        with self._lock:
            c = self._counts
            return c["cache_hits"] + c["answered"] + c["failed"], c["failed"]

    def metrics(self) -> dict:
        """Counts (queries, cache_hits, answered, failed, calls, retries), failure reasons,
        latency percentiles of answered queries (s) and throughput (answered + cache hits per s
        from the first submit to the last result)."""
        with self._lock:
            c, lat = dict(self._counts), np.asarray(self._latencies)
            span = (self._last - self._first) if self._last is not None else 0.0
            out = {k: c.get(k, 0) for k in ("queries", "cache_hits", "answered", "failed",
                                            "calls", "retries")}
            out["failures"] = dict(self._reasons)
        for q in (50, 90, 99):
            out[f"latency_p{q}"] = float(np.percentile(lat, q)) if lat.size else None
        done = out["answered"] + out["cache_hits"]
        out["throughput"] = done / span if span > 0 else None
        return out

    def close(self) -> None:
        """Fails every query still waiting or in flight with "cancelled" and stops the loop."""
        if self._closed:
            return
        self._closed = True

        async def stop():
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            while not self._pending.empty():
                self._finish(self._pending.get_nowait(), None, "cancelled")
            aclose = getattr(self.backend, "aclose", None)
            if aclose is not None:
                await aclose()

        self._io.run(stop())
        self._io.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
