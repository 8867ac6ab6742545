"""Recurrent PPO (habitat-baselines' DD-PPO update on one device), as pure functions.

The policy is any ``apply(params, obs, prev_action, mask, hidden) -> (logits (N, A), value (N,),
hidden)`` for one step of N environments; ``mask`` is 0 where an episode starts (the recurrent
state and the previous action are then forgotten by the policy itself, as habitat's are).

A rollout is T steps of N environments collected by the caller; the update re-runs the policy
over whole sequences (minibatches split the environments, never time, so the recurrent state is
rebuilt from the rollout's first hidden state exactly as it was collected), with GAE advantages,
the clipped surrogate, habitat's clipped value loss and an entropy bonus.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO settings; defaults are habitat-baselines' DD-PPO PointNav ones.

    Attributes:
      rollout_steps: T, steps per environment between updates (``num_steps``).
      epochs: passes over a rollout (``ppo_epoch``).
      minibatches: groups of environments per epoch (``num_mini_batch``).
      clip: epsilon of the clipped surrogate and of the value clip (``clip_param``).
      value_coef, entropy_coef: loss weights.
      lr, adam_eps: Adam settings.  max_grad_norm: global gradient-norm clip.
      gamma: discount.  gae_lambda: GAE's lambda (habitat's ``tau``).
      normalize_advantage: standardise advantages per minibatch (habitat: off for PointNav).
    """

    rollout_steps: int = 64
    epochs: int = 2
    minibatches: int = 2
    clip: float = 0.2
    value_coef: float = 0.5
    entropy_coef: float = 0.01
    lr: float = 2.5e-4
    adam_eps: float = 1e-5
    max_grad_norm: float = 0.2
    gamma: float = 0.99
    gae_lambda: float = 0.95
    normalize_advantage: bool = False


def optimizer(cfg: PPOConfig) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm),
                       optax.adam(cfg.lr, eps=cfg.adam_eps))


@struct.dataclass
class Rollout:
    """T steps of N environments, time-major.

    Attributes:
      obs: pytree of (T, N, ...) observations the actions were chosen on.
      prev_action: (T, N) int32 action before step t (anything where mask is 0).
      mask: (T, N) float32, 0 where step t is an episode's first.
      action: (T, N) int32.  logp: (T, N) log-probability of the action when collected.
      value: (T, N) critic value when collected.  reward: (T, N).
      done: (T, N) bool, the episode ended with step t (no bootstrap across it).
      hidden: (N, ...) recurrent state before step 0.
      last_value: (N,) critic value of the state after step T - 1.
    """

    obs: object
    prev_action: jax.Array
    mask: jax.Array
    action: jax.Array
    logp: jax.Array
    value: jax.Array
    reward: jax.Array
    done: jax.Array
    hidden: jax.Array
    last_value: jax.Array


def gae(reward, value, done, last_value, gamma: float, lam: float):
    """Generalised advantage estimates and returns, (T, N) each.

    A_t = delta_t + gamma lam (1 - done_t) A_{t+1}, delta_t = r_t + gamma (1 - done_t) V_{t+1}
    - V_t, with V_T = last_value; returns = A + V.
    """
    keep = 1.0 - done.astype(jnp.float32)
    next_value = jnp.concatenate([value[1:], last_value[None]], 0)
    delta = reward + gamma * keep * next_value - value

    def back(adv, x):
        d, k = x
        adv = d + gamma * lam * k * adv
        return adv, adv

    _, adv = jax.lax.scan(back, jnp.zeros_like(last_value), (delta, keep), reverse=True)
    return adv, adv + value


def sample_action(key, logits):
    """(action (N,) int32, log-probability (N,)) drawn from categorical logits (N, A)."""
    action = jax.random.categorical(key, logits).astype(jnp.int32)
    return action, _logp(logits, action)


def _logp(logits, action):
    return jnp.take_along_axis(jax.nn.log_softmax(logits), action[..., None], -1)[..., 0]


@struct.dataclass
class Carry:
    """Where the next rollout starts: batched environment state, its current observation, and
    the policy's inputs beside it (prev_action (N,), mask (N,), hidden (N, ...))."""

    env: object
    obs: object
    prev_action: jax.Array
    mask: jax.Array
    hidden: jax.Array


def collect(apply, params, env_step, carry: Carry, key, steps: int):
    """``steps`` steps of sampling and stepping, in one scan: (carry, Rollout, infos).

    ``env_step(env_state, action) -> (env_state, obs, reward, done, info)`` steps all N
    environments (auto-resetting finished ones); ``infos`` stacks each step's ``info`` (T, N).
    """
    def one(c: Carry, k):
        logits, value, hidden = apply(params, c.obs, c.prev_action, c.mask, c.hidden)
        action, logp = sample_action(k, logits)
        env, obs, reward, done, info = env_step(c.env, action)
        nxt = Carry(env=env, obs=obs, prev_action=action,
                    mask=1.0 - done.astype(jnp.float32), hidden=hidden)
        return nxt, (c.obs, c.prev_action, c.mask, action, logp, value, reward, done, info)

    final, xs = jax.lax.scan(one, carry, jax.random.split(key, steps))
    obs, prev_action, mask, action, logp, value, reward, done, infos = xs
    _, last_value, _ = apply(params, final.obs, final.prev_action, final.mask, final.hidden)
    rollout = Rollout(obs=obs, prev_action=prev_action, mask=mask, action=action, logp=logp,
                      value=value, reward=reward.astype(jnp.float32), done=done,
                      hidden=carry.hidden, last_value=last_value)
    return final, rollout, infos


def unroll(apply, params, obs, prev_action, mask, hidden):
    """The policy over T steps from ``hidden``: (logits (T, N, A), value (T, N))."""
    def one(h, x):
        o, pa, m = x
        logits, value, h = apply(params, o, pa, m, h)
        return h, (logits, value)

    _, (logits, value) = jax.lax.scan(one, hidden, (obs, prev_action, mask))
    return logits, value


def loss(params, apply, r: Rollout, adv, ret, cfg: PPOConfig):
    """(total loss, stats) of one minibatch of environments (all T steps)."""
    logits, value = unroll(apply, params, r.obs, r.prev_action, r.mask, r.hidden)
    if cfg.normalize_advantage:
        adv = (adv - adv.mean()) / (adv.std() + 1e-5)
    logp = _logp(logits, r.action)
    ratio = jnp.exp(logp - r.logp)
    surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv)
    clipped = r.value + jnp.clip(value - r.value, -cfg.clip, cfg.clip)
    value_loss = 0.5 * jnp.maximum((value - ret) ** 2, (clipped - ret) ** 2).mean()
    p = jax.nn.softmax(logits)
    entropy = -(p * jax.nn.log_softmax(logits)).sum(-1).mean()
    policy_loss = -surrogate.mean()
    total = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy
    stats = {"loss/policy": policy_loss, "loss/value": value_loss, "loss/entropy": entropy,
             "loss/approx_kl": (r.logp - logp).mean(),
             "loss/clip_fraction": (jnp.abs(ratio - 1) > cfg.clip).mean()}
    return total, stats


def update(params, opt_state, r: Rollout, key, apply, tx: optax.GradientTransformation,
           cfg: PPOConfig):
    """``cfg.epochs`` passes of ``cfg.minibatches`` gradient steps over a rollout.

    Returns (params, opt_state, stats averaged over the steps). N must divide into
    ``cfg.minibatches`` equal groups.
    """
    n = r.action.shape[1]
    if n % cfg.minibatches:
        raise ValueError(f"{n} environments do not split into {cfg.minibatches} minibatches")
    adv, ret = gae(r.reward, r.value, r.done, r.last_value, cfg.gamma, cfg.gae_lambda)
    grad_fn = jax.grad(loss, has_aux=True)

    def take(env_idx):
        """The minibatch of these environments: axis 1 of time-major leaves, 0 of hidden."""
        sel = lambda x: jnp.take(x, env_idx, axis=1)  # noqa: E731
        mb = r.replace(obs=jax.tree.map(sel, r.obs), prev_action=sel(r.prev_action),
                       mask=sel(r.mask), action=sel(r.action), logp=sel(r.logp),
                       value=sel(r.value), reward=sel(r.reward), done=sel(r.done),
                       hidden=jnp.take(r.hidden, env_idx, axis=0),
                       last_value=jnp.take(r.last_value, env_idx, axis=0))
        return mb, sel(adv), sel(ret)

    def step(carry, env_idx):
        params, opt_state = carry
        mb, a, g = take(env_idx)
        grads, stats = grad_fn(params, apply, mb, a, g, cfg)
        updates, opt_state = tx.update(grads, opt_state, params)
        stats["grad_norm"] = optax.tree.norm(grads)
        return (optax.apply_updates(params, updates), opt_state), stats

    def epoch(carry, k):
        groups = jax.random.permutation(k, n).reshape(cfg.minibatches, -1)
        return jax.lax.scan(step, carry, groups)

    (params, opt_state), stats = jax.lax.scan(epoch, (params, opt_state),
                                              jax.random.split(key, cfg.epochs))
    return params, opt_state, jax.tree.map(jnp.mean, stats)
