"""Train the PointNav policy (``policies.pointnav``) with PPO in the procedural houses.

``python -m experiments.train_pointnav --out DIR`` (or ``ofjax pointnav train``): N environments,
one training house each (houses 0..N-1 of the split), depth-only input, habitat's PointNav reward
(``sims.pointnav_task``), habitat-baselines' DD-PPO update (``policies.ppo``). Each iteration
(collect T steps of all N environments, then update) is one compiled call; nothing returns to
the host in between but a few scalars.

Runs are resumable: DIR/checkpoints holds the last checkpoints (params, optimiser, environment
and recurrent state, PRNG key, counters; orbax), written every ``--checkpoint-every`` iterations
and when the time budget (``--minutes``) runs out, so a sequence of runs of at most 10 minutes
trains one policy. DIR/log.jsonl gets one line per iteration and DIR/curves.png the curves;
DIR/weights holds the latest params in the ``--controller pointnav --weights`` format.
``--eval-houses`` held-out houses (indices from 100,000 on, never trained on) are scored with
the deterministic policy at the end: PointNav success and SPL.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import time

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from tqdm import tqdm

from experiments.plots import draw_curves
from policies import ppo
from policies import pointnav
from policies.pointnav_convert import save_params
from sims import pointnav_task as pt
from sims.render import Camera
from sims.world import World

EVAL_HOUSE_OFFSET = 100_000  # held-out houses: k >= this is never a training house


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Attributes:
      split, seed: where the houses come from.  envs: N environments = training houses.
      iterations: collect + update rounds in total (across resumed runs).
      minutes: wall-clock budget of this run (checkpointed before it ends).
      checkpoint_every: iterations between checkpoints.
      eval_houses: held-out houses scored at the end (one episode per pool entry).
      policy: network settings.  task: PointNav task settings.  ppo: PPO settings.
    """

    split: str = "hm3d-like"
    seed: int = 0
    envs: int = 256
    iterations: int = 2000
    minutes: float = 9.0
    checkpoint_every: int = 25
    eval_houses: int = 64
    policy: pointnav.PointNavConfig = pointnav.PointNavConfig()
    task: pt.PointNavTaskConfig = pt.PointNavTaskConfig()
    ppo: ppo.PPOConfig = ppo.PPOConfig()


@dataclasses.dataclass(frozen=True)
class Env:
    """The batched environment's static pieces: model (+ vmap axes), episode pool, cell side."""

    model: object
    axes: object
    pool: pt.HousePool
    res: float


def make_env(cfg: TrainConfig, first_house: int, count: int) -> Env:
    eps = pt.make_pointnav_episodes(cfg.split, cfg.seed, range(first_house, first_house + count),
                                    cfg.task)
    model, axes = World.for_houses(eps.houses).batched_model(eps.houses)
    return Env(model=model, axes=axes, pool=pt.HousePool.from_episodes(eps), res=eps.res)


def policy_obs(obs: dict, pcfg: pointnav.PointNavConfig) -> dict:
    """The task's observation batch -> the network's inputs (depth (N, S, S, 1), pointgoal)."""
    return {"depth": pointnav.preprocess_depth(obs["depth"], pcfg),
            "pointgoal": pointnav.pointgoal(obs["pose"], obs["goal"])}


def _observe(env: Env, s, cfg: TrainConfig):
    obs = jax.vmap(lambda p, st: pt.observe(p, st, cfg.task))(env.pool, s)
    return policy_obs(obs, cfg.policy)


def _env_step(env: Env, cfg: TrainConfig, s, action):
    step = jax.vmap(pt.step, in_axes=(env.axes, 0, 0, 0, None, None))
    s, reward, done, info = step(env.model, env.pool, s, action, cfg.task, env.res)
    return s, _observe(env, s, cfg), reward, done, info


def _apply(pcfg):
    def apply(params, obs, prev_action, mask, hidden):
        return pointnav.step(params, obs["depth"], obs["pointgoal"], prev_action, mask, hidden,
                             pcfg)
    return apply


def initial_carry(env: Env, cfg: TrainConfig, key) -> ppo.Carry:
    n = env.pool.start_pose.shape[0]
    s = jax.vmap(pt.reset, (0, 0, None))(env.pool, jax.random.split(key, n), env.res)
    return ppo.Carry(env=s, obs=_observe(env, s, cfg), prev_action=jnp.zeros(n, jnp.int32),
                     mask=jnp.zeros(n), hidden=pointnav.initial_state(n, cfg.policy))


def make_iteration(env: Env, cfg: TrainConfig, tx):
    """The jitted (params, opt_state, carry, key) -> (params, opt_state, carry, stats)."""
    apply = _apply(cfg.policy)

    def iteration(params, opt_state, carry, key):
        k1, k2 = jax.random.split(key)
        carry, rollout, info = ppo.collect(apply, params, lambda s, a: _env_step(env, cfg, s, a),
                                           carry, k1, cfg.ppo.rollout_steps)
        params, opt_state, stats = ppo.update(params, opt_state, rollout, k2, apply, tx, cfg.ppo)
        ended = rollout.done.sum()
        stats.update({
            "episodes": ended, "reward/mean": rollout.reward.mean(),
            "nav/success": info["success"].sum() / jnp.maximum(ended, 1),
            "nav/spl": info["spl"].sum() / jnp.maximum(ended, 1),
            "nav/collisions": info["blocked"].mean(),
            "nav/stop_fraction": (rollout.action == pt.STOP).mean()})
        return params, opt_state, carry, stats

    return jax.jit(iteration, donate_argnums=(0, 1, 2))


def evaluate(params, env: Env, cfg: TrainConfig) -> dict:
    """Deterministic (argmax) policy on every pool episode of ``env``'s houses, once each.

    Returns {"success": (B, E), "spl": (B, E)} NumPy arrays.
    """
    apply = _apply(cfg.policy)
    b, e = env.pool.start_pose.shape[:2]

    @jax.jit
    def episode(ep):
        s = jax.vmap(pt.start, (0, None, 0, None))(
            env.pool, ep, jax.random.split(jax.random.PRNGKey(0), b), env.res)
        carry = (s, _observe(env, s, cfg), jnp.zeros(b, jnp.int32), jnp.zeros(b),
                 pointnav.initial_state(b, cfg.policy), jnp.zeros(b, bool), jnp.zeros(b),
                 jnp.zeros(b))

        def one(c, _):
            s, obs, prev, mask, h, ended, succ, spl = c
            logits, _, h = apply(params, obs, prev, mask, h)
            action = jnp.argmax(logits, -1).astype(jnp.int32)
            s, obs, _, done, info = _env_step(env, cfg, s, action)
            first = done & ~ended
            succ = jnp.where(first, info["success"].astype(jnp.float32), succ)
            spl = jnp.where(first, info["spl"], spl)
            return (s, obs, action, jnp.ones(b), h, ended | done, succ, spl), None

        c, _ = jax.lax.scan(one, carry, None, length=cfg.task.max_steps)
        return c[6], c[7]

    out = [episode(jnp.int32(ep)) for ep in range(e)]
    return {"success": np.stack([np.asarray(o[0]) for o in out], 1),
            "spl": np.stack([np.asarray(o[1]) for o in out], 1)}


def _state(params, opt_state, carry, key, iteration):
    return {"params": params, "opt_state": opt_state, "carry": carry, "key": key,
            "iteration": jnp.int32(iteration)}


def train(cfg: TrainConfig, out: str, progress: bool = True) -> dict:
    """Train (resuming from ``out``/checkpoints if present); returns the run's summary."""
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "train_config.json"), "w") as f:
        json.dump(dataclasses.asdict(cfg), f, indent=1)
    t_start = time.perf_counter()
    env = make_env(cfg, 0, cfg.envs)
    tx = ppo.optimizer(cfg.ppo)
    key = jax.random.PRNGKey(cfg.seed)
    params = pointnav.init_params(key, cfg.policy)
    state = _state(params, tx.init(params), initial_carry(env, cfg, key), key, 0)
    mgr = ocp.CheckpointManager(os.path.abspath(os.path.join(out, "checkpoints")),
                                options=ocp.CheckpointManagerOptions(max_to_keep=2))
    if mgr.latest_step() is not None:
        state = mgr.restore(mgr.latest_step(), args=ocp.args.StandardRestore(state))
    start_it = int(state["iteration"])
    # Donated buffers must be distinct, and eager construction shares some (d0 and dtg).
    state = jax.tree.map(jnp.copy, state)
    params, opt_state, carry, key = (state[k] for k in ("params", "opt_state", "carry", "key"))
    iteration = make_iteration(env, cfg, tx)
    log_path = os.path.join(out, "log.jsonl")
    steps_per_it = cfg.envs * cfg.ppo.rollout_steps
    budget = 60.0 * cfg.minutes
    it, compile_s, times = start_it, None, []
    bar = tqdm(total=cfg.iterations, initial=start_it, disable=not progress, unit="it")
    while it < cfg.iterations:
        key, sub = jax.random.split(key)
        t0 = time.perf_counter()
        params, opt_state, carry, stats = iteration(params, opt_state, carry, sub)
        stats = {k: float(v) for k, v in stats.items()}  # the iteration's one host sync
        dt = time.perf_counter() - t0
        compile_s = dt if compile_s is None else compile_s
        if it > start_it:
            times.append(dt)
        it += 1
        row = {"iteration": it, "env_steps": it * steps_per_it, "seconds": dt,
               "steps_per_s": steps_per_it / dt, **stats}
        with open(log_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        bar.update(1)
        bar.set_postfix(success=f"{stats['nav/success']:.2f}", spl=f"{stats['nav/spl']:.2f}")
        # Leave room for one more iteration and the checkpoint write.
        out_of_time = time.perf_counter() - t_start + 2 * max(times or [dt]) > budget
        if it % cfg.checkpoint_every == 0 or it == cfg.iterations or out_of_time:
            mgr.save(it, args=ocp.args.StandardSave(_state(params, opt_state, carry, key, it)))
        if out_of_time:
            break
    bar.close()
    mgr.wait_until_finished()
    weights = os.path.join(out, "weights")
    shutil.rmtree(weights, ignore_errors=True)
    save_params(params, cfg.policy, weights)
    rows = [json.loads(line) for line in open(log_path)]
    draw_curves(rows, ("nav/success", "nav/spl", "reward/mean", "loss/entropy"),
                os.path.join(out, "curves.png"))
    summary = {"iterations": it, "env_steps": it * steps_per_it, "this_run_iterations":
               it - start_it, "compile_seconds": compile_s,
               "steps_per_s": steps_per_it / float(np.median(times)) if times else None,
               "device": jax.devices()[0].device_kind}
    if it >= cfg.iterations and cfg.eval_houses:
        held_out = make_env(cfg, EVAL_HOUSE_OFFSET, cfg.eval_houses)
        scores = evaluate(params, held_out, cfg)
        summary.update({"eval/episodes": int(scores["success"].size),
                        "eval/success": float(scores["success"].mean()),
                        "eval/spl": float(scores["spl"].mean())})
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    return summary


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--envs", type=int, default=TrainConfig.envs)
    p.add_argument("--iterations", type=int, default=TrainConfig.iterations)
    p.add_argument("--minutes", type=float, default=TrainConfig.minutes)
    p.add_argument("--eval-houses", type=int, default=TrainConfig.eval_houses)
    p.add_argument("--rollout-steps", type=int, default=ppo.PPOConfig.rollout_steps)
    p.add_argument("--resolution", type=int, default=224, help="depth sensor side, px")
    p.add_argument("--backbone", default="resnet18")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    side = args.resolution
    cfg = TrainConfig(envs=args.envs, iterations=args.iterations, minutes=args.minutes,
                      eval_houses=args.eval_houses,
                      policy=pointnav.PointNavConfig(backbone=args.backbone, input_size=side),
                      task=pt.PointNavTaskConfig(camera=Camera(width=side, height=side)),
                      ppo=ppo.PPOConfig(rollout_steps=args.rollout_steps))
    print(json.dumps(train(cfg, args.out, progress=not args.no_progress), indent=1))


if __name__ == "__main__":
    main()
