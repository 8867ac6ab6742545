"""The VLM interface of the method: set-of-marks frontier scoring and target verification.

A client is anything with ``complete(prompt: str, image_jpeg: bytes, *history_jpeg: bytes)
-> str`` (an OpenAI-compatible server, a local model, a test double); history images are passed
only to the history-augmented variant, so a two-argument client serves every other query. These
functions do the method's side: draw the marks, fill a prompt set's templates, parse the answer
into per-slot probabilities. They run on the host; the batched simulated backends of
``sims.perception`` answer the same two questions inside the compiled loop instead.

``frontier_request`` builds a query without sending it (for batched or asynchronous serving);
the results keep the parsed answer, so parse failures stay visible, and the prompt set's id.
"""
from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from ofjax.answers import (UNSEEN_PROB, FrontierAnswer, PresenceAnswer, frontier_schema,
                           parse_frontier, parse_presence)
from ofjax.prompts import DEFAULT_PROMPTS, PromptSet, frontier_prompt, presence_prompt
from ofjax.som import draw_marks, encode_jpeg, history_frames


class VLMClient(Protocol):
    def complete(self, prompt: str, image_jpeg: bytes, *history_jpeg: bytes) -> str:
        """The model's text answer to one prompt about one image (plus history images, oldest
        first)."""


@dataclasses.dataclass(frozen=True, eq=False)  # arrays inside: compare fields, not requests
class FrontierRequest:
    """One set-of-marks query, ready to send.

    Attributes:
      prompt: the filled frontier template.
      images: JPEG bytes of the marked keyframe, then of the history frames, oldest first.
      schema: JSON schema of the answer (``ofjax.answers.frontier_schema``).
      labels: letter of each mark; labels[i] marks slot slots[i].
      slots: (n,) int indices of the valid slots.
      image: (H, W, 3) uint8 marked keyframe.
      prompt_set: id of the prompt set ("paper@v1").
    """

    prompt: str
    images: tuple[bytes, ...]
    schema: dict
    labels: tuple[str, ...]
    slots: np.ndarray
    image: np.ndarray
    prompt_set: str


@dataclasses.dataclass(frozen=True, eq=False)
class FrontierResult:
    """Per-slot probabilities of one keyframe.

    Attributes:
      probs: (K,) float32 in [0, 1]; UNSEEN_PROB on invalid or unanswered slots.
      answer: the parsed answer (``ok``, ``missing``, ``error``, raw ``text``); None when no
        slot was valid and nothing was asked.
      image: (H, W, 3) uint8 marked keyframe (the input when nothing was asked).
      prompt_set: id of the prompt set.
    """

    probs: np.ndarray
    answer: FrontierAnswer | None
    image: np.ndarray
    prompt_set: str

    @property
    def ok(self) -> bool:
        """Whether the answer could be read (True when nothing was asked)."""
        return self.answer is None or self.answer.ok


@dataclasses.dataclass(frozen=True)
class PresenceResult:
    """A verification answer: ``answer.prob`` in [0, 1] (0.0 when unreadable) and the prompt
    set's id."""

    answer: PresenceAnswer
    prompt_set: str

    @property
    def prob(self) -> float:
        return self.answer.prob


def frontier_request(rgb, pix, valid, target: str, prompts: PromptSet = DEFAULT_PROMPTS,
                     regions=None, history=()) -> FrontierRequest | None:
    """The set-of-marks query of one keyframe, or None when no slot is valid.

    Args:
      rgb: (H, W, 3) uint8 keyframe.  pix: (K, 2) [u, v] cluster centres.  valid: (K,) bool.
      target: goal text, e.g. "plant in the bathroom".
      prompts: the prompt set; history needs one with a history add-on (e.g. paper_history).
      regions: optional (H, W) int slot id per pixel, -1 elsewhere (marks go inside them).
      history: recent (H', W', 3) uint8 keyframes, oldest first, sent downscaled and tagged.
    """
    valid = np.asarray(valid, bool)
    if not valid.any():
        return None
    image, labels = draw_marks(rgb, pix, valid, regions)
    extra = tuple(encode_jpeg(frame) for frame in history_frames(history))
    return FrontierRequest(
        prompt=frontier_prompt(labels, target, prompts, history=len(extra)),
        images=(encode_jpeg(image),) + extra, schema=frontier_schema(labels),
        labels=tuple(labels), slots=np.flatnonzero(valid), image=image,
        prompt_set=prompts.id)


def slot_probabilities(answer: FrontierAnswer, request: FrontierRequest, k: int) -> np.ndarray:
    """(K,) float32 probabilities: each label's answer at its slot, UNSEEN_PROB elsewhere."""
    probs = np.full(k, UNSEEN_PROB, np.float32)
    probs[request.slots] = [answer.probs[label] for label in request.labels]
    return probs


def frontier_probabilities(client: VLMClient, rgb, pix, valid, target: str,
                           prompts: PromptSet = DEFAULT_PROMPTS, regions=None,
                           history=()) -> FrontierResult:
    """p_i = VLM(I_t, F_i, L) for every frontier slot, one query for all marks.

    Args: as ``frontier_request``.
    Returns:
      FrontierResult; nothing is asked when no slot is valid.
    """
    k = len(np.asarray(valid))
    request = frontier_request(rgb, pix, valid, target, prompts, regions, history)
    if request is None:
        return FrontierResult(np.full(k, UNSEEN_PROB, np.float32), None, np.asarray(rgb),
                              prompts.id)
    answer = parse_frontier(client.complete(request.prompt, *request.images), request.labels)
    return FrontierResult(slot_probabilities(answer, request, k), answer, request.image,
                          prompts.id)


def presence_probability(client: VLMClient, rgb, target: str,
                         prompts: PromptSet = DEFAULT_PROMPTS) -> PresenceResult:
    """The verification query: probability that ``target`` is in view, within 5 m, reachable."""
    text = client.complete(presence_prompt(target, prompts), encode_jpeg(rgb))
    return PresenceResult(parse_presence(text), prompts.id)
