"""Set-of-marks drawing, the paper's prompts, and tolerant parsing of VLM replies."""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from ofjax import prompts, som
from ofjax.prompts import parse_frontier_probs, parse_presence


def _scene(h=120, w=160):
    rng = np.random.default_rng(0)
    return rng.integers(60, 200, (h, w, 3), dtype=np.uint8)


def test_marks_drawn_at_valid_centres_only():
    rgb = _scene()
    pix = np.array([[40, 30], [0, 0], [120, 90], [80, 60]], np.float32)
    valid = np.array([True, False, True, False])
    image, labels = som.draw_marks(rgb, pix, valid)
    assert labels == ["A", "B"]
    assert image.shape == rgb.shape and image.dtype == np.uint8
    assert np.array_equal(rgb, _scene())  # input untouched
    changed = np.any(image != rgb, axis=-1)
    r = som.mark_radius(rgb.shape[:2])
    for u, v in pix[valid].astype(int):
        patch = changed[v - r:v + r + 1, u - r:u + r + 1]
        assert patch.mean() > 0.5
        # White disc behind a dark letter: both extremes appear inside the mark.
        vals = image[v - r:v + r + 1, u - r:u + r + 1].reshape(-1, 3)
        assert (vals.min(axis=1) == 255).mean() > 0.15 and (vals.max(axis=1) < 60).any()
    # The invalid slots (a corner and the centre) are not drawn.
    assert not changed[60, 80] and not changed[:5, :5].any()
    # Nothing far from the marks changes.
    far = np.ones_like(changed)
    for u, v in pix[valid].astype(int):
        far[max(0, v - r - 4):v + r + 5, max(0, u - r - 4):u + r + 5] = False
    assert not changed[far].any()


def test_marks_stay_inside_the_image():
    rgb = np.full((48, 64, 3), 128, np.uint8)
    pix = np.array([[0, 0], [63, 47], [-10, 20]], np.float32)
    image, labels = som.draw_marks(rgb, pix, np.ones(3, bool))
    assert labels == ["A", "B", "C"]
    r = som.mark_radius(rgb.shape[:2])
    for p in pix:
        x, y = som.mark_centre(p, rgb.shape[:2], r)
        assert r <= x <= 63 - r and r <= y <= 47 - r
        assert (image[y, x - r // 2:x + r // 2] != 128).any()


def test_labels_follow_slot_order_and_letter_limit():
    assert som.mark_labels(np.array([False, True, True, False, True])) == ["A", "B", "C"]
    assert som.mark_labels(np.zeros(11, bool)) == []
    with pytest.raises(ValueError):
        som.mark_labels(np.ones(27, bool))


def test_encode_jpeg_round_trip():
    rgb = _scene()
    rgb[:, :40] = (255, 0, 0)  # red stays red: channels are swapped for OpenCV and back
    data = som.encode_jpeg(rgb)
    assert data[:2] == b"\xff\xd8"
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR),
                        cv2.COLOR_BGR2RGB)
    assert back.shape == rgb.shape
    assert back[60, 10, 0] > 200 and back[60, 10, 2] < 60


def test_prompts_verbatim_from_the_paper():
    text = prompts.frontier_prompt(["A", "B", "C"], "plant")
    assert text.startswith("Assume the labeled frontiers A, B, C represent possible places to go.")
    assert "(or is already around) a\nplant when moving towards it" in text
    assert "Unseen labels should have a probability of 0.5." in text
    assert text.endswith('{"A": [0.3, "reason"], "B": [0.2, "reason"], ...}')
    presence = prompts.presence_prompt("toilet")
    assert presence.startswith("Based on this image, estimate the probability that a\ntoilet is")
    assert "reflected in a mirror, behind glass," in presence
    assert presence.endswith('{"probability": 0.9, "reason": "reason"}')
    custom = prompts.PromptSet(frontier="{labels}|{target_object}", presence="is {target_object}")
    assert prompts.frontier_prompt(["A"], "bed", custom) == "A|bed"
    assert prompts.presence_prompt("bed", custom) == "is bed"
    with pytest.raises(dataclasses.FrozenInstanceError):
        prompts.DEFAULT_PROMPTS.frontier = "x"


LABELS = ["A", "B", "C"]


@pytest.mark.parametrize("reply, want", [
    ('[{"A": [0.3, "hall"], "B": [0.9, "bedroom"], "C": [0.1, "wall"]}]', [0.3, 0.9, 0.1]),
    ('{"A": [0.3, "x"], "B": [0.2, "y"], "C": [0.7, "z"]}', [0.3, 0.2, 0.7]),
    ('```json\n[{"A": {"probability": 0.6, "reason": "r"}, "B": 0.4, "C": "0.25"}]\n```',
     [0.6, 0.4, 0.25]),
    ('Sure! Here it is:\n[{"A": [0.8, "kitchen"]}]\nHope this helps.', [0.8, 0.5, 0.5]),
    ("[{'A': [0.2, 'single quotes'], 'B': [0.3, 'trailing',],}]", [0.2, 0.3, 0.5]),
    ('{{"A": [0.3, "copied braces"], "B": [0.2, "r"]}}', [0.3, 0.2, 0.5]),
    ('[{"A": [1.7, "too high"], "B": [-0.2, "too low"], "C": [NaN, "nan"]}]', [1.0, 0.0, 0.5]),
    ('[{"Frontier A": [0.35, "r"], "b": [0.45, "lower case"], "D": [0.9, "extra"]}]',
     [0.35, 0.45, 0.5]),
    ('A: 0.7 (bedroom)\nB: 0.1\nC = 0.2', [0.7, 0.1, 0.2]),
    ('[{"A": ["70%", "percent"], "B": [], "C": null}]', [0.7, 0.5, 0.5]),
])
def test_parse_frontier_probs(reply, want):
    probs, ok = parse_frontier_probs(reply, LABELS)
    assert ok
    assert list(probs) == LABELS
    np.testing.assert_allclose([probs[k] for k in LABELS], want)


@pytest.mark.parametrize("reply", ["", "I cannot help with that.", "[{]", '{"x": [1, 2]}',
                                   "```json\n```", '[{"A": ["high", "no number"]}]'])
def test_parse_frontier_probs_garbage(reply):
    probs, ok = parse_frontier_probs(reply, LABELS)
    assert not ok
    assert probs == {k: 0.5 for k in LABELS}


@pytest.mark.parametrize("reply, want", [
    ('[{"probability": 0.9, "reason": "a toilet on the left"}]', 0.9),
    ('{"probability": 0.05, "reason": "only a mirror image"}', 0.05),
    ('```json\n[{"reason": "clear view", "probability": 1}]\n```', 1.0),
    ("[{'probability': 0.8, 'reason': 'single quotes',}]", 0.8),
    ('[0.75, "list form"]', 0.75),
    ("0.6", 0.6),
    ('The probability: 0.85 because the bed is visible.', 0.85),
    ('[{"probability": 3.0}]', 1.0),
    ('[{"probability": "95%"}]', 0.95),
    ("no idea", 0.0),
    ("", 0.0),
    ('[{"reason": "missing number"}]', 0.0),
])
def test_parse_presence(reply, want):
    assert parse_presence(reply) == pytest.approx(want)
