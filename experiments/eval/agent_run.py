"""``ofjax run --agent MODULE:FACTORY``: a user's own agent on the batched ObjectNav env.

An agent is any object with two pure, jittable functions written for one episode:

  agent_state = agent.init(key, obs)
  agent_state, action = agent.act(agent_state, obs)     # action: () int32 habitat action

``FACTORY(env)`` makes it from the ``sims.objectnav.ObjectNav`` the run uses (its camera, its
``simulated_perception``). The episodes of a run (``--split``, ``--episodes``, ``--seed``) go
through ``jit(vmap(...))`` of env + agent in batches of ``--batch`` slots, ``--chunk-steps``
steps per call; each episode's results row (habitat's metrics, the failure mode read from
its outcome), summary.json, the tables and ``--resume`` are those of any ``ofjax run``.
"""
from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from experiments.eval import report, runner
from sims.objectnav import ObjectNav


def load_agent(spec: str, env: ObjectNav):
    """The agent ``FACTORY(env)`` of ``spec`` = "MODULE:FACTORY" (a module on the path, or
    a .py file). ValueError saying what is wrong."""
    module_name, _, factory_name = spec.partition(":")
    if not module_name or not factory_name:
        raise ValueError(f"--agent {spec!r}: want MODULE:FACTORY, e.g. my_agents:make_agent")
    try:
        if module_name.endswith(".py"):
            path = os.path.abspath(module_name)
            loader = importlib.util.spec_from_file_location(
                os.path.splitext(os.path.basename(path))[0], path)
            if loader is None or not os.path.exists(path):
                raise ImportError(f"no file {path}")
            module = importlib.util.module_from_spec(loader)
            loader.loader.exec_module(module)
        else:
            module = importlib.import_module(module_name)
    except ImportError as e:
        raise ValueError(f"--agent {spec!r}: cannot import {module_name}: {e}") from None
    factory = getattr(module, factory_name, None)
    if not callable(factory):
        raise ValueError(f"--agent {spec!r}: {module_name} has no callable {factory_name}")
    agent = factory(env)
    missing = [f for f in ("init", "act") if not callable(getattr(agent, f, None))]
    if missing:
        raise ValueError(f"--agent {spec!r}: what {factory_name}(env) returned has no "
                         f"{' or '.join(missing)} method")
    return agent


def env_of(cfg) -> ObjectNav:
    """The env of a run's settings (split, resolution, step limit, simulated VLM, perception,
    goal context)."""
    return ObjectNav(split=cfg.split, width=cfg.width, height=cfg.height,
                     max_steps=cfg.max_steps, vlm=cfg.vlm[0],
                     perception=tuple(cfg.perception), goal_context=cfg.goal_context)


def programs(env: ObjectNav, agent, chunk_steps: int):
    """jit(vmap) of (reset both, ``chunk_steps`` steps of both): env + agent, one episode each.

    The chunk returns the states and the poses after each step (chunk_steps, 3)."""
    def reset(episode, key):
        # the env's key is the episode's, as in `ofjax run`'s loop: the simulated perception
        # then draws what it draws there
        es = env.reset(episode, key)
        return es, agent.init(jax.random.fold_in(key, 1), env.observe(es))

    def chunk(es, ag):
        def one(carry, _):
            es, ag = carry
            ag_new, action = agent.act(ag, env.observe(es))
            ended = es.done  # an ended episode's agent is not asked again
            ag = jax.tree.map(lambda a, b: jnp.where(ended, a, b), ag, ag_new)
            es = env.step(es, jnp.where(ended, 0, jnp.asarray(action, jnp.int32)))
            return (es, ag), es.pose
        return jax.lax.scan(one, (es, ag), None, length=chunk_steps)

    return jax.jit(jax.vmap(reset)), jax.jit(jax.vmap(chunk))


def rows_of(env: ObjectNav, state, paths, meta: list[dict]) -> list[dict]:
    """results.jsonl rows of finished episodes: habitat's metrics and the outcome's failure
    mode (an agent of unknown insides: success, false_positive for a wrong STOP, stuck,
    max_steps)."""
    fin = jax.tree.map(np.asarray, jax.vmap(env.metrics)(state))
    rows = []
    for i, m in enumerate(meta):
        steps, success = int(fin["num_steps"][i]), bool(fin["success"][i] > 0.5)
        rows.append(dict(
            **m, success=int(success), spl=float(fin["spl"][i]),
            soft_spl=float(fin["soft_spl"][i]),
            distance_to_goal=float(fin["distance_to_goal"][i]),
            path_length=float(fin["path_length"][i]), num_steps=steps,
            paper_success=int(fin["paper_success"][i] > 0.5),
            collisions=int(fin["collisions"][i]), vlm_queries=0, planner_sweeps=0,
            failure_mode=report.failure_mode(success, bool(fin["called_stop"][i]), True, False,
                                             paths[i][: steps + 1])))
    return rows


def run(cfg, resume: bool = False) -> dict:
    """Evaluates ``cfg.agent`` on ``cfg.episodes`` episodes into the run folder ``cfg.out``;
    returns the summary."""
    t_start = time.perf_counter()
    runner.check_out(cfg.out, resume)
    env = env_of(cfg)
    agent = load_agent(cfg.agent, env)
    episodes = env.episodes(cfg.episodes, cfg.seed)
    label = f"agent:{cfg.agent}"
    meta = [dict(m, index=i, split=cfg.split, method=label, vlm=cfg.vlm[0], point={})
            for i, m in enumerate(env.episode_info(cfg.episodes, cfg.seed))]
    resolved = json.loads(json.dumps(dict(run=dataclasses.asdict(cfg), agent=cfg.agent),
                                      default=str))
    if resume:
        runner.check_config(cfg.out, resolved)
    results = os.path.join(cfg.out, "results.jsonl")
    made = [p for p in (cfg.out,) if not os.path.exists(p)]
    runner.open_results(cfg.out, resolved, resume)
    written = set(report.row_indices(report.cut_torn(results))) if resume else set()
    todo = np.array([i for i in range(len(meta)) if i not in written], np.int64)
    size = min(cfg.batch or runner.batch_size(cfg, len(meta)), max(len(todo), 1))
    reset, chunk = programs(env, agent, cfg.chunk_steps)
    keys = np.asarray(jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(cfg.seed), i))(
        jnp.arange(len(meta))))
    steps, loop_s = 0, 0.0
    bar = tqdm(total=len(todo), unit="episode", disable=not cfg.progress, file=sys.stderr)
    try:
        for lo in range(0, len(todo), size):
            eps = todo[lo: lo + size]
            pad = np.concatenate([eps, np.repeat(eps[-1:], size - len(eps))])  # fixed shapes
            batch = jax.tree.map(lambda v: jnp.asarray(v[pad]), episodes)
            t0 = time.perf_counter()
            es, ag = reset(batch, jnp.asarray(keys[pad]))
            paths = [np.asarray(es.pose)[:, None]]
            while not bool(es.done.all()):
                (es, ag), poses = chunk(es, ag)
                paths.append(np.asarray(poses))  # (slots, chunk_steps, 3)
            loop_s += time.perf_counter() - t0
            n = len(eps)
            state = jax.tree.map(lambda v: v[:n], es)
            rows = rows_of(env, state, np.concatenate(paths, 1)[:n], [meta[i] for i in eps])
            steps += sum(r["num_steps"] for r in rows)
            report.append_jsonl(results, rows)
            bar.update(n)
    except BaseException:
        if not written and not os.path.exists(results):
            runner.undo_start(cfg.out, made, keep_config=resume)
        raise
    finally:
        bar.close()
    with open(results, "rb") as f:
        report.write_in_order(results, f.read().split(b"\n")[:-1], len(meta))
    rows = report.read_jsonl(results)
    env_info = runner.environment()
    summary = report.summarize(rows, time.perf_counter() - t_start, steps, env_info["device"], 0)
    summary.update(method=label, vlm=cfg.vlm[0], environment=env_info, loop_seconds=loop_s,
                   agent_steps_per_second=steps / loop_s if loop_s > 0 else 0.0)
    with open(os.path.join(cfg.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1, sort_keys=True)
    report.write_tables(cfg.out, {label: summary})
    print(label)
    print(report.table(summary))
    print(f"run folder: {cfg.out}")
    return summary
