"""policies.ppo: GAE against a NumPy reference, and recurrent PPO learning a memory task."""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from policies import ppo


def gae_np(reward, value, done, last_value, gamma, lam):
    t_len = reward.shape[0]
    adv = np.zeros_like(reward)
    nxt_adv = np.zeros_like(last_value)
    for t in reversed(range(t_len)):
        nxt_v = last_value if t == t_len - 1 else value[t + 1]
        keep = 1.0 - done[t]
        delta = reward[t] + gamma * keep * nxt_v - value[t]
        nxt_adv = delta + gamma * lam * keep * nxt_adv
        adv[t] = nxt_adv
    return adv, adv + value


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gae_matches_reference(seed):
    rng = np.random.default_rng(seed)
    t, n = 9, 5
    reward, value = rng.normal(size=(t, n)), rng.normal(size=(t, n))
    done, last = rng.random((t, n)) < 0.3, rng.normal(size=n)
    got = ppo.gae(jnp.asarray(reward), jnp.asarray(value), jnp.asarray(done), jnp.asarray(last),
                  0.99, 0.95)
    want = gae_np(reward, value, done.astype(float), last, 0.99, 0.95)
    for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), w, rtol=1e-5, atol=1e-5)


class TinyRecurrent(nn.Module):
    """obs (N, 2) -> LSTM(16) -> logits (N, 2), value (N,); forgets where mask is 0."""

    @nn.compact
    def __call__(self, obs, prev_action, mask, hidden):
        del prev_action
        h, c = jnp.split(hidden * mask[:, None], 2, axis=-1)
        (c, h), out = nn.OptimizedLSTMCell(16)((c, h), nn.Dense(16)(obs))
        return nn.Dense(2)(out), nn.Dense(1)(out)[:, 0], jnp.concatenate([h, c], -1)


def cue_env_step(state, action):
    """Two-step episodes: step 0 shows a cue bit, step 1 shows nothing and pays 1 for the
    action equal to the cue. Only a policy that remembers can beat 0.5 per episode."""
    t, cue, key = state
    reward = jnp.where(t == 1, (action == cue).astype(jnp.float32), 0.0)
    done = t == 1
    key, sub = jax.random.split(key)
    new_cue = jnp.where(done, jax.random.bernoulli(sub, shape=cue.shape).astype(jnp.int32), cue)
    t = jnp.where(done, 0, 1)
    return (t, new_cue, key), _cue_obs(t, new_cue), reward, done, {"reward": reward}


def _cue_obs(t, cue):
    return jnp.stack([jnp.where(t == 0, 2.0 * cue - 1.0, 0.0), (t == 0).astype(jnp.float32)], -1)


def test_recurrent_ppo_learns_to_remember_a_cue():
    n, cfg = 64, ppo.PPOConfig(rollout_steps=8, epochs=4, minibatches=2, lr=3e-3,
                               max_grad_norm=0.5, entropy_coef=0.0, gamma=0.9)
    net = TinyRecurrent()
    key = jax.random.PRNGKey(0)
    cue = jax.random.bernoulli(key, shape=(n,)).astype(jnp.int32)
    t0 = jnp.zeros(n, jnp.int32)
    hidden = jnp.zeros((n, 32))
    params = net.init(key, _cue_obs(t0, cue), t0, jnp.zeros(n), hidden)
    tx = ppo.optimizer(cfg)
    carry = ppo.Carry(env=(t0, cue, key), obs=_cue_obs(t0, cue), prev_action=t0,
                      mask=jnp.zeros(n), hidden=hidden)

    @jax.jit
    def iteration(params, opt_state, carry, key):
        k1, k2 = jax.random.split(key)
        carry, rollout, infos = ppo.collect(net.apply, params, cue_env_step, carry, k1,
                                            cfg.rollout_steps)
        params, opt_state, stats = ppo.update(params, opt_state, rollout, k2, net.apply, tx,
                                              cfg)
        return params, opt_state, carry, infos["reward"].sum() / (n * cfg.rollout_steps / 2)

    opt_state, scores = tx.init(params), []
    for k in jax.random.split(jax.random.PRNGKey(1), 150):
        params, opt_state, carry, score = iteration(params, opt_state, carry, k)
        scores.append(float(score))
    assert np.mean(scores[:5]) < 0.7  # starts near chance
    assert np.mean(scores[-10:]) > 0.95, scores[-10:]


def test_minibatches_must_divide_the_environments():
    r = ppo.Rollout(obs=jnp.zeros((2, 3, 1)), prev_action=jnp.zeros((2, 3), jnp.int32),
                    mask=jnp.ones((2, 3)), action=jnp.zeros((2, 3), jnp.int32),
                    logp=jnp.zeros((2, 3)), value=jnp.zeros((2, 3)), reward=jnp.zeros((2, 3)),
                    done=jnp.zeros((2, 3), bool), hidden=jnp.zeros((3, 4)),
                    last_value=jnp.zeros(3))
    cfg = ppo.PPOConfig(minibatches=2)
    with pytest.raises(ValueError, match="3 environments"):
        ppo.update({}, None, r, jax.random.PRNGKey(0), None, ppo.optimizer(cfg), cfg)


def test_update_reduces_the_loss_on_a_fixed_rollout():
    """Several epochs on one rollout must lower its PPO loss (a sign error would raise it)."""
    n = 8
    net = TinyRecurrent()
    key = jax.random.PRNGKey(3)
    cue = jax.random.bernoulli(key, shape=(n,)).astype(jnp.int32)
    t0 = jnp.zeros(n, jnp.int32)
    params = net.init(key, _cue_obs(t0, cue), t0, jnp.zeros(n), jnp.zeros((n, 32)))
    carry = ppo.Carry(env=(t0, cue, key), obs=_cue_obs(t0, cue), prev_action=t0,
                      mask=jnp.zeros(n), hidden=jnp.zeros((n, 32)))
    _, rollout, _ = ppo.collect(net.apply, params, cue_env_step, carry, key, 6)
    cfg = ppo.PPOConfig(epochs=8, minibatches=1, lr=1e-2, max_grad_norm=10.0)
    adv, ret = ppo.gae(rollout.reward, rollout.value, rollout.done, rollout.last_value,
                       cfg.gamma, cfg.gae_lambda)
    before, _ = ppo.loss(params, net.apply, rollout, adv, ret, cfg)
    tx = ppo.optimizer(cfg)
    new, _, stats = ppo.update(params, tx.init(params), rollout, key, net.apply, tx, cfg)
    after, _ = ppo.loss(new, net.apply, rollout, adv, ret, cfg)
    assert float(after) < float(before)
    assert set(stats) >= {"loss/policy", "loss/value", "loss/entropy", "grad_norm"}
    # The stored log-probabilities are the collecting policy's: zero KL before any update.
    _, s0 = ppo.loss(params, net.apply, rollout, adv, ret, cfg)
    assert abs(float(s0["loss/approx_kl"])) < 1e-6

