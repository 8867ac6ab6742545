"""A real HTTP server that speaks OpenAI chat completions, with fixed capacity and injected faults.

For tests and benchmarks of the VLM queue (and for dry runs of the whole loop without a model):
``python -m experiments.bench.chat_server --capacity 64 --latency 0.3`` serves
``http://127.0.0.1:PORT/v1/chat/completions`` on loopback.

Answers are deterministic functions of the request: a frontier query (one whose prompt or
``response_format`` schema names labels) gets, per label, a probability derived from a hash of
the images and the label (``expected_frontier_answer``); any other query gets a presence answer.
So a test can check every answer the server gave.

Capacity: at most ``capacity`` requests are served at once, each for ``latency`` s; more wait
their turn, as on a real server, so throughput is capped at capacity / latency.

Faults: ``faults`` maps a fault name to its probability per request. Which fault (if any) hits a
request is decided by a hash of (request body, how many times this body has been seen), so a
run is reproducible whatever the order in which concurrent requests arrive:
  429 (with Retry-After), 500, 503, timeout (no answer for ``hang`` s), drop (connection closed
  without a response), malformed (a body that is not JSON), truncated (a JSON answer cut short),
  wrong_labels (other labels than asked), out_of_range (probabilities outside [0, 1]).

A real server's refusals, as OpenAI words them: a request without the right API key gets 401;
with ``models`` given, ``GET /v1/models`` lists them and a request naming another model gets 404
(``model_not_found``); ``refuse`` names parameters the "model" rejects with a 400, as OpenAI's
reasoning models do: "max_tokens" (it wants max_completion_tokens) and "temperature" (any
value but the default, 1).
"""
from __future__ import annotations

import argparse
import asyncio
import base64
import collections
import contextlib
import hashlib
import json
import re
import socket
import threading
import time

from aiohttp import web

from ofjax.serving.loop_thread import LoopThread

FAULTS = ("429", "500", "503", "timeout", "drop", "malformed", "truncated", "wrong_labels",
          "out_of_range")
REFUSABLE = ("max_tokens", "temperature")
_LABELS = re.compile(r"labeled frontiers ([A-Z](?:\s*,\s*[A-Z])*)")


def _unit(*parts: bytes) -> float:
    """A deterministic number in [0, 1) from bytes."""
    h = hashlib.sha256(b"\0".join(parts)).digest()
    return int.from_bytes(h[:8], "little") / 2.0 ** 64


def request_parts(body: dict) -> tuple[str, list[bytes], list[str] | None]:
    """(prompt text, decoded images, labels asked or None) of a chat-completions body."""
    content = body["messages"][-1]["content"]
    if isinstance(content, str):
        content = [{"type": "text", "text": content}]
    text = " ".join(p.get("text", "") for p in content if p.get("type") == "text")
    images = [base64.b64decode(p["image_url"]["url"].split(",", 1)[1])
              for p in content if p.get("type") == "image_url"]
    schema = (body.get("response_format") or {}).get("json_schema", {}).get("schema", {})
    labels = schema.get("required") if "probability" not in schema.get("properties", {}) else None
    if labels is None:
        m = _LABELS.search(text)
        labels = re.findall(r"[A-Z]", m.group(1)) if m else None
    return text, images, labels


def _image_digest(images: list[bytes]) -> bytes:
    return hashlib.sha256(b"".join(images)).digest()  # hashed once, however many labels


def expected_frontier_answer(images: list[bytes], labels) -> dict:
    """{label: probability} the server answers for these images and labels (3 decimals)."""
    img = _image_digest(images)
    return {lab: round(_unit(img, lab.encode()), 3) for lab in labels}


def expected_presence(images: list[bytes]) -> float:
    return round(_unit(_image_digest(images), b"presence"), 3)


def answer_text(parts, fault: str | None) -> str:
    """The model's reply text for a request's ``request_parts`` (with a content fault applied,
    if any)."""
    _, images, labels = parts
    if labels is None:
        p = expected_presence(images)
        p = p + 1.5 if fault == "out_of_range" else p
        text = json.dumps([{"probability": p, "reason": "simulated"}])
    else:
        probs = expected_frontier_answer(images, labels)
        if fault == "wrong_labels":
            probs = {chr(ord("Z") - i): p for i, p in enumerate(probs.values())}
        if fault == "out_of_range":
            probs = {k: (p + 1.2 if i % 2 else -p - 0.1) for i, (k, p) in enumerate(probs.items())}
        text = json.dumps({k: {"probability": p, "reason": "simulated"} for k, p in probs.items()})
    return text[: max(1, len(text) // 2)] if fault == "truncated" else text


@contextlib.contextmanager
def closed_port_url():
    """An OpenAI-style base URL on a loopback port that nothing listens on: a dead server, for
    tests of what a run does when it cannot connect. The port stays bound (without listening:
    a connection is refused) until the block ends, so that no server started meanwhile, in
    this process or beside it, is given it."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        yield f"http://127.0.0.1:{sock.getsockname()[1]}/v1"


def _error(status: int, message: str, code: str, param: str | None = None):
    """An error response in OpenAI's shape."""
    return web.json_response({"error": {"message": message, "type": "invalid_request_error",
                                        "param": param, "code": code}}, status=status)


class ChatServer:
    """The server (aiohttp, on its own event loop in a background thread); use as a context
    manager or call ``close``. One event loop serves every connection, so thousands of
    requests in flight cost no threads and the latency each one sees is the configured one.

    Args:
      capacity: requests served at once.  latency: s per request.
      faults: {fault name: probability per request}; may be changed while serving.
      retry_after: the Retry-After value sent with 429s (s).
      hang: s a "timeout" fault holds the request before dropping it unanswered.
      api_key: if set, requests without "Authorization: Bearer <api_key>" get 401.
      models: model names served, listed by GET /models; a request for another gets 404.
        None: any name is served and there is no /models (as on some servers).
      list_models: serve GET /models (with ``models``).
      refuse: parameters of ``REFUSABLE`` answered with a 400 naming them.
      port: 0 picks a free port.

    Attributes (besides the arguments): ``seen``, ``log`` (time, body digest, fault) of
    requests served, ``refused`` (parameter -> 400s sent), ``fields`` (each chat request's
    body less its messages and response format, in arrival order).
    """

    def __init__(self, capacity: int = 64, latency: float = 0.0, faults: dict | None = None,
                 retry_after: float = 0.05, hang: float = 5.0, api_key: str | None = None,
                 models: tuple | None = None, list_models: bool = True, refuse: tuple = (),
                 port: int = 0):
        unknown = set(faults or {}) - set(FAULTS)
        if unknown:
            raise ValueError(f"unknown faults {sorted(unknown)}; known: {FAULTS}")
        if set(refuse) - set(REFUSABLE):
            raise ValueError(f"refuse takes parameters of {REFUSABLE}, got {refuse}")
        self.capacity, self.latency, self.faults = capacity, latency, dict(faults or {})
        self.retry_after, self.hang, self.api_key = retry_after, hang, api_key
        self.models, self.list_models, self.refuse = models, list_models, tuple(refuse)
        self.refused = collections.Counter()
        self.fields: list[dict] = []
        self.seen = collections.Counter()  # request body digest -> times seen
        self.log: list[tuple[float, str, str | None]] = []  # (time, body digest, fault)
        self.active = self.max_active = 0
        self.images_per_request = collections.Counter()
        self._io = LoopThread("chat-server")
        port = self._io.run(self._start(port))
        self.url = f"http://127.0.0.1:{port}/v1"

    async def _start(self, port: int) -> int:
        self._slots = asyncio.Semaphore(self.capacity)
        app = web.Application(client_max_size=64 * 2 ** 20)
        app.router.add_post("/v1/chat/completions", self._handle)
        app.router.add_post("/chat/completions", self._handle)
        if self.models is not None and self.list_models:
            app.router.add_get("/v1/models", self._list_models)
        self._runner = web.AppRunner(app, access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, "127.0.0.1", port, backlog=1024)
        await site.start()
        return site._server.sockets[0].getsockname()[1]

    def _fault(self, digest: str) -> str | None:
        n = self.seen[digest]
        self.seen[digest] += 1
        u = _unit(digest.encode(), str(n).encode())
        for name in FAULTS:  # cumulative probabilities in a fixed order
            u -= self.faults.get(name, 0.0)
            if u < 0:
                return name
        return None

    def _key_refused(self, request):
        """A 401 response unless the request carries the API key (or none is wanted)."""
        if self.api_key is None or \
                request.headers.get("Authorization") == f"Bearer {self.api_key}":
            return None
        return _error(401, "Incorrect API key provided.", "invalid_api_key")

    async def _list_models(self, request):
        return self._key_refused(request) or web.json_response(
            {"object": "list", "data": [{"id": m, "object": "model", "owned_by": "ofjax"}
                                        for m in self.models]})

    def _refusal(self, body: dict):
        """The 400 or 404 a real server sends for this body's model or parameters, or None."""
        if self.models is not None and body.get("model") not in self.models:
            return _error(404, f"The model `{body.get('model')}` does not exist.",
                          "model_not_found", "model")
        if "max_tokens" in self.refuse and "max_tokens" in body:
            self.refused["max_tokens"] += 1
            return _error(400, "Unsupported parameter: 'max_tokens' is not supported with this "
                               "model. Use 'max_completion_tokens' instead.",
                          "unsupported_parameter", "max_tokens")
        if "temperature" in self.refuse and body.get("temperature", 1) != 1:
            self.refused["temperature"] += 1
            return _error(400, f"Unsupported value: 'temperature' does not support "
                               f"{body['temperature']} with this model. Only the default (1) "
                               f"value is supported.", "unsupported_value", "temperature")
        return None

    async def _handle(self, request):
        raw = await request.read()
        refused = self._key_refused(request)
        if refused is not None:
            return refused
        try:
            body = json.loads(raw)
            parts = request_parts(body)
        except (ValueError, KeyError, IndexError, TypeError, AttributeError):
            return web.json_response({"error": "bad request"}, status=400)
        self.fields.append({k: v for k, v in body.items()
                            if k not in ("messages", "response_format")})
        refused = self._refusal(body)
        if refused is not None:
            return refused
        digest = hashlib.sha256(raw).hexdigest()
        fault = self._fault(digest)
        self.images_per_request[len(parts[1])] += 1
        async with self._slots:
            self.active += 1
            self.max_active = max(self.max_active, self.active)
            self.log.append((time.monotonic(), digest, fault))
            try:
                await asyncio.sleep(self.hang if fault == "timeout" else self.latency)
                return self._respond(request, body, parts, fault)
            finally:
                self.active -= 1

    def _respond(self, request, body: dict, parts, fault: str | None):
        if fault in ("drop", "timeout"):
            request.transport.close()  # the client sees the connection die unanswered
            raise web.HTTPInternalServerError()  # never sent: the transport is gone
        if fault in ("429", "500", "503"):
            headers = {"Retry-After": f"{self.retry_after:g}"} if fault == "429" else None
            return web.json_response({"error": "injected"}, status=int(fault), headers=headers)
        if fault == "malformed":
            return web.Response(body=b'{"choices": [{"message": {"content": "ok"',
                                content_type="application/json")
        reply = {"id": "sim", "object": "chat.completion", "model": body.get("model", ""),
                 "choices": [{"index": 0, "finish_reason": "stop", "message": {
                     "role": "assistant", "content": answer_text(parts, fault)}}]}
        return web.json_response(reply)

    def close(self) -> None:
        self._io.run(self._runner.cleanup())
        self._io.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--capacity", type=int, default=64)
    p.add_argument("--latency", type=float, default=0.3, help="s per request")
    p.add_argument("--fault", action="append", default=[], metavar="NAME=P",
                   help=f"inject a fault with probability P per request; names: {FAULTS}")
    p.add_argument("--model", action="append", default=None,
                   help="a model name to serve and list at /v1/models (repeatable; default: "
                        "any name, no /v1/models)")
    p.add_argument("--api-key", default=None, help="refuse requests without this key (401)")
    p.add_argument("--refuse", action="append", default=[], choices=REFUSABLE,
                   help="a parameter the model refuses with a 400, as OpenAI's reasoning "
                        "models do (repeatable)")
    args = p.parse_args(argv)
    faults = {k: float(v) for k, v in (f.split("=", 1) for f in args.fault)}
    server = ChatServer(capacity=args.capacity, latency=args.latency, faults=faults,
                        api_key=args.api_key, models=args.model, refuse=args.refuse,
                        port=args.port)
    print(f"listening on {server.url}", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        server.close()


if __name__ == "__main__":
    main()
