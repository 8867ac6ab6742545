"""What the resumable training scripts share (``train_pointnav``, ``train_frontiernet``).

A run folder OUT holds train_config.json, checkpoints/ (orbax, the last two), log.jsonl (one
line per iteration), curves.png, weights/ (the latest network, loadable without the run) and
summary.json. ``run`` drives the iterations of one run: it resumes from the latest checkpoint,
checkpoints every ``checkpoint_every`` iterations, at the last one and when the wall-clock
budget is about to run out (room is left for one more iteration and the write), so a sequence
of runs of at most 10 minutes trains one network.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import shutil
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from tqdm import tqdm

from experiments.errors import CommandFailed, UsageError
from experiments.studies.plots import draw_curves
from sims.house import HouseSpec
from sims.world import World

EVAL_HOUSE_OFFSET = 100_000  # held-out houses: k >= this is never a training house


class TrainingDiverged(RuntimeError):
    """An update produced a non-finite gradient norm: the params it wrote are unusable."""


@functools.lru_cache(maxsize=4)
def world(max_boxes: int) -> World:
    """The MJX template of houses with this many box slots. Build it outside any trace first
    (when the houses are made): built inside one, the cache would keep traced arrays."""
    return World(HouseSpec(max_boxes=max_boxes))


def start(out: str, cfg) -> float:
    """Creates ``out``, writes its train_config.json (the dataclass ``cfg``); returns the run's
    start time (``time.perf_counter``), which the budget counts from."""
    t0 = time.perf_counter()
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "train_config.json"), "w") as f:
        json.dump(dataclasses.asdict(cfg), f, indent=1)
    return t0


@dataclasses.dataclass
class Progress:
    """What ``run`` did: the final state, its iteration count, where this run began, the first
    iteration's seconds (it compiles) and the others' (the steady rate)."""

    state: dict
    iterations: int
    start_iteration: int
    compile_seconds: float | None
    times: list[float]


def run(out: str, state: dict, step: Callable[[dict, int], tuple[dict, dict]], *,
        iterations: int, minutes: float, checkpoint_every: int, t_start: float,
        count: tuple[str, int, str], postfix: Callable[[dict], dict], progress: bool) -> Progress:
    """Iterations ``state["iteration"]`` .. ``iterations`` of ``step``, resumed and checkpointed.

    Args:
      state: the fresh state, a pytree dict with an "iteration" entry; the latest checkpoint
        under ``out``/checkpoints replaces it when there is one.
      step: (state, iteration index) -> (next state, {name: scalar}); the loop sets
        "iteration" itself. The scalars are fetched every iteration (its one host sync).
      count: (name, per iteration, rate name) of the log's running total and its rate per
        second, e.g. ("env_steps", N T, "steps_per_s").
      postfix: stats -> the progress bar's postfix.

    Raises TrainingDiverged at the first iteration whose "grad_norm" is not finite, after its
    log line and before any checkpoint of its state: the run folder keeps the last good one.
    """
    mgr = ocp.CheckpointManager(os.path.abspath(os.path.join(out, "checkpoints")),
                                options=ocp.CheckpointManagerOptions(max_to_keep=2))
    if mgr.latest_step() is not None:
        state = mgr.restore(mgr.latest_step(), args=ocp.args.StandardRestore(state))
    start_it = int(state["iteration"])
    # Donated buffers must be distinct (eager construction shares some), and all committed to
    # one device: a fresh and a restored state then hit the same compiled program.
    state = jax.device_put(jax.tree.map(jnp.copy, state), jax.devices()[0])
    name, per_it, rate = count
    log_path = os.path.join(out, "log.jsonl")
    budget = 60.0 * minutes
    it, compile_s, times = start_it, None, []
    bar = tqdm(total=iterations, initial=start_it, disable=not progress, unit="it")
    while it < iterations:
        t0 = time.perf_counter()
        state, stats = step(state, it)
        stats = {k: float(v) for k, v in stats.items()}
        dt = time.perf_counter() - t0
        compile_s = dt if compile_s is None else compile_s
        if it > start_it:
            times.append(dt)
        it += 1
        state["iteration"] = jnp.int32(it)
        row = {"iteration": it, name: it * per_it, "seconds": dt, rate: per_it / dt, **stats}
        with open(log_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        if not np.isfinite(stats.get("grad_norm", 0.0)):
            bar.close()
            mgr.wait_until_finished()
            last = mgr.latest_step()
            raise TrainingDiverged(
                f"iteration {it}: the gradient norm is {stats['grad_norm']} (log.jsonl has the "
                f"iteration's statistics); training stopped, the last checkpoint "
                f"({'none' if last is None else f'iteration {last}'}) is kept")
        bar.update(1)
        bar.set_postfix(postfix(stats))
        # Room for two more iterations of the slowest so far; the run's first one includes the
        # compile, so until a second has run only the budget itself stops the run (a short
        # budget would otherwise end it after the compile).
        margin = 2 * max(times) if times else 0.0
        out_of_time = time.perf_counter() - t_start + margin > budget
        if it % checkpoint_every == 0 or it == iterations or out_of_time:
            mgr.save(it, args=ocp.args.StandardSave(state))
        if out_of_time:
            break
    bar.close()
    mgr.wait_until_finished()
    return Progress(state=state, iterations=it, start_iteration=start_it,
                    compile_seconds=compile_s, times=times)


def finish(out: str, save_weights: Callable[[str], Any], curve_keys, progress: Progress,
           count: tuple[str, int, str]) -> dict:
    """Writes ``out``/weights (``save_weights(path)``) and curves.png; returns the summary's
    common part: iteration counts, the running total, compile seconds, the steady rate."""
    weights = os.path.join(out, "weights")
    shutil.rmtree(weights, ignore_errors=True)
    save_weights(weights)
    log_path = os.path.join(out, "log.jsonl")
    if os.path.exists(log_path):  # no log yet when a run is asked for no iterations
        rows = [json.loads(line) for line in open(log_path)]
        draw_curves(rows, curve_keys, os.path.join(out, "curves.png"), x_key=count[0])
    name, per_it, rate = count
    it, times = progress.iterations, progress.times
    return {"iterations": it, name: it * per_it,
            "this_run_iterations": it - progress.start_iteration,
            "compile_seconds": progress.compile_seconds,
            rate: per_it / float(np.median(times)) if times else None,
            "device": jax.devices()[0].device_kind}


def write_summary(out: str, summary: dict) -> dict:
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary


def with_defaults(args: argparse.Namespace, **defaults) -> argparse.Namespace:
    """A copy of ``args`` whose flags left out (None) take ``defaults``' values (a training
    module's TrainConfig defaults, which its parser cannot know without loading JAX)."""
    given = {k: v for k, v in vars(args).items() if v is not None}
    return argparse.Namespace(**{**defaults, **given})


def main(module, argv=None) -> None:
    """A training module's ``python -m`` entry: its flags, its train, the summary printed."""
    p = argparse.ArgumentParser(description=module.__doc__.splitlines()[0])
    module.add_arguments(p)
    args = p.parse_args(argv)
    try:
        train_command(module, args)
    except UsageError as e:
        p.error(str(e))
    except CommandFailed as e:
        p.exit(1, f"{p.prog}: error: {e}\n")


def train_command(module, args) -> None:
    """`ofjax ... train`: ``module``'s config_from_args (its ValueError is a usage error), then
    its train; prints the summary."""
    try:
        cfg = module.config_from_args(args)
    except ValueError as e:
        raise UsageError(str(e)) from None
    try:
        summary = module.train(cfg, args.out, progress=not args.no_progress)
    except TrainingDiverged as e:
        raise CommandFailed(str(e)) from None
    print(json.dumps(summary, indent=1))
