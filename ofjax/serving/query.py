"""What travels between the method and a VLM backend: a query, a backend's interface, its errors.

A ``Query`` is one chat turn: a prompt, JPEG images (the marked keyframe, then any history
keyframes of the history-augmented variant) and, where the backend supports
structured output, the JSON schema the answer must follow. A backend turns a list of queries
into a list of answer texts (``Backend.complete``); it raises ``BackendError`` for a failed call
and says whether the call may be retried (429, 5xx, timeouts, dropped connections) or not.
Parsing the text is the caller's business (``ofjax.answers``), so a backend never guesses.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Protocol


@dataclasses.dataclass(frozen=True)
class Query:
    """One question about one image (plus history images).

    Attributes:
      prompt: the full prompt text (a filled template of a prompt set).
      images: JPEG bytes of the (marked) keyframe, then of history keyframes, oldest first.
      schema: JSON schema of the expected answer (sent as structured output where supported),
        or None.
      kind: "frontier" or "presence" (for metrics and the simulated backends).
    """

    prompt: str
    images: tuple[bytes, ...]
    schema: dict | None = None
    kind: str = "frontier"

    def digest(self) -> str:
        """sha256 hex of the kind, prompt, schema and image bytes (the query's part of a cache
        key); every part is length-prefixed, so no two different queries share a stream."""
        h = hashlib.sha256()
        schema = json.dumps(self.schema, sort_keys=True).encode()
        for part in (self.kind.encode(), self.prompt.encode(), schema, *self.images):
            h.update(len(part).to_bytes(8, "little"))
            h.update(part)
        return h.hexdigest()


class BackendError(Exception):
    """A failed backend call.

    Attributes:
      reason: short machine-readable cause ("http_429", "http_500", "timeout", "connection",
        "bad_response", ...).
      retryable: whether the same call may succeed later.
      retry_after: seconds the server asked to wait (Retry-After), or None.
      detail: the cause in words ("Connection refused", the server's error message), or "".
    """

    def __init__(self, reason: str, retryable: bool, retry_after: float | None = None,
                 detail: str = ""):
        super().__init__(f"{reason}{': ' + detail if detail else ''}")
        self.reason, self.retryable, self.retry_after = reason, retryable, retry_after
        self.detail = detail


class ServiceUnusable(ValueError):
    """The VLM service cannot be used as configured (a server that cannot be reached, does not
    serve the model or refuses the key; a cache file that is not a store): one line naming
    what and why, to be shown as it is (a ValueError: bad input, as a command sees it)."""


class Backend(Protocol):
    """A VLM behind one interface.

    Attributes:
      name: backend kind ("openai", "hf", "sim").
      model: model name or path.
      max_batch: most queries one ``complete`` call takes (1 for HTTP servers, which batch on
        their side; > 1 for a local model that generates a batch at once).
    """

    name: str
    model: str
    max_batch: int

    def params(self) -> dict:
        """Generation parameters that change answers (temperature, max tokens, ...): part of the
        cache key. Never secrets."""

    async def complete(self, queries: list[Query]) -> list[str]:
        """Answer texts, one per query, in order; raises BackendError."""
