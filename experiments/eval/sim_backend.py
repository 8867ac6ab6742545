"""The simulated VLMs (``sims.perception.SimVLM``) behind ``ofjax.serving``'s Backend.

``ofjax run --vlm oracle --vlm-service`` asks the simulated VLM's questions the way a real model
is asked: set-of-marks images and prompts go through the ``VLMQueue``, the answers come back as
model text and are parsed by ``ofjax.answers``. The answers themselves are the simulator's: per
step, ``sim_answers`` (compiled, vmapped over episodes) computes what the in-loop backend would
answer from ground truth, with the same PRNG keys as ``loop.step``, and the host files each
answer under its query (``expect``) before submitting it. Probabilities are written with full
float32 precision, so the service path reproduces the compiled loop's run bit for bit (a test
holds it to that); what it adds is the service's own cost and behaviour (queue, parser,
metrics) with answers whose quality is known.
"""
from __future__ import annotations

import collections
import json
import threading

import jax

from experiments.eval import loop
from ofjax.serving.query import BackendError, Query


class SimulatedBackend:
    """A Backend whose answers are filed beforehand by the loop (``expect``).

    Attributes: name "sim"; model: the simulated VLM kind (oracle, semantic, constant).
    """

    name = "sim"
    max_batch = 64

    def __init__(self, kind: str):
        self.model = kind
        self._answers: dict = collections.defaultdict(collections.deque)
        self._lock = threading.Lock()  # expect runs on the loop's thread, complete on the queue's

    def params(self) -> dict:
        return {}

    def expect(self, query: Query, text: str) -> None:
        """File ``text`` as the answer to the next submission of ``query``."""
        with self._lock:
            self._answers[query.digest()].append(text)

    async def complete(self, queries: list[Query]) -> list[str]:
        with self._lock:
            missing = [q for q in queries if not self._answers.get(q.digest())]
            if missing:
                raise BackendError("sim: a query arrived with no answer filed for it",
                                   retryable=False)
            return [self._answers[q.digest()].popleft() for q in queries]


def frontier_text(labels, probs) -> str:
    """The answer text of a frontier query: {label: {"probability": p, "reason": ...}}."""
    return json.dumps({lab: {"probability": float(p), "reason": "simulated"}
                       for lab, p in zip(labels, probs)})


def presence_text(prob) -> str:
    return json.dumps([{"probability": float(prob), "reason": "simulated"}])


def sim_answers(truth, s: loop.EpisodeState, obs: loop.Observation, cfg: loop.LoopConfig):
    """(frontier probs (K,), presence ()) the in-loop simulated VLM gives this step."""
    _, k_vlm, _, k_pres = jax.random.split(s.key, 4)  # as loop.step splits it
    fr = obs.frontiers
    probs = cfg.vlm.frontier_probs(k_vlm, truth, s.pose[:2], fr.pos, fr.valid, obs.frame.inst)
    presence = cfg.vlm.presence(k_pres, truth, obs.frame.inst, obs.frame.depth)
    return probs, presence


def batched_sim_answers(cfg: loop.LoopConfig):
    """jit(vmap) of ``sim_answers`` over episodes: (truth, state, observation) -> arrays."""
    return jax.jit(jax.vmap(lambda tr, s, obs: sim_answers(tr, s, obs, cfg),
                            in_axes=(loop.TRUTH_AXES, 0, 0)))
