"""The host-side VLM interface with a scripted client: marks, prompts, parsing, slot mapping,
history images, and failures kept visible."""
import json
import re

import cv2
import numpy as np
import pytest

from ofjax.answers import parse_frontier
from ofjax.prompts import DEFAULT_PROMPTS, load_prompt_set
from ofjax.vlm import (frontier_probabilities, frontier_request, presence_probability,
                       slot_probabilities)

PAPER_HISTORY_SENTENCE = "Consider the history of images of already visited places"


def _decode(jpeg):
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)


class ScriptedClient:
    """Answers the frontier prompt with p = 0.1 * (index of the letter + 1); records calls."""

    def __init__(self, presence_text='[{"probability": 0.9, "reason": "a plant"}]'):
        self.calls = []
        self.presence_text = presence_text

    def complete(self, prompt, image_jpeg, *history_jpeg):
        self.calls.append((prompt, _decode(image_jpeg), [_decode(h) for h in history_jpeg]))
        if "labeled frontiers" in prompt:
            labels = re.search(r"frontiers (.*?) represent", prompt).group(1).split(", ")
            return json.dumps([{l: [0.1 * (i + 1), "why"] for i, l in enumerate(labels)}])
        return self.presence_text


class TwoArgumentClient:
    """A client that knows nothing of history images."""

    def __init__(self, text):
        self.text = text

    def complete(self, prompt, image_jpeg):
        return self.text


def test_frontier_probabilities_map_letters_back_to_slots():
    rgb = np.full((120, 160, 3), 90, np.uint8)
    pix = np.array([[20, 30], [0, 0], [80, 60], [140, 100]], np.float32)
    valid = np.array([True, False, True, True])
    client = ScriptedClient()
    result = frontier_probabilities(client, rgb, pix, valid, "plant in the bathroom")
    assert result.ok and result.answer.missing == () and result.prompt_set == "paper@v1"
    np.testing.assert_allclose(result.probs, [0.1, 0.5, 0.2, 0.3], atol=1e-6)
    assert result.probs.dtype == np.float32
    prompt, sent, history = client.calls[0]
    assert "plant in the bathroom" in prompt and "A, B, C" in prompt
    assert prompt.startswith(DEFAULT_PROMPTS.frontier.split("{")[0])
    assert PAPER_HISTORY_SENTENCE not in prompt and history == []
    assert sent.shape == (120, 160, 3) and np.abs(sent.astype(int) - 90).max() > 100  # marks
    # The marked image returned is the one sent (up to JPEG loss).
    assert np.abs(result.image.astype(int) - sent[..., ::-1]).mean() < 3


def test_request_carries_schema_labels_and_slots():
    valid = np.array([False, True, True])
    req = frontier_request(np.zeros((48, 64, 3), np.uint8), np.full((3, 2), 20.0), valid,
                           "chair")
    assert req.labels == ("A", "B") and req.slots.tolist() == [1, 2]
    assert req.schema["required"] == ["A", "B"] and len(req.images) == 1
    assert req.images[0][:2] == b"\xff\xd8" and req.prompt_set == "paper@v1"
    answer = parse_frontier('{"B": 0.9}', req.labels)
    np.testing.assert_allclose(slot_probabilities(answer, req, 3), [0.5, 0.5, 0.9])
    assert frontier_request(np.zeros((48, 64, 3), np.uint8), np.zeros((3, 2)),
                            np.zeros(3, bool), "chair") is None


def test_history_images_follow_the_marked_image():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    history = [np.full((120, 160, 3), v, np.uint8) for v in (40, 200)]  # oldest first
    client = ScriptedClient()
    prompts = load_prompt_set("paper_history")
    result = frontier_probabilities(client, rgb, np.array([[80, 60]]), np.array([True]),
                                    "tv", prompts, history=history)
    assert result.ok and result.prompt_set == "paper_history@v1"
    prompt, _, sent = client.calls[0]
    assert PAPER_HISTORY_SENTENCE in prompt
    assert [h.shape for h in sent] == [(60, 80, 3)] * 2
    assert abs(int(np.median(sent[0])) - 40) < 5 and abs(int(np.median(sent[1])) - 200) < 5
    with pytest.raises(ValueError, match="no history add-on"):
        frontier_probabilities(client, rgb, np.array([[80, 60]]), np.array([True]), "tv",
                               history=history)


def test_regions_move_the_marks_into_them():
    rgb = np.full((120, 160, 3), 90, np.uint8)
    regions = np.full((120, 160), -1, np.int32)
    regions[70:110, 100:150] = 0
    client = ScriptedClient()
    result = frontier_probabilities(client, rgb, np.array([[10, 10]]), np.array([True]),
                                    "plant", regions=regions)
    changed = np.any(result.image != 90, axis=-1)
    assert changed.any() and (regions[changed] == 0).all()


def test_no_valid_frontier_asks_nothing_and_garbage_stays_visible():
    client = ScriptedClient()
    result = frontier_probabilities(client, np.zeros((48, 64, 3), np.uint8), np.zeros((3, 2)),
                                    np.zeros(3, bool), "chair")
    assert result.ok and result.answer is None and client.calls == []
    assert (result.probs == 0.5).all()

    garbage = "I cannot help with that."
    result = frontier_probabilities(TwoArgumentClient(garbage), np.zeros((48, 64, 3), np.uint8),
                                    np.array([[10, 10]]), np.array([True]), "chair")
    assert not result.ok and result.probs[0] == 0.5
    assert result.answer.text == garbage and result.answer.error


def test_presence_probability():
    result = presence_probability(ScriptedClient(), np.zeros((48, 64, 3), np.uint8), "plant")
    assert result.prob == 0.9 and result.answer.ok and result.prompt_set == "paper@v1"
    failed = presence_probability(TwoArgumentClient("no idea"), np.zeros((48, 64, 3), np.uint8),
                                  "plant", load_prompt_set("numeric_only"))
    assert failed.prob == 0.0 and not failed.answer.ok and failed.answer.text == "no idea"
    assert failed.prompt_set == "numeric_only@v1"
