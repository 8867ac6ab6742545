"""OpenAI-compatible chat completions over HTTP (vLLM, SGLang, Ollama, llama.cpp, Gemini's
compatibility endpoint): one request per query, images as base64 JPEG data URLs.

The API key is read from an environment variable at request time and sent only in the
Authorization header: it is not an attribute, not part of ``params()`` (hence never in a cache
key or a result file) and never in an error message. Errors map onto ``BackendError``: 429, 408
and 5xx are retryable (429's Retry-After is passed on), other 4xx are not; timeouts, refused or
dropped connections and unreadable bodies are retryable.
"""
from __future__ import annotations

import asyncio
import base64
import dataclasses
import email.utils
import json
import os
import secrets
import time

import aiohttp

from ofjax.serving.query import BackendError, Query


@dataclasses.dataclass(frozen=True)
class OpenAIConfig:
    """Attributes:
      base_url: the server's OpenAI-compatible root, e.g. "http://localhost:8000/v1".
      model: model name the server knows.
      api_key_env: environment variable holding the API key ("" or unset: no key sent).
      temperature, max_tokens: generation parameters (part of the cache key).
      structured_output: send the query's JSON schema as ``response_format`` (vLLM, llama.cpp
        and Gemini accept it; turn off for servers that reject it).
      timeout: s for one HTTP request.
    """

    base_url: str
    model: str
    api_key_env: str = "OPENAI_API_KEY"
    temperature: float = 0.0
    max_tokens: int = 512
    structured_output: bool = True
    timeout: float = 60.0


def retry_after_seconds(value: str | None, now: float | None = None) -> float | None:
    """Seconds from a Retry-After header (delta-seconds or an HTTP date), None if absent/bad."""
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value).timestamp()
    except (TypeError, ValueError, IndexError):
        return None
    return max(0.0, when - (time.time() if now is None else now))


def request_body(cfg: OpenAIConfig, query: Query) -> bytes:
    """The chat-completions JSON body for one query, as bytes.

    The images go in after encoding: base64 needs no JSON escaping, and letting ``json.dumps``
    scan a 100 kB string cost more CPU than the rest of the request."""
    marks = [f"@{secrets.token_hex(12)}@" for _ in query.images]  # no prompt holds these
    content = [{"type": "text", "text": query.prompt}]
    content += [{"type": "image_url", "image_url": {"url": m}} for m in marks]
    body = {"model": cfg.model, "messages": [{"role": "user", "content": content}],
            "temperature": cfg.temperature, "max_tokens": cfg.max_tokens}
    if cfg.structured_output and query.schema is not None:
        body["response_format"] = {"type": "json_schema", "json_schema": {
            "name": f"{query.kind}_answer", "schema": query.schema}}
    text = json.dumps(body).encode()
    for mark, jpeg in zip(marks, query.images):
        text = text.replace(mark.encode(), b"data:image/jpeg;base64," + base64.b64encode(jpeg), 1)
    return text


class OpenAIBackend:
    """``ofjax.serving.query.Backend`` over an OpenAI-compatible server (one request a query;
    the server batches continuously, so ``max_batch`` is 1 and the queue caps concurrency).

    aiohttp, not httpx: httpx's connection pool scans every connection for every request, which
    at 64 requests in flight cost ~30 ms of CPU a query here, more than the work itself.
    """

    name = "openai"
    max_batch = 1

    def __init__(self, cfg: OpenAIConfig):
        self.cfg = cfg
        self.model = cfg.model
        self._url = cfg.base_url.rstrip("/") + "/chat/completions"
        self._sessions: dict = {}  # one session per event loop (sessions are loop-bound)

    def params(self) -> dict:
        return {"temperature": self.cfg.temperature, "max_tokens": self.cfg.max_tokens,
                "structured_output": self.cfg.structured_output}

    def _session(self) -> aiohttp.ClientSession:
        loop = asyncio.get_running_loop()
        session = self._sessions.get(loop)
        if session is None or session.closed:
            session = aiohttp.ClientSession(
                connector=aiohttp.TCPConnector(limit=0),  # the queue caps concurrency
                timeout=aiohttp.ClientTimeout(total=self.cfg.timeout))
            self._sessions[loop] = session
        return session

    def _headers(self) -> dict:
        key = os.environ.get(self.cfg.api_key_env, "") if self.cfg.api_key_env else ""
        return {"Authorization": f"Bearer {key}"} if key else {}

    async def complete(self, queries: list[Query]) -> list[str]:
        if len(queries) != 1:
            raise ValueError(f"OpenAIBackend takes one query per call, got {len(queries)}")
        try:
            headers = {"Content-Type": "application/json", **self._headers()}
            async with self._session().post(self._url, headers=headers,
                                            data=request_body(self.cfg, queries[0])) as resp:
                status, retry_after = resp.status, resp.headers.get("Retry-After")
                raw = await resp.read()
        except (asyncio.TimeoutError, TimeoutError) as err:
            raise BackendError("timeout", retryable=True, detail=type(err).__name__) from None
        except aiohttp.ClientError as err:  # refused, reset, dropped mid-response
            raise BackendError("connection", retryable=True, detail=type(err).__name__) from None
        if status != 200:
            raise BackendError(f"http_{status}", retryable=status in (408, 429) or status >= 500,
                               retry_after=retry_after_seconds(retry_after))
        try:
            text = json.loads(raw)["choices"][0]["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError):
            raise BackendError("bad_response", retryable=True,
                               detail=f"unreadable body of {len(raw)} bytes") from None
        if not isinstance(text, str):
            raise BackendError("bad_response", retryable=True, detail="content is not text")
        return [text]

    async def aclose(self) -> None:
        for session in self._sessions.values():
            await session.close()
        self._sessions.clear()
