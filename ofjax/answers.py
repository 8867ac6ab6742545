"""Reading VLM answers: JSON schemas for structured output, and a parser that never raises.

A backend that supports structured output gets the schema of the query (``frontier_schema``,
``presence_schema``); the others answer free text. Replies from small or chatty models come
wrapped in code fences or prose, as the paper's ``{"A": [0.3, "reason"]}``, the schema's
``{"A": {"probability": 0.3, "reason": ".."}}``, a one-dict list, a list of
``{"label": "A", "probability": 0.3}`` records, with single quotes, trailing or missing commas,
unquoted keys, doubled braces copied from the prompt, percentages, cut off mid-way, or as
``A: 0.3`` lines. The parser reads all of these:

  1. Repair: every JSON-like value in the text is read by a tolerant reader that accepts the
     near-JSON above and closes whatever brackets are still open where the text ends (a
     truncated answer yields what it holds). Scalars stay text and are read as numbers later.
  2. Validation: a label's probability is the first number in its value (or under a
     "probability" key); percentages are divided by 100; NaN and infinities are rejected;
     finite numbers are clamped to [0, 1]. Keys are matched to the labels asked for,
     case-insensitively, ignoring prefixes such as "Frontier "; other keys are ignored. Within
     one object the last of duplicate keys wins, as in JSON; where a label occurs in several
     objects, the last readable value wins (so an answer after an echoed format example counts).
  3. Defaults: a label with no readable value gets UNSEEN_PROB = 0.5 (the paper: "Unseen labels
     should have a probability of 0.5") and is listed in ``missing``; an answer with no
     readable label at all is a failure (``ok`` False) and keeps its error and raw text, so
     callers can count and inspect failures. A garbled presence answer reads as absent (0.0),
     so that it never ends an episode.
"""
from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Sequence

UNSEEN_PROB = 0.5  # probability of a label the VLM leaves out
_PROB_KEYS = ("probability", "prob", "p", "score", "value", "likelihood", "confidence")
_RECORD_KEYS = ("label", "frontier", "marker", "mark", "id", "name")
_MAX_DEPTH = 6  # nesting searched for answers; deeper structure is junk, not an answer
_FENCE = re.compile(r"```[A-Za-z0-9_-]*")
_OPENER = re.compile(r"[\[{]")
_SPACE = re.compile(r"\s*")
_BARE = re.compile(r"[^{}\[\]():,=\"'\r\n]+")  # an unquoted word, number or phrase
_CLOSES_STRING = frozenset(",:=]})")
# A number and an optional percent sign. Patterns built from it never put two unbounded runs
# of spaces side by side, which would backtrack quadratically on long answers.
_NUMBER = r"([-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?)\s*(%?)"
_PROB_TEXT = re.compile(_NUMBER)
_LABEL_PREFIX = re.compile(r"^(?:FRONTIER|LABEL|MARKER|MARK|REGION)[\s_#-]+")
_ESCAPES = {"n": "\n", "t": "\t", "r": "\r", "b": "\b", "f": "\f"}


@dataclasses.dataclass(frozen=True)
class FrontierAnswer:
    """A parsed frontier-probability answer.

    Attributes:
      probs: label -> probability in [0, 1], for every label asked about, in the order asked.
      ok: False when no label could be read (a parse failure).
      missing: labels that got UNSEEN_PROB because the answer had no readable value for them.
      error: why the parse failed (None when ok).
      text: the raw answer.
    """

    probs: dict[str, float]
    ok: bool
    missing: tuple[str, ...]
    error: str | None
    text: str


@dataclasses.dataclass(frozen=True)
class PresenceAnswer:
    """A parsed target-presence answer: prob in [0, 1] (0.0 when unreadable), ok False on a
    parse failure, error why (None when ok), text the raw answer."""

    prob: float
    ok: bool
    error: str | None
    text: str


def _check_labels(labels) -> list[str]:
    """The labels as a list; ValueError unless they are distinct (ignoring case) non-empty
    strings."""
    labels = list(labels)
    if not all(isinstance(label, str) and label.strip() for label in labels):
        raise ValueError(f"labels must be non-empty strings, got {labels!r}")
    if len({label.upper() for label in labels}) != len(labels):
        raise ValueError(f"labels must be distinct (ignoring case), got {labels!r}")
    return labels


def _prob_schema() -> dict:
    return {"type": "number", "minimum": 0.0, "maximum": 1.0}


def frontier_schema(labels: Sequence[str]) -> dict:
    """JSON schema of a frontier answer: one required property per label, each an object
    {"probability": number in [0, 1] (required), "reason": string}."""
    labels = _check_labels(labels)
    entry = {"type": "object",
             "properties": {"probability": _prob_schema(), "reason": {"type": "string"}},
             "required": ["probability"], "additionalProperties": False}
    return {"type": "object", "properties": {label: entry for label in labels},
            "required": labels, "additionalProperties": False}


def presence_schema() -> dict:
    """JSON schema of a presence answer: {"probability": number in [0, 1], "reason": string}."""
    return {"type": "object",
            "properties": {"probability": _prob_schema(), "reason": {"type": "string"}},
            "required": ["probability"], "additionalProperties": False}


# --- Repair: a tolerant reader of near-JSON --------------------------------------------------

_NOTHING = object()


class _Object:
    """An object being read: its members, a key awaiting its value, a value awaiting a colon."""

    def __init__(self):
        self.value, self.key, self.pending = {}, _NOTHING, _NOTHING

    def add(self, item) -> None:
        if self.key is not _NOTHING:
            self.value[self.key] = item
            self.key = _NOTHING
        elif self.pending is _NOTHING:
            self.pending = item
        # else: two values with no colon or comma between them; the second is junk.

    def colon(self) -> None:
        if isinstance(self.pending, str):
            self.key = self.pending
        self.pending = _NOTHING

    def comma(self) -> None:
        # A bare object member is the inner object of doubled braces copied from the prompt.
        if isinstance(self.pending, dict):
            self.value.update(self.pending)
        self.key = self.pending = _NOTHING

    def close(self) -> dict:
        self.comma()
        return self.value


class _Array:
    """A list (or tuple) being read."""

    def __init__(self):
        self.value = []

    def add(self, item) -> None:
        self.value.append(item)

    def colon(self) -> None:
        pass

    def comma(self) -> None:
        pass

    def close(self) -> list:
        return self.value


def _string_end(text: str, i: int) -> int:
    """Index of the quote closing the string opened at text[i], or len(text) if the text ends
    first. An unescaped quote closes the string only when followed (after spaces) by a
    delimiter or the end, so apostrophes in single-quoted strings and stray quotes in reasons
    do not end it early; in valid JSON every closing quote is so followed."""
    quote, j, n = text[i], i + 1, len(text)
    while True:
        k = text.find(quote, j)
        if k < 0:
            return n
        slashes = k - j - len(text[j:k].rstrip("\\")) if text[k - 1] == "\\" else 0
        after = _SPACE.match(text, k + 1).end()
        if slashes % 2 == 0 and (after == n or text[after] in _CLOSES_STRING):
            return k
        j = k + 1


def _unescape(raw: str) -> str:
    return re.sub(r"\\(.)", lambda m: _ESCAPES.get(m.group(1), m.group(1)), raw)


def _read(text: str, i: int):
    """(value, end): the JSON-like value whose opening bracket is text[i], read tolerantly
    (module docstring), and the index just after it. Iterative, so deep nesting cannot
    overflow the stack; scalars are kept as stripped text."""
    stack, n = [], len(text)
    while i < n:
        c = text[i]
        if c.isspace():
            i += 1
        elif c in "{[(":
            stack.append(_Object() if c == "{" else _Array())
            i += 1
        elif c in "}])":
            i += 1
            done = stack.pop().close()
            if not stack:
                return done, i
            stack[-1].add(done)
        elif c in ":=":
            stack[-1].colon()
            i += 1
        elif c == ",":
            stack[-1].comma()
            i += 1
        elif c in "\"'":
            end = _string_end(text, i)
            stack[-1].add(_unescape(text[i + 1:end]))
            i = end + 1
        else:
            m = _BARE.match(text, i)
            stack[-1].add(m.group().strip())
            i = m.end()
    # The text ended inside the value: close what is still open.
    while len(stack) > 1:
        done = stack.pop().close()
        stack[-1].add(done)
    return stack[0].close(), n


def _values(text: str) -> list:
    """Every top-level JSON-like value (dict or list) in the text, in order."""
    text = _FENCE.sub("", text)
    found, i = [], 0
    while (m := _OPENER.search(text, i)) is not None:
        value, i = _read(text, m.start())
        found.append(value)
    return found


# --- Validation ------------------------------------------------------------------------------

def _number(text: str):
    """A probability in [0, 1] from "0.3", "30%" or "3e-1"; None for other text, NaN or
    infinities (out-of-range finite numbers are clamped)."""
    m = _PROB_TEXT.fullmatch(text.strip())
    if not m:
        return None
    p = float(m.group(1)) / (100.0 if m.group(2) else 1.0)
    return min(1.0, max(0.0, p)) if math.isfinite(p) else None


def _as_prob(value, depth: int = 0):
    """The probability in a label's value: a number, [p, reason], {"probability": p}; None when
    there is none."""
    if depth > _MAX_DEPTH:
        return None
    if isinstance(value, str):
        return _number(value)
    if isinstance(value, dict):
        lowered = {k.strip().lower(): v for k, v in value.items()}
        for key in _PROB_KEYS:
            if key in lowered:
                return _as_prob(lowered[key], depth + 1)
        return None
    for item in value:
        p = _as_prob(item, depth + 1)
        if p is not None:
            return p
    return None


def _label_key(key: str) -> str:
    """Upper-case label a key stands for: "Frontier A" -> "A", " 'b' " -> "B"."""
    key = key.strip().strip("\"'`*_ ").upper()
    return _LABEL_PREFIX.sub("", key).strip()


def _record_label(d: dict, wanted: dict):
    """The label of a {"label": "A", "probability": 0.3} record, or None."""
    for k, v in d.items():
        if k.strip().lower() in _RECORD_KEYS and isinstance(v, str):
            return wanted.get(_label_key(v))
    return None


def _collect(value, wanted: dict, found: dict, depth: int = 0) -> None:
    """Adds label -> probability for every readable label in value to found (document order,
    later values override)."""
    if depth > _MAX_DEPTH or isinstance(value, str):
        return
    if isinstance(value, list):
        for item in value:
            _collect(item, wanted, found, depth + 1)
        return
    record = _record_label(value, wanted)
    if record is not None:
        p = _as_prob(value)
        if p is not None:
            found[record] = p
        return
    for key, item in value.items():
        label = wanted.get(_label_key(key))
        if label is None:
            _collect(item, wanted, found, depth + 1)
            continue
        p = _as_prob(item)
        if p is not None:
            found[label] = p


def _from_lines(text: str, wanted: dict) -> dict:
    """label -> probability from lines such as "A: 0.3", "**B** = 20%", "Frontier C: [0.1"."""
    alternatives = "|".join(re.escape(k) for k in sorted(wanted, key=len, reverse=True))
    pattern = (r"(?<![A-Za-z0-9])(?:(?:frontier|label|marker)\s*)?(" + alternatives +
               r")(?![A-Za-z0-9])[\"'*`\s]*[:=][\s\[(\"']*" + _NUMBER)
    found = {}
    for m in re.finditer(pattern, text, re.IGNORECASE):
        p = _number(m.group(2) + m.group(3))
        if p is not None:
            found[wanted[m.group(1).upper()]] = p
    return found


def _as_text(text) -> str:
    """The answer as str: bytes are decoded leniently and None (no content) is empty."""
    if text is None:
        return ""
    if isinstance(text, (bytes, bytearray)):
        return bytes(text).decode("utf-8", errors="replace")
    if not isinstance(text, str):
        raise TypeError(f"an answer is text, got {type(text).__name__}")
    return text


def _frontier_probs(text: str, labels: list[str]) -> dict:
    """label -> probability for the labels readable in the answer."""
    wanted = {label.upper(): label for label in labels}
    found = {}
    for value in _values(text):
        _collect(value, wanted, found)
    return found or _from_lines(_FENCE.sub("", text), wanted)


def parse_frontier(text: str, labels: Sequence[str]) -> FrontierAnswer:
    """Per-label probabilities from a frontier-prompt answer; never raises on any text.

    Args:
      text: the VLM's answer (bytes are decoded; None counts as empty).
      labels: the labels asked about, e.g. ['A', 'B', 'C'] (ValueError unless distinct,
        non-empty strings).
    Returns:
      FrontierAnswer with a probability in [0, 1] for every label (UNSEEN_PROB where the answer
      has none).
    """
    labels, text = _check_labels(labels), _as_text(text)
    try:
        found = _frontier_probs(text, labels) if labels else {}
        error = None
    except Exception as e:  # a parser bug must not stop an evaluation run
        found, error = {}, f"parser error: {type(e).__name__}: {e}"
    missing = tuple(label for label in labels if label not in found)
    if labels and not found and error is None:
        error = ("empty answer" if not text.strip() else
                 "no probability for any of the labels " + ", ".join(labels))
    return FrontierAnswer(probs={label: found.get(label, UNSEEN_PROB) for label in labels},
                          ok=error is None, missing=missing, error=error, text=text)


def _presence_prob(text: str):
    """The presence probability in the answer, or None: the last object with a probability
    key, else the last list leading with a number, else "probability: 0.8" in prose, else
    the whole answer as a number."""
    in_dicts, in_lists = [], []
    stack = [(v, 0) for v in reversed(_values(text))]
    while stack:  # depth-first, in document order
        value, depth = stack.pop()
        if depth > _MAX_DEPTH or isinstance(value, str):
            continue
        if isinstance(value, dict):
            if any(k.strip().lower() in _PROB_KEYS for k in value):
                in_dicts.append(_as_prob(value))
            children = list(value.values())
        else:
            if value and isinstance(value[0], str):
                in_lists.append(_number(value[0]))
            children = value
        stack.extend((child, depth + 1) for child in reversed(children))
    for candidates in (in_dicts, in_lists):
        readable = [p for p in candidates if p is not None]
        if readable:
            return readable[-1]
    m = re.search(r"probability[\"']?\s*(?:(?:of|is|[:=])\s*)?" + _NUMBER, text,
                  re.IGNORECASE)
    if m:
        return _number(m.group(1) + m.group(2))
    return _number(_FENCE.sub("", text).strip().strip("`\"'"))


def parse_presence(text: str) -> PresenceAnswer:
    """Target presence probability from a presence-prompt answer; never raises on any text.
    An unreadable answer gives prob 0.0 (absent), ok False."""
    text = _as_text(text)
    try:
        p, error = _presence_prob(text), None
    except Exception as e:  # a parser bug must not stop an evaluation run
        p, error = None, f"parser error: {type(e).__name__}: {e}"
    if p is None and error is None:
        error = "empty answer" if not text.strip() else "no probability in the answer"
    return PresenceAnswer(prob=0.0 if p is None else p, ok=p is not None, error=error,
                          text=text)
