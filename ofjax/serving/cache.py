"""A content-addressed disk cache of VLM answers, shared across runs and safe to share.

The key hashes everything that decides an answer: the backend kind, model, generation
parameters, prompt set id and the query itself (kind, prompt, schema, image bytes). A rerun or a
prompt study therefore replays every query it has seen without calling the model.

Layout: ``root/ab/abcdef....json``, one file per key, holding the key, the answer text and the
text's sha256. Writers write a unique temporary file in the same folder and ``os.replace`` it
into place, which is atomic on POSIX: concurrent writers of one key each install a whole file
(same content, last one wins) and a reader never sees half of one. A file that does not parse,
names another key or fails its checksum is counted as corrupt, ignored and replaced on the next
write; it is never trusted.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import threading
from pathlib import Path

from ofjax.serving.query import Query

# 2: the key no longer holds the prompt-set id; an identical request under two prompt sets (a
# prompt study) is asked once
FORMAT = "ofjax-vlm-cache-2"


def cache_key(backend: str, model: str, params: dict, query: Query) -> str:
    """sha256 hex over the backend kind, model, params and ``query.digest()``: the whole
    request (prompt, schema, images), whichever prompt set it came from. The cache holds the
    raw answer text, which each set's parser reads for itself."""
    head = json.dumps({"format": FORMAT, "backend": backend, "model": model, "params": params},
                      sort_keys=True)
    return hashlib.sha256(head.encode() + b"\0" + query.digest().encode()).hexdigest()


def _text_sum(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


@dataclasses.dataclass
class CacheStats:
    hits: int = 0
    misses: int = 0
    corrupt: int = 0
    writes: int = 0


class AnswerCache:
    """Answers on disk under ``root``; ``get``/``put`` are thread-safe and process-safe."""

    def __init__(self, root):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.stats = CacheStats()
        self._lock = threading.Lock()  # guards the counters only

    def path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.json"

    def _count(self, field: str) -> None:
        with self._lock:
            setattr(self.stats, field, getattr(self.stats, field) + 1)

    def get(self, key: str) -> str | None:
        """The cached answer text, or None (missing or corrupt)."""
        try:
            raw = self.path(key).read_bytes()
        except FileNotFoundError:
            self._count("misses")
            return None
        try:
            entry = json.loads(raw)
            ok = (entry["format"] == FORMAT and entry["key"] == key
                  and entry["sha256"] == _text_sum(entry["text"]))
        except (ValueError, KeyError, TypeError):
            ok = False
        if not ok:
            self._count("corrupt")
            self._count("misses")
            return None
        self._count("hits")
        return entry["text"]

    def put(self, key: str, text: str) -> None:
        """Stores an answer atomically (a temporary file renamed over the entry)."""
        path = self.path(key)
        path.parent.mkdir(exist_ok=True)
        body = json.dumps({"format": FORMAT, "key": key, "text": text,
                           "sha256": _text_sum(text)}).encode()
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{key[:8]}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(body)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        self._count("writes")
