"""The host-side VLM interface with a scripted client: marks, prompts, parsing, slot mapping."""
import json
import re

import cv2
import numpy as np

from ofjax.prompts import DEFAULT_PROMPTS
from ofjax.vlm import frontier_probabilities, presence_probability


class ScriptedClient:
    """Answers the frontier prompt with p = 0.1 * (index of the letter + 1); records calls."""

    def __init__(self, presence_text='[{"probability": 0.9, "reason": "a plant"}]'):
        self.calls = []
        self.presence_text = presence_text

    def complete(self, prompt, image_jpeg):
        image = cv2.imdecode(np.frombuffer(image_jpeg, np.uint8), cv2.IMREAD_COLOR)
        self.calls.append((prompt, image))
        if "labeled frontiers" in prompt:
            labels = re.search(r"frontiers (.*?) represent", prompt).group(1).split(", ")
            return json.dumps([{l: [0.1 * (i + 1), "why"] for i, l in enumerate(labels)}])
        return self.presence_text


def test_frontier_probabilities_map_letters_back_to_slots():
    rgb = np.full((120, 160, 3), 90, np.uint8)
    pix = np.array([[20, 30], [0, 0], [80, 60], [140, 100]], np.float32)
    valid = np.array([True, False, True, True])
    client = ScriptedClient()
    probs, ok, image = frontier_probabilities(client, rgb, pix, valid, "plant in the bathroom")
    assert ok
    np.testing.assert_allclose(probs, [0.1, 0.5, 0.2, 0.3], atol=1e-6)
    prompt, sent = client.calls[0]
    assert "plant in the bathroom" in prompt and "A, B, C" in prompt
    assert prompt.startswith(DEFAULT_PROMPTS.frontier.split("{")[0])
    assert sent.shape == (120, 160, 3) and np.abs(sent.astype(int) - 90).max() > 100  # marks


def test_no_valid_frontier_asks_nothing_and_garbage_reads_as_unseen():
    client = ScriptedClient()
    probs, ok, _ = frontier_probabilities(client, np.zeros((48, 64, 3), np.uint8),
                                          np.zeros((3, 2)), np.zeros(3, bool), "chair")
    assert ok and client.calls == [] and (probs == 0.5).all()

    class Garbage:
        def complete(self, prompt, image_jpeg):
            return "I cannot help with that."
    probs, ok, _ = frontier_probabilities(Garbage(), np.zeros((48, 64, 3), np.uint8),
                                          np.array([[10, 10]]), np.array([True]), "chair")
    assert not ok and probs[0] == 0.5


def test_presence_probability():
    assert presence_probability(ScriptedClient(), np.zeros((48, 64, 3), np.uint8), "plant") == 0.9
    assert presence_probability(ScriptedClient("no idea"), np.zeros((48, 64, 3), np.uint8),
                                "plant") == 0.0
