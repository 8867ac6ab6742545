"""OpenAI-compatible chat completions over HTTP (vLLM, SGLang, Ollama, llama.cpp, Gemini's
compatibility endpoint): one request per query, images as base64 JPEG data URLs.

The API key is read from an environment variable at request time and sent only in the
Authorization header: it is not an attribute, not part of ``params()`` (hence never in a cache
key or a result file) and never in an error message. Errors map onto ``BackendError``: 429, 408
and 5xx are retryable (429's Retry-After is passed on), other 4xx are not; timeouts, refused or
dropped connections and unreadable bodies are retryable.

Servers differ in what they accept. ``extra_body`` is merged into every request (a server's own
fields: top_k, chat_template_kwargs, ...). A model that refuses ``max_tokens`` (OpenAI's
reasoning models want ``max_completion_tokens``) or any temperature but its default says so in
a 400 naming the parameter: the request is sent again with the fix (``max_completion_tokens``;
no temperature), and the backend keeps the fix for every later request. ``check_server`` asks,
before a run, whether the server can be used at all (``OpenAIBackend.check``).
"""
from __future__ import annotations

import asyncio
import base64
import dataclasses
import email.utils
import json
import os
import secrets
import socket
import time

import aiohttp

from ofjax.serving.query import BackendError, Query, ServiceUnusable

# The one-line request ``check`` sends: any chat model answers it, in a few tokens.
CHECK_PROMPT = "Reply with the single word OK."
CHECK_TOKENS = 16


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
      extra_body: fields merged into every request body, over the ones set here (part of the
        cache key, so never a secret).
    """

    base_url: str
    model: str
    api_key_env: str = "OPENAI_API_KEY"
    temperature: float = 0.0
    max_tokens: int = 512
    structured_output: bool = True
    timeout: float = 60.0
    extra_body: dict = dataclasses.field(default_factory=dict)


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


def request_body(cfg: OpenAIConfig, query: Query, sampling: dict) -> bytes:
    """The chat-completions JSON body for one query, as bytes: ``sampling`` (the token limit and
    temperature fields the server takes) and ``cfg.extra_body`` merged in.

    The images go in after encoding: base64 needs no JSON escaping, and letting ``json.dumps``
    scan a 100 kB string cost more CPU than the rest of the request."""
    marks = [f"@{secrets.token_hex(12)}@" for _ in query.images]  # no prompt holds these
    content = [{"type": "text", "text": query.prompt}]
    content += [{"type": "image_url", "image_url": {"url": m}} for m in marks]
    body = {"model": cfg.model, "messages": [{"role": "user", "content": content}], **sampling}
    if cfg.structured_output and query.schema is not None:
        body["response_format"] = {"type": "json_schema", "json_schema": {
            "name": f"{query.kind}_answer", "schema": query.schema}}
    text = json.dumps({**body, **cfg.extra_body}).encode()
    for mark, jpeg in zip(marks, query.images):
        text = text.replace(mark.encode(), b"data:image/jpeg;base64," + base64.b64encode(jpeg), 1)
    return text


def error_message(raw: bytes) -> str:
    """The server's error text from an error body (OpenAI's {"error": {"message": ...}}, vLLM's
    {"message": ...}, Ollama's {"error": "..."}, or the body itself), on one line, at most 300
    characters."""
    try:
        body = json.loads(raw)
        err = body.get("error", body) if isinstance(body, dict) else body
        text = ((err.get("message") or err.get("detail") or json.dumps(err))
                if isinstance(err, dict) else err)
    except ValueError:
        text = raw.decode("utf-8", "replace")
    return " ".join(str(text).split())[:300]


def refused_parameter(raw: bytes) -> str | None:
    """"max_tokens" or "temperature" when a 400 body says the model does not support that
    parameter (or that value of it), else None. OpenAI names it in ``error.param``; other
    servers only in the message."""
    try:
        err = json.loads(raw).get("error")
    except (ValueError, AttributeError):
        return None
    if isinstance(err, dict):
        param, code, message = err.get("param"), err.get("code"), str(err.get("message") or "")
    else:
        param, code, message = None, None, str(err or "")
    lower = message.lower()
    # "Unsupported parameter: 'max_tokens' ...", "'temperature' does not support 0 ...", but not
    # "max_tokens is too large ... supports at most 16384", which no renaming fixes
    refused = code in ("unsupported_parameter", "unsupported_value") or any(
        w in lower for w in ("unsupported", "not supported", "does not support"))
    for name in ("max_tokens", "temperature"):
        if refused and (param == name or f"'{name}'" in message or f"`{name}`" in message):
            return name
    return None


def _connection_cause(err: aiohttp.ClientError) -> str:
    """Why a connection failed, in words: "Connection refused", "cannot resolve host 'x'"."""
    os_error = getattr(err, "os_error", None)
    if isinstance(os_error, socket.gaierror):
        return f"cannot resolve host {err.host!r} ({os_error.strerror})"
    if isinstance(os_error, OSError) and os_error.errno:
        return os.strerror(os_error.errno)
    return f"{type(err).__name__}: {err}"


class OpenAIBackend:
    """``ofjax.serving.query.Backend`` over an OpenAI-compatible server (one request a query;
    the server batches continuously, so ``max_batch`` is 1 and the queue caps concurrency).

    aiohttp, not httpx: httpx's connection pool scans every connection for every request, which
    at 64 requests in flight cost ~30 ms of CPU a query here, more than the work itself.

    Attributes:
      adjustments: the fixes made for parameters the server refused, in words, in order.
    """

    name = "openai"
    max_batch = 1

    def __init__(self, cfg: OpenAIConfig):
        self.cfg = cfg
        self.model = cfg.model
        self._root = cfg.base_url.rstrip("/")
        self._url = self._root + "/chat/completions"
        self._sessions: dict = {}  # one session per event loop (sessions are loop-bound)
        # the fields sent for the token limit and temperature (None: not sent, the model's
        # default), changed for good by a server that refuses one (``_adapt``)
        self._token_field = "max_tokens"
        self._temperature = cfg.temperature
        self.adjustments: list[str] = []

    def params(self) -> dict:
        """The generation parameters that change answers: temperature (None once the model
        refused it and answers at its own default), max_tokens, structured output and any
        extra body fields (the name of the token-limit field changes no answer)."""
        out = {"temperature": self._temperature, "max_tokens": self.cfg.max_tokens,
               "structured_output": self.cfg.structured_output}
        if self.cfg.extra_body:
            out["extra_body"] = self.cfg.extra_body
        return out

    def _sampling(self, max_tokens: int) -> dict:
        out = {self._token_field: max_tokens}
        if self._temperature is not None:
            out["temperature"] = self._temperature
        return out

    def _adapt(self, name: str, sent: dict) -> bool:
        """Fixes the request for a parameter the server refused (``refused_parameter``);
        whether the refused request ``sent`` differs from what is sent now (then it is worth
        sending again: a concurrent request may have made the fix already)."""
        if name == "max_tokens" and "max_tokens" in sent:
            if self._token_field == "max_tokens":
                self._token_field = "max_completion_tokens"
                self.adjustments.append("the model refuses max_tokens: sending "
                                        "max_completion_tokens instead")
            return True
        if name == "temperature" and "temperature" in sent:
            if self._temperature is not None:
                self.adjustments.append(f"the model refuses temperature={self._temperature:g}:"
                                        f" sending none (it answers at its default)")
                self._temperature = None
            return True
        return False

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

    async def _send(self, session, method: str, url: str, data: bytes | None = None,
                    timeout: float | None = None) -> tuple[int, str | None, bytes]:
        """(status, Retry-After header, body) of one request; BackendError "timeout" or
        "connection" (retryable, the cause in words) when no response came."""
        headers = {"Content-Type": "application/json", **self._headers()}
        kwargs = {} if timeout is None else {"timeout": aiohttp.ClientTimeout(total=timeout)}
        try:
            async with session.request(method, url, headers=headers, data=data,
                                       **kwargs) as resp:
                return resp.status, resp.headers.get("Retry-After"), await resp.read()
        except (asyncio.TimeoutError, TimeoutError):
            limit = self.cfg.timeout if timeout is None else timeout
            raise BackendError("timeout", retryable=True,
                               detail=f"no answer within {limit:g} s") from None
        except aiohttp.ClientError as err:  # refused, reset, dropped mid-response
            raise BackendError("connection", retryable=True,
                               detail=_connection_cause(err)) from None

    async def _chat(self, session, query: Query, max_tokens: int) -> str:
        """The answer text of one query; sent again (at most once per parameter) with the
        fix when the server refuses a parameter."""
        for _ in range(3):
            sampling = self._sampling(max_tokens)
            status, retry_after, raw = await self._send(
                session, "POST", self._url, request_body(self.cfg, query, sampling))
            refused = refused_parameter(raw) if status == 400 else None
            if refused is None or not self._adapt(refused, sampling):
                break
        if status != 200:
            raise BackendError(f"http_{status}", retryable=status in (408, 429) or status >= 500,
                               retry_after=retry_after_seconds(retry_after),
                               detail=error_message(raw))
        try:
            text = json.loads(raw)["choices"][0]["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError):
            raise BackendError("bad_response", retryable=True,
                               detail=f"unreadable body of {len(raw)} bytes") from None
        if not isinstance(text, str):
            raise BackendError("bad_response", retryable=True, detail="content is not text")
        return text

    async def complete(self, queries: list[Query]) -> list[str]:
        if len(queries) != 1:
            raise ValueError(f"OpenAIBackend takes one query per call, got {len(queries)}")
        return [await self._chat(self._session(), queries[0], self.cfg.max_tokens)]

    async def check(self, timeout: float = 10.0) -> None:
        """Whether the server can answer this backend's queries, asked before any of them:
        GET {base_url}/models (within ``timeout`` s), then one short chat request (which also
        settles the parameters the model refuses, ``adjustments``).

        Raises ServiceUnusable, one line naming the URL and the cause, when the server cannot
        be reached (connection refused, host unknown, no answer to /models within
        ``timeout``), refuses the API key (401/403), does not serve the model (not in the
        /models list and the chat request fails, or a 404 naming the model), has no chat
        completions endpoint (another 404) or refuses the request otherwise (another 4xx).
        A server without /models is asked the chat request alone. A busy or failing server
        (429, 5xx, a slow answer) passes: the queue retries those."""
        async with aiohttp.ClientSession(
                timeout=aiohttp.ClientTimeout(total=self.cfg.timeout)) as session:
            try:
                status, _, raw = await self._send(session, "GET", self._root + "/models",
                                                  timeout=timeout)
            except BackendError as e:
                raise self._unusable(f"unreachable ({e.detail})") from None
            if status in (401, 403):
                raise self._unusable(self._key_refused(status, error_message(raw)))
            listed = _model_ids(raw) if status == 200 else None
            try:
                await self._chat(session, Query(CHECK_PROMPT, (), None, "check"), CHECK_TOKENS)
            except BackendError as e:
                cause = self._chat_failure(e, listed)
                if cause is not None:
                    raise self._unusable(cause) from None

    def _unusable(self, cause: str) -> ServiceUnusable:
        return ServiceUnusable(f"VLM server {self.cfg.base_url}: {cause}")

    def _key_refused(self, status: int, message: str) -> str:
        env = self.cfg.api_key_env
        if env and os.environ.get(env):
            return f"refused the API key in ${env} (HTTP {status}: {message})"
        return (f"wants an API key (HTTP {status}: {message}); put it in "
                f"${env or 'OPENAI_API_KEY'}")

    def _chat_failure(self, err: BackendError, listed: set | None) -> str | None:
        """What a failed check request says about the server, or None where it may answer
        later (429, 5xx, a timeout, an unreadable body) and the model is not known missing."""
        message = err.detail
        status = int(err.reason[5:]) if err.reason.startswith("http_") else None
        if listed is not None and self.model not in listed:  # and not served by an alias
            shown = ", ".join(sorted(listed)[:12]) + (", ..." if len(listed) > 12 else "")
            return (f"does not serve model {self.model!r} (it lists: {shown or 'none'}; a test "
                    f"request failed with {err.reason}{': ' + message if message else ''})")
        if err.reason == "connection":
            return f"unreachable ({message})"
        if status in (401, 403):
            return self._key_refused(status, message)
        if status == 404 and "model" in message.lower():
            return f"does not serve model {self.model!r} (HTTP 404: {message})"
        if status == 404:
            return (f"has no chat completions endpoint at {self._url} (HTTP 404: {message}); "
                    f"the URL is the OpenAI-compatible root, often ending in /v1")
        if not err.retryable:
            return f"refused a one-line test request (HTTP {status}: {message})"
        return None

    async def aclose(self) -> None:
        for session in self._sessions.values():
            await session.close()
        self._sessions.clear()


def _model_ids(raw: bytes) -> set | None:
    """The model ids of a /models body ({"data": [{"id": ...}, ...]}), or None if unreadable."""
    try:
        return {m["id"] for m in json.loads(raw)["data"]}
    except (ValueError, KeyError, TypeError):
        return None


def check_server(backend: OpenAIBackend, timeout: float = 10.0) -> list[str]:
    """``backend.check(timeout)`` from synchronous code (its own event loop, closed after);
    returns ``backend.adjustments``. Raises ServiceUnusable."""
    asyncio.run(backend.check(timeout))
    return backend.adjustments
