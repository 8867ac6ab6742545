"""A content-addressed store of VLM answers, shared across runs and processes, bounded in size.

The key hashes everything that decides an answer: the backend kind, model, generation
parameters and the query itself (kind, prompt, schema, image bytes). A rerun or a prompt study
therefore replays every query it has seen without calling the model.

Layout: one SQLite database, ``root/answers.sqlite3``, in WAL mode (readers never wait for the
writer), one row per key holding the answer text, the text's sha256, its size and when it was
last used. A 2,000-episode run asks about 10^5 questions: one file, not 10^5 of them. Every
write is one transaction, so a writer killed at any point leaves the store readable with or
without its last answer; processes side by side take SQLite's lock in turn (each waits up to
``BUSY_TIMEOUT`` s). The answers' bytes (key + text) are bounded by ``max_bytes``: a write
beyond the bound evicts the least recently used answers (written or read) first. The database
file itself is somewhat larger (pages, the index), and does not shrink: freed pages are reused.
WAL needs a local file system (not NFS).

A row whose text fails its checksum is counted as corrupt, ignored and replaced on the next
write; it is never trusted. The one-file-per-answer store of earlier versions
(``root/ab/abcdef....json``) is still read: an answer found there on a miss is copied into the
database.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import sqlite3
import threading
from pathlib import Path

from ofjax.serving.query import Query, ServiceUnusable

# 2: the key no longer holds the prompt-set id; an identical request under two prompt sets (a
# prompt study) is asked once
FORMAT = "ofjax-vlm-cache-2"
DEFAULT_MAX_BYTES = 2 ** 30
BUSY_TIMEOUT = 60.0  # s a process waits for another's write transaction
FILE = "answers.sqlite3"
TOUCH_BATCH = 256  # hits whose use is written in one transaction
_SCHEMA = """
CREATE TABLE IF NOT EXISTS answers (key TEXT PRIMARY KEY, text TEXT NOT NULL,
                                    sha256 TEXT NOT NULL, size INTEGER NOT NULL,
                                    used INTEGER NOT NULL);
CREATE INDEX IF NOT EXISTS answers_used ON answers (used);
CREATE TABLE IF NOT EXISTS meta (name TEXT PRIMARY KEY, value);
INSERT OR IGNORE INTO meta VALUES ('bytes', 0);
"""
# The store's clock: one more than the latest use, so the order of uses is exact whatever the
# processes' clocks say.
_NEXT_USE = "(SELECT COALESCE(MAX(used), 0) + 1 FROM answers)"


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
    evictions: int = 0


class AnswerCache:
    """Answers in ``root/answers.sqlite3``; ``get``/``put`` are thread-safe and process-safe.

    Args:
      root: the cache folder (made if missing).
      max_bytes: bound on the stored answers' bytes (key + UTF-8 text); least recently used
        answers are evicted past it.

    Raises ServiceUnusable (one line, naming the file) when the file is not a SQLite store.
    """

    def __init__(self, root, max_bytes: int = DEFAULT_MAX_BYTES):
        if max_bytes <= 0:
            raise ValueError(f"max_bytes must be positive, got {max_bytes}")
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.file = self.root / FILE
        self.max_bytes = max_bytes
        self.stats = CacheStats()
        # One connection for the threads of this process (the caller's submits, the queue's
        # event loop), used under the lock; autocommit, transactions opened explicitly.
        self._lock = threading.Lock()
        self._touched: list[str] = []  # keys read since the last write, oldest first
        try:
            self._db = sqlite3.connect(self.file, timeout=BUSY_TIMEOUT, isolation_level=None,
                                       check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            # a crashed process loses no committed answer (a power cut may lose the last few)
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as e:
            raise ServiceUnusable(f"VLM answer cache {self.file} is not a readable SQLite "
                                  f"store ({e}); move it away or choose another cache "
                                  f"folder") from None
        # the old layout's folders ab/ (two hex digits): looked into on a miss only if present
        self._legacy = any(p.is_dir() and len(p.name) == 2 for p in self.root.iterdir())

    def _count(self, field: str, n: int = 1) -> None:
        setattr(self.stats, field, getattr(self.stats, field) + n)

    def get(self, key: str) -> str | None:
        """The cached answer text, or None (missing or corrupt); a hit marks it used."""
        with self._lock:
            row = self._db.execute("SELECT text, sha256 FROM answers WHERE key = ?",
                                   (key,)).fetchone()
            if row is not None and row[1] == _text_sum(row[0]):
                self._count("hits")
                self._touched.append(key)
                if len(self._touched) >= TOUCH_BATCH:
                    self._write(self._touch)
                return row[0]
            if row is not None:
                self._count("corrupt")
        text = self._legacy_get(key) if row is None and self._legacy else None
        if text is None:
            with self._lock:
                self._count("misses")
            return None
        self.put(key, text)
        with self._lock:
            self._count("hits")
        return text

    def _legacy_get(self, key: str) -> str | None:
        """The answer of ``key`` in the one-file-per-answer layout, if there and whole."""
        try:
            entry = json.loads((self.root / key[:2] / f"{key}.json").read_bytes())
            ok = (entry["format"] == FORMAT and entry["key"] == key
                  and entry["sha256"] == _text_sum(entry["text"]))
        except (OSError, ValueError, KeyError, TypeError):
            return None
        return entry["text"] if ok else None

    def put(self, key: str, text: str) -> None:
        """Stores an answer (replacing any under ``key``) and evicts the least recently used
        answers past the bound, in one transaction. An answer larger than the whole bound is
        not stored."""
        size = len(key) + len(text.encode())
        if size > self.max_bytes:
            return
        with self._lock:
            evicted = self._write(self._touch, lambda db: self._insert(db, key, text, size))
            self._count("writes")
            self._count("evictions", evicted)

    def _write(self, *steps) -> int:
        """Runs ``steps`` (functions of the connection) in one write transaction; returns the
        last one's result. Under the lock."""
        db = self._db
        db.execute("BEGIN IMMEDIATE")  # the write lock from here on: the byte count stays exact
        try:
            for step in steps:
                out = step(db)
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            raise
        return out

    def _touch(self, db) -> None:
        """Marks the answers read since the last write as used, in the order they were read.
        Hits are written in batches (each write transaction costs ~0.1 ms), so the order of
        use is exact up to the hits not written yet."""
        for key in self._touched:
            db.execute(f"UPDATE answers SET used = {_NEXT_USE} WHERE key = ?", (key,))
        self._touched.clear()

    def _insert(self, db, key: str, text: str, size: int) -> int:
        """Inserts or replaces one answer as the most recently used, evicts past the bound;
        returns how many answers it evicted."""
        old = db.execute("SELECT size FROM answers WHERE key = ?", (key,)).fetchone()
        db.execute(f"INSERT OR REPLACE INTO answers VALUES (?, ?, ?, ?, {_NEXT_USE})",
                   (key, text, _text_sum(text), size))
        total = (db.execute("SELECT value FROM meta WHERE name = 'bytes'").fetchone()[0]
                 + size - (old[0] if old else 0))
        evicted = 0
        while total > self.max_bytes:  # the new answer is the last in line: it stays
            k, s = db.execute("SELECT key, size FROM answers ORDER BY used LIMIT 1").fetchone()
            db.execute("DELETE FROM answers WHERE key = ?", (k,))
            total -= s
            evicted += 1
        db.execute("UPDATE meta SET value = ? WHERE name = 'bytes'", (total,))
        return evicted

    def close(self) -> None:
        """Writes the pending marks of use and closes the store."""
        with self._lock:
            if self._touched:
                self._write(self._touch)
            self._db.close()
