"""The episode loop with a real VLM: compiled observe / act halves, the questions in between.

Each step runs ``loop.observe`` for every episode of the batch (one jitted vmapped call), then on
the host draws the set-of-marks images of the episodes on a keyframe with frontiers and the
presence views of the episodes verifying a target, submits all of them to a ``VLMQueue`` at
once, and runs ``loop.act`` (the other jitted half) with the answers. The segmenter stays the
simulated one. An answer that cannot be read, or a query that failed, leaves the paper's 0.5 on
its frontiers (0.0 presence: a failed check never ends an episode), and is counted.

Scheduling modes:
  lockstep: every step waits for its own answers. The run is then a function of the episodes
    and the answers: against a deterministic server, or replayed from the cache, two runs agree
    bit for bit.
  overlapped: a keyframe's query goes out and the episode carries on under its current
    frontiers; the keyframe's proposals are merged, with their probabilities, at the first step
    after the answer arrived. Staleness (steps from keyframe to merge) is recorded per query.
    An episode with a query in flight asks no new one. Presence questions are always waited
    for: the manager decides on the step it asks.

A run whose server keeps failing would go on as exploration alone (every frontier at 0.5):
once more than ``max_failure_share`` of the queries ended so far failed after their retries,
counted from ``min_queries`` ended queries on (one early failure is no trend),
``run_episodes`` stops with ``TooManyFailures`` after the step's finished episodes were handed
over.
"""
from __future__ import annotations

import collections
import dataclasses
import time

import jax
import numpy as np

from experiments.eval import loop
from experiments.eval.sim_backend import SimulatedBackend, frontier_text, presence_text
from ofjax.answers import parse_frontier, parse_presence, presence_schema
from ofjax.frontiers import Frontiers
from ofjax.prompts import PromptSet, presence_prompt
from ofjax.serving.query import Query
from ofjax.serving.queue import VLMQueue
from ofjax.som import encode_jpeg
from ofjax.vlm import frontier_request, slot_probabilities

MODES = ("lockstep", "overlapped")
FAILURE_SHARE_MIN_QUERIES = 20


class TooManyFailures(RuntimeError):
    """More than the allowed share of a run's VLM queries failed (one line)."""


@dataclasses.dataclass
class ServiceStats:
    """Per-run counts of the questions the loop asked (the queue keeps its own metrics)."""

    frontier_queries: int = 0
    presence_queries: int = 0
    failed: int = 0  # ended without an answer (0.5 / 0.0 used)
    unreadable: int = 0  # answered, but no label (or no probability) could be read
    parse_failures: list = dataclasses.field(default_factory=list)  # (error, text), first 20
    staleness: list = dataclasses.field(default_factory=list)  # steps, per merged query

    @classmethod
    def merge(cls, parts) -> ServiceStats:
        out = cls()
        for p in parts:
            for f in dataclasses.fields(cls):
                setattr(out, f.name, getattr(out, f.name) + getattr(p, f.name))
        return out

    def summary(self) -> dict:
        stale = np.asarray(self.staleness, float)
        return dict(frontier_queries=self.frontier_queries,
                    presence_queries=self.presence_queries, failed=self.failed,
                    unreadable=self.unreadable, parse_failures=self.parse_failures[:20],
                    staleness_mean=float(stale.mean()) if stale.size else None,
                    staleness_max=float(stale.max()) if stale.size else None)


def _frontier_probs(result, request, k: int, stats: ServiceStats) -> np.ndarray:
    if not result.ok:
        stats.failed += 1
        return slot_probabilities(parse_frontier("", request.labels), request, k)
    answer = parse_frontier(result.text, request.labels)
    if not answer.ok:
        stats.unreadable += 1
        stats.parse_failures.append((answer.error, answer.text[:500]))
    return slot_probabilities(answer, request, k)


def _presence(result, stats: ServiceStats) -> float:
    if not result.ok:
        stats.failed += 1
        return 0.0
    answer = parse_presence(result.text)
    if not answer.ok:
        stats.unreadable += 1
        stats.parse_failures.append((answer.error, answer.text[:500]))
    return answer.prob


class ExternalVLM:
    """Asks a ``VLMQueue`` the loop's questions for one batch of episodes.

    Args:
      queue: the running queue (its backend, cache and concurrency).
      prompts: the prompt set.  targets: goal text per episode slot.
      mode: "lockstep" or "overlapped".
      history: keyframes of the episode's past sent with each frontier query (the paper's
        history-augmented variant; needs a prompt set with a history add-on); 0 for none.
      simulated: the queue's backend when it is ``sim_backend.SimulatedBackend``: each query's
        answer (``answers``' ``sim``) is filed with it before the query is submitted.
      max_failure_share: the most of the queue's ended queries that may have failed
        (``check_failures``); 1 for no limit.
      min_queries: ended queries before the share counts.
    """

    def __init__(self, queue: VLMQueue, prompts: PromptSet, targets, mode: str = "lockstep",
                 history: int = 0, simulated: SimulatedBackend | None = None,
                 max_failure_share: float = 1.0,
                 min_queries: int = FAILURE_SHARE_MIN_QUERIES):
        if mode not in MODES:
            raise ValueError(f"unknown VLM mode {mode!r}; choose from {', '.join(MODES)}")
        self.queue, self.prompts, self.targets, self.mode = queue, prompts, list(targets), mode
        self.history, self.simulated = history, simulated
        self.max_failure_share, self.min_queries = max_failure_share, min_queries
        self.stats = ServiceStats()
        self.pending: dict = {}  # episode -> (future, request, proposals (numpy), step)
        self.recent = collections.defaultdict(lambda: collections.deque(maxlen=history))

    def _submit(self, query: Query, answer_text=None):
        if self.simulated is not None:
            self.simulated.expect(query, answer_text())
        return self.queue.submit(query)

    def _ask_frontiers(self, e: int, rgb, fr, sim_probs):
        # The history-augmented variant: the episode's last keyframes, oldest first.
        past = tuple(self.recent[e]) if self.history else ()
        request = frontier_request(rgb, fr.pix, fr.valid, self.targets[e], self.prompts,
                                   history=past)
        if self.history:
            self.recent[e].append(rgb)
        self.stats.frontier_queries += 1
        future = self._submit(Query(request.prompt, request.images, request.schema),
                              lambda: frontier_text(request.labels, sim_probs[e, request.slots]))
        return future, request

    def check_failures(self) -> None:
        """Raises TooManyFailures once more than ``max_failure_share`` of the queue's ended
        queries (this run's, over all its batches) failed, from ``min_queries`` ended queries
        on."""
        ended, failed = self.queue.ended()
        if ended < self.min_queries or failed <= self.max_failure_share * ended:
            return
        reasons = collections.Counter(self.queue.metrics()["failures"]).most_common(3)
        raise TooManyFailures(
            f"{failed} of {ended} VLM queries failed after retries ({failed / ended:.0%}, more "
            f"than --vlm-max-failure-share {self.max_failure_share:g}); most often: "
            + ", ".join(f"{r} ({n})" for r, n in reasons))

    def answers(self, obs: loop.Observation, done, t: int, sim=None):
        """This step's (proposals, probs (B, K), merge (B,), presence (B,)) as device arrays.

        sim: with a simulated backend, its answers (probs (B, K), presence (B,)) NumPy."""
        keyframe, wanted = np.asarray(obs.keyframe), np.asarray(obs.presence_wanted)
        fr = jax.tree.map(np.asarray, obs.frontiers)
        live = ~np.asarray(done)
        ask = live & keyframe & fr.valid.any(axis=1)
        verify = live & wanted
        rgb = np.asarray(obs.frame.rgb) if (ask.any() or verify.any()) else None
        b, k = fr.valid.shape
        probs = np.full((b, k), 0.5, np.float32)
        presence = np.zeros(b, np.float32)
        one = lambda e: jax.tree.map(lambda v: v[e], fr)  # noqa: E731
        sim_probs, sim_presence = sim if sim is not None else (None, None)
        checks = {e: self._submit(Query(presence_prompt(self.targets[e], self.prompts),
                                        (encode_jpeg(rgb[e]),), presence_schema(), "presence"),
                                  lambda e=e: presence_text(sim_presence[e]))
                  for e in np.flatnonzero(verify)}
        self.stats.presence_queries += len(checks)
        if self.mode == "lockstep":
            asked = {e: self._ask_frontiers(e, rgb[e], one(e), sim_probs)
                     for e in np.flatnonzero(ask)}
            for e, (future, request) in asked.items():
                probs[e] = _frontier_probs(future.result(), request, k, self.stats)
            proposals, merge = obs.frontiers, keyframe
        else:
            for e in np.flatnonzero(ask):
                if e not in self.pending:
                    self.pending[e] = (*self._ask_frontiers(e, rgb[e], one(e), sim_probs),
                                       one(e), t)
            merge = np.zeros(b, bool)
            arrived = [e for e, (f, *_) in self.pending.items() if f.done() or not live[e]]
            for e in arrived:
                future, request, props, t0 = self.pending.pop(e)
                if not live[e]:
                    continue
                probs[e] = _frontier_probs(future.result(), request, k, self.stats)
                fr = jax.tree.map(lambda all_, mine: _set_row(all_, e, mine), fr, props)
                merge[e] = True
                self.stats.staleness.append(t - t0)
            proposals = fr
        for e, future in checks.items():
            presence[e] = _presence(future.result(), self.stats)
        return _committed((proposals, probs, merge, presence))


def _committed(tree):
    """Committed device arrays, like every state ``act`` returns: jit keys its executables on
    committedness too, so host arrays here would compile ``act`` a second time."""
    return jax.device_put(tree, jax.devices()[0])


def _set_row(arr: np.ndarray, e: int, row) -> np.ndarray:
    arr = np.array(arr)
    arr[e] = row
    return arr


_HALVES: dict = {}


def batched_halves(model_axes, cfg: loop.LoopConfig):
    """jit(vmap) of observe and of the segmenter + act half, over episodes; the same jitted
    pair for the same (axes, cfg), so runs in one process (a prompt study) compile once."""
    leaves, treedef = jax.tree.flatten(model_axes)
    key = (cfg, treedef, tuple(leaves))
    if key not in _HALVES:
        _HALVES[key] = _make_halves(model_axes, cfg)
    return _HALVES[key]


def _make_halves(model_axes, cfg: loop.LoopConfig):
    # the manager's thresholds are per episode (a sweep's grid point or a method's)
    obs_fn = jax.jit(jax.vmap(lambda tr, s, pa: loop.observe(tr, s, pa, cfg),
                              in_axes=(loop.TRUTH_AXES, 0, loop.params_axes(0))))

    def act(model, tr, s, obs, proposals: Frontiers, probs, merge, presence, params):
        key, _, k_seg, _ = jax.random.split(s.key, 4)  # as loop.step splits it
        labels = cfg.segmenter(k_seg, tr, obs.frame.inst)
        return loop.act(model, tr, s, obs, proposals, probs, merge, labels, presence, key,
                        params, cfg)

    act_fn = jax.jit(jax.vmap(act, in_axes=(model_axes, loop.TRUTH_AXES, 0, 0, 0, 0, 0, 0,
                                            loop.params_axes(0))))
    return obs_fn, act_fn


def compile_halves(programs, model, tr, s, params) -> None:
    """Compiles both halves (a throwaway step with no answers), so loop time excludes it. The
    arguments must be committed device arrays (``jax.device_put(x, device)``), as every later
    state is: jit keys its executables on that too, and host arrays would also be copied to the
    device again at every step."""
    obs_fn, act_fn = programs
    obs = obs_fn(tr, s, params)
    b, k = obs.frontiers.valid.shape
    answers = _committed((np.full((b, k), 0.5, np.float32), np.zeros(b, bool),
                          np.zeros(b, np.float32)))
    jax.block_until_ready(act_fn(model, tr, s, obs, obs.frontiers, *answers, params))


def run_episodes(model, tr, s, params, obs_fn, act_fn, service: ExternalVLM, max_steps: int,
                 on_step=None, sim_fn=None):
    """Steps one batch until every episode is done; returns (state, poses (B, T + 1, 3),
    loop seconds). ``sim_fn``: ``sim_backend.batched_sim_answers`` for a simulated backend.
    ``on_step(state, poses)`` after each step, as ``batches.sim_batch``'s ``on_chunk``; then
    ``service.check_failures()`` (TooManyFailures: the episodes that ended are handed over)."""
    t0 = time.perf_counter()
    poses = [np.asarray(s.pose)[:, None]]
    for t in range(max_steps):
        obs = obs_fn(tr, s, params)
        sim = None if sim_fn is None else jax.tree.map(np.asarray, sim_fn(tr, s, obs))
        proposals, probs, merge, presence = service.answers(obs, s.done, t, sim)
        s = act_fn(model, tr, s, obs, proposals, probs, merge, presence, params)
        poses.append(np.asarray(s.pose)[:, None])
        if on_step is not None:
            on_step(s, poses)
        service.check_failures()
        if bool(np.asarray(s.done).all()):
            break
    jax.block_until_ready(s)
    return s, np.concatenate(poses, axis=1), time.perf_counter() - t0
