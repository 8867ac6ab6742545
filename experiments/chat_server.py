"""A real HTTP server that speaks OpenAI chat completions, with fixed capacity and injected faults.

For tests and benchmarks of the VLM queue (and for dry runs of the whole loop without a model):
``python -m experiments.chat_server --capacity 64 --latency 0.3`` serves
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
"""
from __future__ import annotations

import argparse
import asyncio
import base64
import collections
import hashlib
import json
import re
import threading
import time

from aiohttp import web

from ofjax.serving.loop_thread import LoopThread

FAULTS = ("429", "500", "503", "timeout", "drop", "malformed", "truncated", "wrong_labels",
          "out_of_range")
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
      port: 0 picks a free port.
    """

    def __init__(self, capacity: int = 64, latency: float = 0.0, faults: dict | None = None,
                 retry_after: float = 0.05, hang: float = 5.0, api_key: str | None = None,
                 port: int = 0):
        unknown = set(faults or {}) - set(FAULTS)
        if unknown:
            raise ValueError(f"unknown faults {sorted(unknown)}; known: {FAULTS}")
        self.capacity, self.latency, self.faults = capacity, latency, dict(faults or {})
        self.retry_after, self.hang, self.api_key = retry_after, hang, api_key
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

    async def _handle(self, request):
        raw = await request.read()
        if self.api_key is not None and \
                request.headers.get("Authorization") != f"Bearer {self.api_key}":
            return web.json_response({"error": "bad key"}, status=401)
        try:
            body = json.loads(raw)
            parts = request_parts(body)
        except (ValueError, KeyError, IndexError, TypeError, AttributeError):
            return web.json_response({"error": "bad request"}, status=400)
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
    args = p.parse_args(argv)
    faults = {k: float(v) for k, v in (f.split("=", 1) for f in args.fault)}
    server = ChatServer(capacity=args.capacity, latency=args.latency, faults=faults,
                        port=args.port)
    print(f"listening on {server.url}", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        server.close()


if __name__ == "__main__":
    main()
