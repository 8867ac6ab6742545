"""The VLM interface of the method: set-of-marks frontier scoring and target verification.

A client is anything with ``complete(prompt: str, image_jpeg: bytes) -> str`` (an
OpenAI-compatible server, a local model, a test double). These functions do the method's side:
draw the marks, fill the paper's prompts, parse the answer into per-slot probabilities. They run on
the host; the batched simulated backends of ``experiments.backends`` answer the same two questions
inside the compiled loop instead.
"""
from __future__ import annotations

from typing import Protocol

import numpy as np

from ofjax.prompts import (DEFAULT_PROMPTS, UNSEEN_PROB, PromptSet, frontier_prompt,
                           parse_frontier_probs, parse_presence, presence_prompt)
from ofjax.som import draw_marks, encode_jpeg


class VLMClient(Protocol):
    def complete(self, prompt: str, image_jpeg: bytes) -> str:
        """The model's text answer to one prompt about one image."""


def frontier_probabilities(client: VLMClient, rgb, pix, valid, target: str,
                           prompts: PromptSet = DEFAULT_PROMPTS):
    """p_i = VLM(I_t, F_i, L) for every frontier slot, one query for all marks.

    Args:
      rgb: (H, W, 3) uint8 keyframe.  pix: (K, 2) [u, v] cluster centres.  valid: (K,) bool.
      target: goal text, e.g. "plant in the bathroom".
    Returns:
      (probs (K,) float32 in [0, 1], UNSEEN_PROB on invalid or unanswered slots; ok: whether the
      answer could be read; the marked image).
    """
    valid = np.asarray(valid, bool)
    probs = np.full(valid.shape, UNSEEN_PROB, np.float32)
    if not valid.any():
        return probs, True, np.asarray(rgb)
    image, labels = draw_marks(np.asarray(rgb), np.asarray(pix), valid)
    text = client.complete(frontier_prompt(labels, target, prompts), encode_jpeg(image))
    answer, ok = parse_frontier_probs(text, labels)
    for slot, label in zip(np.flatnonzero(valid), labels):
        probs[slot] = answer[label]
    return probs, ok, image


def presence_probability(client: VLMClient, rgb, target: str,
                         prompts: PromptSet = DEFAULT_PROMPTS) -> float:
    """The verification query: probability that ``target`` is in view, within 5 m, reachable."""
    return parse_presence(client.complete(presence_prompt(target, prompts),
                                          encode_jpeg(np.asarray(rgb))))
