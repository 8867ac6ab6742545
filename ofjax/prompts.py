"""The paper's two VLM prompts (the default prompt set) and tolerant parsing of the replies.

Templates are ``str.format`` strings, verbatim from the paper's appendix (its ``{{ }}`` are the
format escapes for literal braces). Replies from small or chatty models come wrapped in code
fences, as a dict instead of a one-dict list, with bare numbers, with single quotes or trailing
commas, or not at all; the parsers accept all of these. Labels the VLM omits get 0.5 (as the
public OpenFrontier code does); probabilities are clamped to [0, 1].
"""
from __future__ import annotations

import ast
import dataclasses
import json
import math
import re

FRONTIER_PROMPT = """\
Assume the labeled frontiers {labels} represent possible places to go.
Each frontier is a detected boundary between explored and unexplored space.

Estimate the probability that each frontier leads to (or is already around) a
{target_object} when moving towards it and continuing exploration.
Unseen labels should have a probability of 0.5.

Consider long-term navigation potential, not only immediate visibility.
Some frontiers may lead to larger unexplored regions.
Use the local neighborhood context around each frontier.

Return only a JSON list with one dictionary.
Each key is a frontier label; each value is a list:
(1) a probability in [0,1], and
(2) a short explanation.

Format:
{{"A": [0.3, "reason"], "B": [0.2, "reason"], ...}}"""

PRESENCE_PROMPT = """\
Based on this image, estimate the probability that a
{target_object} is in the camera field of view,
within five meters, and reachable.

If the object is reflected in a mirror, behind glass,
barely visible, heavily occluded, or unreachable,
it should be considered absent.

Probabilities should be close to 0 (absent) or 1 (present).
Add one sentence of reasoning.

Return a JSON list with one dictionary.

Format:
{{"probability": 0.9, "reason": "reason"}}"""

UNSEEN_PROB = 0.5  # probability of a label the VLM leaves out
_PROB_KEYS = ("probability", "prob", "p", "score", "value")
_FENCE = re.compile(r"```[a-zA-Z]*")
_LABEL_KEY = re.compile(r"^(?:frontier|label|marker)?\s*([A-Za-z])$", re.IGNORECASE)
_NUMBER = r"(-?\d+(?:\.\d+)?|-?\.\d+)\s*(%?)"


@dataclasses.dataclass(frozen=True)
class PromptSet:
    """Prompt templates: ``frontier`` takes {labels} and {target_object}, ``presence`` takes
    {target_object}."""

    frontier: str = FRONTIER_PROMPT
    presence: str = PRESENCE_PROMPT


DEFAULT_PROMPTS = PromptSet()


def frontier_prompt(labels, target: str, prompts: PromptSet = DEFAULT_PROMPTS) -> str:
    """Set-of-marks prompt for the labels (e.g. ['A', 'B'] -> "A, B") and a target."""
    return prompts.frontier.format(labels=", ".join(labels), target_object=target)


def presence_prompt(target: str, prompts: PromptSet = DEFAULT_PROMPTS) -> str:
    """Target presence verification prompt."""
    return prompts.presence.format(target_object=target)


def _json_values(text: str):
    """Every JSON-like dict or list found in the text, outermost first, in order."""
    text = _FENCE.sub("", text)
    decoder = json.JSONDecoder()
    found, i = [], 0
    while i < len(text):
        if text[i] not in "[{":
            i += 1
            continue
        value, end = _decode_at(decoder, text, i)
        if value is None:
            i += 1
            continue
        found.append(value)
        i = end
    return found


def _decode_at(decoder, text: str, i: int):
    """(value, end) of a JSON (or Python-literal) value starting at text[i], else (None, i)."""
    try:
        return decoder.raw_decode(text, i)
    except ValueError:
        pass
    end = _matching_bracket(text, i)
    if end is None:
        return None, i
    chunk = text[i:end + 1]
    # Python literals cover single quotes and trailing commas; JSON's null/true/false map over.
    chunk = re.sub(r"\bnull\b", "None", re.sub(r"\btrue\b", "True", re.sub(r"\bfalse\b",
                                                                             "False", chunk)))
    try:
        value = ast.literal_eval(chunk)
    except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
        return None, i
    return (value, end + 1) if isinstance(value, (dict, list, tuple)) else (None, i)


def _matching_bracket(text: str, i: int):
    """Index of the bracket closing text[i] (quotes respected), or None."""
    depth, quote = 0, None
    for j in range(i, len(text)):
        c = text[j]
        if quote:
            if c == quote and text[j - 1] != "\\":
                quote = None
        elif c in "\"'":
            quote = c
        elif c in "[{(":
            depth += 1
        elif c in "]})":
            depth -= 1
            if depth == 0:
                return j
    return None


def _as_prob(value):
    """A probability in [0, 1] from a number, numeric string, [p, reason] or {"probability": p};
    None when there is none."""
    if isinstance(value, dict):
        for key in _PROB_KEYS:
            for k, v in value.items():
                if str(k).strip().lower() == key:
                    return _as_prob(v)
        return None
    if isinstance(value, (list, tuple)):
        return _as_prob(value[0]) if value else None
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, (int, float)):
        p = float(value)
    elif isinstance(value, str):
        m = re.fullmatch(r"\s*" + _NUMBER + r"\s*", value)
        if not m:
            return None
        p = float(m.group(1)) / (100.0 if m.group(2) else 1.0)
    else:
        return None
    return None if math.isnan(p) else min(1.0, max(0.0, p))


def _label_dict(values):
    """The first dict (possibly inside a list) whose keys look like single-letter labels."""
    for value in values:
        dicts = [value] if isinstance(value, dict) else [v for v in value if isinstance(v, dict)]
        merged = {}
        for d in dicts:
            for k, v in d.items():
                m = _LABEL_KEY.match(str(k).strip())
                if m:
                    merged.setdefault(m.group(1).upper(), v)
        if merged:
            return merged
    return {}


def parse_frontier_probs(text: str, labels):
    """Per-label probabilities from a frontier-prompt reply.

    Args:
      text: the VLM's reply.
      labels: the labels asked about, e.g. ['A', 'B', 'C'].
    Returns:
      (probs, ok): probs maps every label to a probability in [0, 1] (0.5 where the reply has
      none); ok is False when no requested label could be read at all (garbage reply).
    """
    found = _label_dict(_json_values(text))
    if not found:
        # No JSON: salvage lines like `A: 0.3` or `"B": [0.2, ...`.
        pattern = r"\b([A-Za-z])\b[\"']?\s*[:=]\s*[\[\(]?\s*" + _NUMBER
        for m in re.finditer(pattern, _FENCE.sub("", text)):
            found.setdefault(m.group(1).upper(), m.group(2) + m.group(3))
    probs, ok = {}, False
    for label in labels:
        p = _as_prob(found.get(str(label).upper()))
        ok |= p is not None
        probs[label] = UNSEEN_PROB if p is None else p
    return probs, ok


def parse_presence(text: str) -> float:
    """Target presence probability in [0, 1] from a presence-prompt reply; 0.0 (absent) when the
    reply holds none, so that a garbled reply never ends an episode."""
    for value in _json_values(text):
        items = value if isinstance(value, (list, tuple)) else [value]
        for item in items:
            p = _as_prob(item) if isinstance(item, dict) else None
            if p is not None:
                return p
        p = _as_prob(value)
        if p is not None:
            return p
    m = re.search(r"probability[\"']?\s*[:=]?\s*" + _NUMBER, text, re.IGNORECASE)
    if m:
        return _as_prob(m.group(1) + m.group(2))
    return _as_prob(text.strip().strip("`")) or 0.0
