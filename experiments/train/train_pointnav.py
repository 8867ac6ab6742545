"""Train the PointNav policy (``policies.pointnav``) with PPO in the procedural houses.

``python -m experiments.train.train_pointnav --out DIR`` (or ``ofjax pointnav train``): N environments,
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
the policy at the end: PointNav success and SPL with argmax actions (eval/success, eval/spl)
and with sampled ones (eval/sampled_success, eval/sampled_spl).
"""
from __future__ import annotations

import dataclasses
import functools
import sys

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from experiments.train import training
from experiments.train_flags import add_pointnav_arguments as add_arguments  # noqa: F401
from experiments.train.training import EVAL_HOUSE_OFFSET
from policies import ppo
from policies import pointnav
from policies.pointnav_convert import load_params, save_params
from sims import pointnav_task as pt
from sims.render import Camera


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Attributes:
      split, seed: where the houses come from.  envs: N environments = training houses.
      iterations: collect + update rounds in total (across resumed runs).
      minutes: wall-clock budget of this run (checkpointed before it ends).
      checkpoint_every: iterations between checkpoints.
      eval_houses: held-out houses scored at the end (one episode per pool entry).
      init: a weights folder (``save_params``) to start from instead of random params, when
        the run folder holds no checkpoint yet (warm start: fresh optimiser state).
      policy: network settings.  task: PointNav task settings.  ppo: PPO settings.
    """

    split: str = "hm3d-like"
    seed: int = 0
    envs: int = 256
    iterations: int = 2000
    minutes: float = 9.0
    checkpoint_every: int = 25
    eval_houses: int = 64
    init: str = ""
    # The loop's default sensor (160 x 120, HFOV 79) and a network input that fits inside it.
    policy: pointnav.PointNavConfig = pointnav.PointNavConfig(input_size=112)
    task: pt.PointNavTaskConfig = pt.PointNavTaskConfig(camera=Camera(width=160, height=120))
    ppo: ppo.PPOConfig = ppo.PPOConfig()

    @property
    def programs(self) -> Programs:
        """The part of the config the compiled programs depend on (their static argument), so
        a resumed run with a new iteration count or time budget reuses them."""
        return Programs(policy=self.policy, task=self.task, ppo=self.ppo)


@dataclasses.dataclass(frozen=True)
class Programs:
    """Network, task and PPO settings (see TrainConfig)."""

    policy: pointnav.PointNavConfig
    task: pt.PointNavTaskConfig
    ppo: ppo.PPOConfig


@struct.dataclass
class Env:
    """The batched environment: one episode pool per house (device arrays), and the static
    cell side of its grids. A jit argument, not a closure: a closure would bake the pool's
    distance fields into the program as constants."""

    pool: pt.HousePool
    res: float = struct.field(pytree_node=False)

    def model(self):
        """(mjx.Model with the houses' fields, its vmap in_axes)."""
        return training.world(self.pool.house.box_pos.shape[-2]).batched_model(self.pool.house)


def make_env(cfg: TrainConfig, first_house: int, count: int) -> Env:
    eps = pt.make_pointnav_episodes(cfg.split, cfg.seed, range(first_house, first_house + count),
                                    cfg.task)
    training.world(eps.houses.box_pos.shape[-2])
    return Env(pool=pt.HousePool.from_episodes(eps), res=eps.res)


def policy_obs(obs: dict, pcfg: pointnav.PointNavConfig) -> dict:
    """The task's observation batch -> the network's inputs (depth (N, S, S, 1), pointgoal)."""
    return {"depth": pointnav.preprocess_depth(obs["depth"], pcfg),
            "pointgoal": pointnav.pointgoal(obs["pose"], obs["goal"])}


def _observe(env: Env, s, cfg: Programs):
    obs = jax.vmap(lambda p, st: pt.observe(p, st, cfg.task))(env.pool, s)
    return policy_obs(obs, cfg.policy)


def _env_step(env: Env, cfg: Programs, s, action):
    model, axes = env.model()
    step = jax.vmap(pt.step, in_axes=(axes, 0, 0, 0, None, None))
    s, reward, done, info = step(model, env.pool, s, action, cfg.task, env.res)
    return s, _observe(env, s, cfg), reward, done, info


def _apply(pcfg):
    def apply(params, obs, prev_action, mask, hidden):
        return pointnav.step(params, obs["depth"], obs["pointgoal"], prev_action, mask, hidden,
                             pcfg)
    return apply


@functools.partial(jax.jit, static_argnames="cfg")
def initial_carry(env: Env, cfg: Programs, key) -> ppo.Carry:
    n = env.pool.start_pose.shape[0]
    s = jax.vmap(pt.reset, (0, 0, None))(env.pool, jax.random.split(key, n), env.res)
    return ppo.Carry(env=s, obs=_observe(env, s, cfg), prev_action=jnp.zeros(n, jnp.int32),
                     mask=jnp.zeros(n), hidden=pointnav.initial_state(n, cfg.policy))


@functools.partial(jax.jit, static_argnames="cfg", donate_argnums=(1, 2, 3))
def iteration(env: Env, params, opt_state, carry: ppo.Carry, key, cfg: Programs):
    """One collect + update round: (params, opt_state, carry, stats)."""
    apply = _apply(cfg.policy)
    k1, k2 = jax.random.split(key)
    carry, rollout, info = ppo.collect(apply, params, lambda s, a: _env_step(env, cfg, s, a),
                                       carry, k1, cfg.ppo.rollout_steps)
    params, opt_state, stats = ppo.update(params, opt_state, rollout, k2, apply,
                                          ppo.optimizer(cfg.ppo), cfg.ppo)
    ended = rollout.done.sum()
    stats.update({
        "episodes": ended, "reward/mean": rollout.reward.mean(),
        "nav/success": info["success"].sum() / jnp.maximum(ended, 1),
        "nav/spl": info["spl"].sum() / jnp.maximum(ended, 1),
        "nav/collisions": info["blocked"].mean(),
        "nav/stop_fraction": (rollout.action == pt.STOP).mean()})
    return params, opt_state, carry, stats


def evaluate(params, env: Env, cfg: Programs, sampled: bool = False) -> dict:
    """The policy on every pool episode of ``env``'s houses, once each: argmax actions (as
    VLFM drives with it), or with ``sampled`` actions drawn from its distribution (as
    habitat-baselines evaluates; a fixed key per pool episode, so reproducible).

    Returns {"success": (B, E), "spl": (B, E)} NumPy arrays.
    """
    succ, spl = _evaluate(env, params, cfg, sampled)
    return {"success": np.asarray(succ), "spl": np.asarray(spl)}


@functools.partial(jax.jit, static_argnames=("cfg", "sampled"))
def _evaluate(env: Env, params, cfg: Programs, sampled: bool):
    """(success (B, E), spl (B, E)): the pool episodes one after another in one program
    (lax.map: a batch of B at a time keeps training's memory footprint)."""
    e = env.pool.start_pose.shape[1]
    succ, spl = jax.lax.map(lambda ep: _eval_episode(env, params, ep, cfg, sampled),
                            jnp.arange(e))
    return succ.T, spl.T


def _eval_episode(env: Env, params, ep, cfg: Programs, sampled: bool):
    """(success (B,), spl (B,)) of pool episode ``ep`` of every house, run to its end."""
    apply = _apply(cfg.policy)
    b = env.pool.start_pose.shape[0]
    s = jax.vmap(pt.start, (0, None, 0, None))(env.pool, ep,
                                                jax.random.split(jax.random.PRNGKey(0), b),
                                                env.res)
    carry = (s, _observe(env, s, cfg), jnp.zeros(b, jnp.int32), jnp.zeros(b),
             pointnav.initial_state(b, cfg.policy), jnp.zeros(b, bool), jnp.zeros(b),
             jnp.zeros(b), jax.random.fold_in(jax.random.PRNGKey(1), ep))

    def one(c, _):
        s, obs, prev, mask, h, ended, succ, spl, key = c
        logits, _, h = apply(params, obs, prev, mask, h)
        key, sub = jax.random.split(key)
        action = (jax.random.categorical(sub, logits) if sampled
                  else jnp.argmax(logits, -1)).astype(jnp.int32)
        s, obs, _, done, info = _env_step(env, cfg, s, action)
        first = done & ~ended  # the episode's own end; later ones are auto-reset episodes
        succ = jnp.where(first, info["success"].astype(jnp.float32), succ)
        spl = jnp.where(first, info["spl"], spl)
        return (s, obs, action, jnp.ones(b), h, ended | done, succ, spl, key), None

    c, _ = jax.lax.scan(one, carry, None, length=cfg.task.max_steps)
    return c[6], c[7]


def train(cfg: TrainConfig, out: str, progress: bool = True) -> dict:
    """Train (resuming from ``out``/checkpoints if present); returns the run's summary."""
    t_start = training.start(out, cfg)
    env = make_env(cfg, 0, cfg.envs)
    tx = ppo.optimizer(cfg.ppo)  # the same transformation ``iteration`` builds from cfg
    key = jax.random.PRNGKey(cfg.seed)
    if cfg.init:
        params, init_cfg = load_params(cfg.init)
        if init_cfg != cfg.policy:
            raise ValueError(f"--init {cfg.init} holds a {init_cfg} policy, not the {cfg.policy} "
                             f"this run trains")
    else:
        params = pointnav.init_params(key, cfg.policy)
    state = {"params": params, "opt_state": tx.init(params),
             "carry": initial_carry(env, cfg.programs, key), "key": key,
             "iteration": jnp.int32(0)}
    env = jax.device_put(env, jax.devices()[0])

    def step(state, _):
        key, sub = jax.random.split(state["key"])
        params, opt_state, carry, stats = iteration(env, state["params"], state["opt_state"],
                                                    state["carry"], sub, cfg.programs)
        return {"params": params, "opt_state": opt_state, "carry": carry, "key": key}, stats

    count = ("env_steps", cfg.envs * cfg.ppo.rollout_steps, "steps_per_s")
    done = training.run(
        out, state, step, iterations=cfg.iterations, minutes=cfg.minutes,
        checkpoint_every=cfg.checkpoint_every, t_start=t_start, count=count,
        postfix=lambda s: {"success": f"{s['nav/success']:.2f}", "spl": f"{s['nav/spl']:.2f}"},
        progress=progress)
    params = done.state["params"]
    summary = training.finish(
        out, lambda path: save_params(params, cfg.policy, path),
        ("nav/success", "nav/spl", "reward/mean", "loss/entropy"), done, count)
    if done.iterations >= cfg.iterations and cfg.eval_houses:
        held_out = jax.device_put(make_env(cfg, EVAL_HOUSE_OFFSET, cfg.eval_houses),
                                  jax.devices()[0])
        for prefix, sampled in (("eval/", False), ("eval/sampled_", True)):
            scores = evaluate(params, held_out, cfg.programs, sampled)
            summary.update({"eval/episodes": int(scores["success"].size),
                            prefix + "success": float(scores["success"].mean()),
                            prefix + "spl": float(scores["spl"].mean())})
    return training.write_summary(out, summary)


def config_from_args(args) -> TrainConfig:
    """TrainConfig of parsed ``add_arguments`` flags (None: TrainConfig's value); ValueError
    on bad values."""
    d = TrainConfig()
    args = training.with_defaults(
        args, envs=d.envs, iterations=d.iterations, minutes=d.minutes,
        eval_houses=d.eval_houses, init=d.init, rollout_steps=d.ppo.rollout_steps,
        input_size=d.policy.input_size, backbone=d.policy.backbone)
    try:
        width, height = (int(v) for v in args.resolution.lower().split("x"))
    except ValueError:
        raise ValueError(f"bad --resolution {args.resolution!r}: expected WxH") from None
    if min(width, height) < args.input_size:
        raise ValueError(f"--input-size {args.input_size} exceeds the sensor's "
                         f"{width}x{height}")
    if args.envs < 1 or args.minutes <= 0:
        raise ValueError("--envs and --minutes must be positive")
    if args.iterations < 0:
        raise ValueError("--iterations must not be negative (0 with --init: evaluate those "
                         "weights)")
    return TrainConfig(
        envs=args.envs, iterations=args.iterations, minutes=args.minutes,
        eval_houses=args.eval_houses, init=args.init,
        policy=pointnav.PointNavConfig(backbone=args.backbone, input_size=args.input_size),
        task=dataclasses.replace(d.task, camera=Camera(width=width, height=height)),
        ppo=dataclasses.replace(d.ppo, rollout_steps=args.rollout_steps))


if __name__ == "__main__":
    training.main(sys.modules[__name__])
