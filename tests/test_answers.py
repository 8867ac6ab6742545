"""Parsing VLM answers: schemas, each repair case, failures kept with their text, and a fuzz
test over thousands of random and adversarial answers."""
from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from ofjax.answers import (UNSEEN_PROB, frontier_schema, parse_frontier, parse_presence,
                           presence_schema)

LABELS = ["A", "B", "C"]
PAPER = '[{"A": [0.35, "the hall, it\'s wide"], "B": [0.8, "kitchen"], "C": [0.05, "wall"]}]'
SCHEMA = ('{"A": {"probability": 0.35, "reason": "hall"}, "B": {"probability": 0.8}, '
          '"C": {"probability": 0.05, "reason": "a \\"quoted\\" wall"}}')
RECORDS = ('[{"label": "A", "probability": 0.35}, {"label": "B", "probability": 0.8}, '
           '{"label": "C", "probability": 0.05}]')
TRUE = {"A": 0.35, "B": 0.8, "C": 0.05}


def test_frontier_schema():
    schema = frontier_schema(["A", "B"])
    assert schema["type"] == "object" and schema["required"] == ["A", "B"]
    assert set(schema["properties"]) == {"A", "B"} and schema["additionalProperties"] is False
    entry = schema["properties"]["A"]
    assert entry["required"] == ["probability"]
    assert entry["properties"]["probability"] == {"type": "number", "minimum": 0.0,
                                                  "maximum": 1.0}
    assert entry["properties"]["reason"] == {"type": "string"}
    json.dumps(schema)  # sendable as is
    # An answer in the schema's shape reads back exactly.
    answer = {label: {"probability": p, "reason": "r"} for label, p in [("A", 0.25), ("B", 1)]}
    assert parse_frontier(json.dumps(answer), ["A", "B"]).probs == {"A": 0.25, "B": 1.0}
    presence = presence_schema()
    assert presence["required"] == ["probability"]
    assert parse_presence(json.dumps({"probability": 0.7, "reason": "r"})).prob == 0.7


@pytest.mark.parametrize("labels", [["A", "a"], ["A", ""], ["A", 3], [" "]])
def test_bad_labels_are_rejected(labels):
    with pytest.raises(ValueError, match="labels"):
        frontier_schema(labels)
    with pytest.raises(ValueError, match="labels"):
        parse_frontier("{}", labels)


REPAIRS = [
    # The paper's format, and a one-dict list of it.
    ('{"A": [0.3, "x"], "B": [0.2, "y"], "C": [0.7, "z"]}', [0.3, 0.2, 0.7]),
    ('[{"A": [0.3, "hall"], "B": [0.9, "bedroom"], "C": [0.1, "wall"]}]', [0.3, 0.9, 0.1]),
    # The schema's format; records; bare numbers and numeric strings.
    (SCHEMA, [0.35, 0.8, 0.05]),
    (RECORDS, [0.35, 0.8, 0.05]),
    ('{"A": 0.4, "B": "0.25", "C": " 1 "}', [0.4, 0.25, 1.0]),
    # Code fences, prose around the JSON.
    ('```json\n[{"A": {"probability": 0.6, "reason": "r"}, "B": 0.4, "C": "0.25"}]\n```',
     [0.6, 0.4, 0.25]),
    ('Sure! Here it is:\n[{"A": [0.8, "kitchen"]}]\nHope this helps.', [0.8, 0.5, 0.5]),
    ('I think [see below] matters.\n```\n{"B": [0.6, "r"]}\n```', [0.5, 0.6, 0.5]),
    # Trailing commas, single quotes (with apostrophes), unquoted keys, missing commas.
    ("[{'A': [0.2, 'single quotes'], 'B': [0.3, 'trailing',],}]", [0.2, 0.3, 0.5]),
    ("{'A': [0.3, 'it's a hall'], 'B': [0.2, 'the 'big' room'], 'C': [0.1, 'x']}",
     [0.3, 0.2, 0.1]),
    ('{A: [0.3, "r"], B: 0.6, C = 0.1}', [0.3, 0.6, 0.1]),
    ('{"A": [0.3, "r"] "B": [0.6, "r"]\n "C": [0.1 "r"]}', [0.3, 0.6, 0.1]),
    ('{"A": [0.3, "a "quoted" word"], "B": [0.6, "r"]}', [0.3, 0.6, 0.5]),
    # Doubled braces copied from the prompt; Python tuples.
    ('{{"A": [0.3, "copied braces"], "B": [0.2, "r"]}}', [0.3, 0.2, 0.5]),
    ("{'A': (0.3, 'tuple'), 'B': (0.9,)}", [0.3, 0.9, 0.5]),
    # Percentages, out-of-range, NaN and infinities.
    ('[{"A": ["70%", "percent"], "B": [], "C": null}]', [0.7, 0.5, 0.5]),
    ('{"A": [45 %, "r"], "B": "5%", "C": [150%, "r"]}', [0.45, 0.05, 1.0]),
    ('[{"A": [1.7, "too high"], "B": [-0.2, "too low"], "C": [NaN, "nan"]}]', [1.0, 0.0, 0.5]),
    ('{"A": Infinity, "B": [-inf, 0.4], "C": 1e999}', [0.5, 0.4, 0.5]),
    ('{"A": 3e-1, "B": .25, "C": "1e-2"}', [0.3, 0.25, 0.01]),
    # Keys: case, prefixes, labels not asked for, nesting, duplicates (last readable wins).
    ('[{"Frontier A": [0.35, "r"], "b": [0.45, "lower case"], "D": [0.9, "extra"]}]',
     [0.35, 0.45, 0.5]),
    ('{"frontier_a": 0.2, "Label B": 0.3, "**C**": 0.4, "Z": 1}', [0.2, 0.3, 0.4]),
    ('{"frontiers": {"A": [0.3, "r"]}, "answer": [{"B": 0.6}]}', [0.3, 0.6, 0.5]),
    ('{"A": [0.1, "r"], "A": [0.9, "again"], "B": [0.2, "r"], "B": ["?", "unreadable"]}',
     [0.9, 0.5, 0.5]),
    ('[{"A": [0.1, "r"], "B": [0.2, "r"]}, {"B": ["?", "unreadable"], "C": 0.3}]',
     [0.1, 0.2, 0.3]),
    ('Format: {"A": [0.3, "reason"], "B": [0.2, "reason"], ...}\nAnswer: {"A": [0.9, "x"]}',
     [0.9, 0.2, 0.5]),
    # Truncated answers: what is there is read.
    ('[{"A": [0.3, "hall"], "B": [0.9, "bedr', [0.3, 0.9, 0.5]),
    ('```json\n[{"A": {"probability": 0.3, "reason": "long reason that was cut', [0.3, 0.5, 0.5]),
    ('{"A": [0.3, "r"], "B": [0.45', [0.3, 0.45, 0.5]),
    # No JSON: one line per label.
    ('A: 0.7 (bedroom)\nB: 0.1\nC = 0.2', [0.7, 0.1, 0.2]),
    ('**A**: 70%\n- Frontier B: [0.1, "r"\nC - nothing', [0.7, 0.1, 0.5]),
]


@pytest.mark.parametrize("reply, want", REPAIRS)
def test_parse_frontier_repairs(reply, want):
    answer = parse_frontier(reply, LABELS)
    assert answer.ok and answer.error is None and answer.text == reply
    assert list(answer.probs) == LABELS
    np.testing.assert_allclose([answer.probs[k] for k in LABELS], want)
    # The labels read as 0.5 are exactly those reported missing (no answer here gives 0.5).
    assert answer.missing == tuple(k for k, p in zip(LABELS, want) if p == UNSEEN_PROB)


@pytest.mark.parametrize("reply", [
    "", "   \n", "I cannot help with that.", "[{]", '{"x": [1, 2]}', "```json\n```",
    '[{"A": ["high", "no number"]}]', '{"A": "likely", "B": true}', '{"D": 0.3, "E": 0.4}',
    '{"A": NaN, "B": "inf", "C": 1e999}',
    "[" * 24 + '{"A": {"probability": 0.3}}' + "]" * 24,  # an answer buried in junk nesting
])
def test_parse_frontier_failures_keep_their_text(reply):
    answer = parse_frontier(reply, LABELS)
    assert not answer.ok
    assert isinstance(answer.error, str) and answer.error
    assert answer.text == reply
    assert answer.probs == {k: UNSEEN_PROB for k in LABELS}
    assert answer.missing == tuple(LABELS)


def test_parse_frontier_odd_inputs():
    assert parse_frontier(b'{"A": 0.3}', ["A"]).probs == {"A": 0.3}
    none = parse_frontier(None, ["A"])
    assert not none.ok and none.error == "empty answer" and none.text == ""
    nothing_asked = parse_frontier("anything", [])
    assert nothing_asked.ok and nothing_asked.probs == {}
    with pytest.raises(TypeError):
        parse_frontier(3, ["A"])
    # Labels other than letters.
    assert parse_frontier('{"A1": 0.2, "A": 0.9}', ["A1", "A"]).probs == {"A1": 0.2, "A": 0.9}


@pytest.mark.parametrize("reply, want", [
    ('[{"probability": 0.9, "reason": "a toilet on the left"}]', 0.9),
    ('{"probability": 0.05, "reason": "only a mirror image"}', 0.05),
    ('```json\n[{"reason": "clear view", "probability": 1}]\n```', 1.0),
    ("[{'probability': 0.8, 'reason': 'single quotes',}]", 0.8),
    ('{"Probability": "95%"}', 0.95),
    ('[{"probability": 3.0}]', 1.0),
    ('[0.75, "list form"]', 0.75),
    ("0.6", 0.6),
    ("```\n0.4\n```", 0.4),
    ('The probability: 0.85 because the bed is visible.', 0.85),
    ("I'd say the probability is 20%.", 0.2),
    ('{"probability": 0.9, "reason": "cut o', 0.9),
    ('{"result": {"probability": 0.3}}', 0.3),
    ('Format: {"probability": 0.9, "reason": "reason"}\n{"probability": 0.1, "reason": "no"}',
     0.1),
])
def test_parse_presence(reply, want):
    answer = parse_presence(reply)
    assert answer.ok and answer.error is None and answer.text == reply
    assert answer.prob == pytest.approx(want)


@pytest.mark.parametrize("reply", ["no idea", "", '[{"reason": "missing number"}]',
                                   '{"probability": NaN}', '{"probability": "high"}', None])
def test_parse_presence_failures_read_as_absent(reply):
    answer = parse_presence(reply)
    assert not answer.ok and answer.prob == 0.0
    assert isinstance(answer.error, str) and answer.error
    assert answer.text == (reply or "")


@pytest.mark.parametrize("valid", [PAPER, SCHEMA, RECORDS])
def test_truncation_at_every_position(valid):
    # Once the text holds a label's whole number, the label reads its true value.
    for cut in range(len(valid) + 1):
        answer = parse_frontier(valid[:cut], LABELS)
        for label, p in TRUE.items():
            number = repr(p)
            end = valid.index(number, valid.index(f'"{label}"')) + len(number)
            if cut >= end:
                assert answer.probs[label] == p, valid[:cut]
            elif cut <= end - len(number):
                assert label in answer.missing, valid[:cut]
            else:  # a number cut mid-way reads as the digits that are there
                assert answer.probs[label] == float(number[:cut - end]), valid[:cut]


# --- Fuzz ------------------------------------------------------------------------------------

_ALPHABET = list('{}[]():,="\'` \n\t0123456789.-+eE%ABCDabcNaInfy\\')
_VALID = [PAPER, SCHEMA, RECORDS, '{"A": 0.3, "B": 0.6}', "A: 0.3\nB: 0.2\nC: 0.9",
          '{"probability": 0.9, "reason": "reason"}']


def _random_text(rng) -> str:
    kind = rng.integers(4)
    n = int(rng.integers(0, 300))
    if kind == 0:  # bytes, decoded leniently
        return rng.bytes(n).decode("utf-8", errors="replace")
    if kind == 1:  # any code points, including lone surrogates
        return "".join(map(chr, rng.integers(0, 0x10FFFF, n)))
    if kind == 2:  # JSON-ish symbols
        return "".join(rng.choice(_ALPHABET, n))
    return "".join(map(chr, rng.integers(0, 0x250, n)))


def _mutated(rng) -> str:
    text = _VALID[rng.integers(len(_VALID))]
    for _ in range(int(rng.integers(1, 6))):
        i = int(rng.integers(len(text) + 1))
        op = rng.integers(4)
        if op == 0:  # insert junk
            text = text[:i] + "".join(rng.choice(_ALPHABET, int(rng.integers(1, 8)))) + text[i:]
        elif op == 1:  # delete a span
            text = text[:i] + text[i + int(rng.integers(1, 8)):]
        elif op == 2:  # truncate
            text = text[:i]
        else:  # duplicate a span
            j = int(rng.integers(i, len(text) + 1))
            text = text[:j] + text[i:j] + text[j:]
    return text


def _adversarial() -> list[str]:
    huge = "9" * 5000
    return [
        "[" * 20000, "{" * 20000, '{"A":' * 5000, "[" * 5000 + "0.3" + "]" * 5000,
        '{"A": [' * 3000 + "0.4", "(" * 10000, "}" * 1000 + "]" * 1000,
        f'{{"A": {huge}, "B": -{huge}, "C": 0.{huge}}}', '{"A": 1e999999, "B": -1e400}',
        '{"A": ' + "1" * 100000 + "}", '{"A": [0.3, "' + "x" * 200000 + '"]}',
        '{"A": [0.3, "' + "\\" * 10001 + '"]}', '"' * 5001, "'" * 5000 + "{'A': 0.2}",
        '{"A": 0.1, ' * 2000 + "}", '{"Z": 0.3, "AA": 0.4, "": 0.2, "A B": 0.1}',
        '{"A": 0.3, "A": 0.7, "A": "x", "A": [null]}', "\x00" * 1000 + '{"A": 0.5}',
        '{"A": [0.3, "' + "\u202e\ufeff\ud800" * 100 + '"]}', "A:" * 10000,
        "```" * 3000, "%" * 1000 + "{A: 50%}",
        # Long runs of spaces where a pattern could backtrack quadratically.
        '{"A": 0.3' + " " * 100000 + "x}", "A:" + " " * 100000 + "x",
        "probability" + " " * 100000 + "x", '{"probability": "' + " " * 100000 + '1 x"}',
    ]


def _check_frontier(text: str) -> None:
    answer = parse_frontier(text, LABELS)
    assert list(answer.probs) == LABELS
    for p in answer.probs.values():
        assert type(p) is float and math.isfinite(p) and 0.0 <= p <= 1.0
    assert all(answer.probs[label] == UNSEEN_PROB for label in answer.missing)
    assert answer.ok == (answer.error is None) == (len(answer.missing) < len(LABELS))
    assert answer.error is None or not answer.error.startswith("parser error"), answer.error
    assert answer.text == text


def _check_presence(text: str) -> None:
    answer = parse_presence(text)
    assert type(answer.prob) is float and 0.0 <= answer.prob <= 1.0
    assert answer.ok == (answer.error is None)
    assert answer.ok or answer.prob == 0.0
    assert answer.error is None or not answer.error.startswith("parser error"), answer.error


def test_fuzz_parsers_never_raise_and_stay_in_range():
    rng = np.random.default_rng(20240501)
    texts = [_random_text(rng) for _ in range(2500)] + [_mutated(rng) for _ in range(2500)]
    texts += [v[:cut] for v in _VALID for cut in range(len(v) + 1)]
    texts += _adversarial()
    start = time.perf_counter()
    for text in texts:
        _check_frontier(text)
        _check_presence(text)
    assert len(texts) > 5000
    assert time.perf_counter() - start < 10.0
    # The mutations keep many answers readable: the parser is not just saying "failed".
    assert np.mean([parse_frontier(t, LABELS).ok for t in texts[2500:5000]]) > 0.5
