"""An agent of your own on the batched ObjectNav houses:

  ofjax run --agent examples/my_agent.py:make_agent --episodes 64

``make_agent(env)`` gets the ``sims.objectnav.ObjectNav`` of the run and returns an object with
``init(key, obs)`` and ``act(state, obs) -> (state, action)``, pure JAX written for one episode
(the run vmaps and jits them). This one is reactive: it walks ahead while the middle of its
depth image is clear, turns a random way where it is not, and calls STOP once the simulated
segmenter (the env's ``simulated_perception``, as a detector on a robot would be) shows the
goal within 1 m.
"""
import jax
import jax.numpy as jnp
from flax import struct

STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3


@struct.dataclass
class State:
    key: jax.Array


class ReactiveAgent:
    def __init__(self, env, clearance_m: float = 0.6, stop_m: float = 1.0):
        self.perception = env.simulated_perception
        self.clearance_m, self.stop_m = clearance_m, stop_m

    def init(self, key, obs) -> State:
        return State(key=key)

    def act(self, state: State, obs):
        key, coin = jax.random.split(state.key)
        h, w = obs.depth.shape
        ahead = obs.depth[h // 3: 2 * h // 3, w // 3: 2 * w // 3]
        blocked = jnp.any((ahead > 0) & (ahead < self.clearance_m))
        goal = self.perception.target_masks(obs) > 0
        at_goal = jnp.any(goal & (obs.depth > 0) & (obs.depth < self.stop_m))
        turn = jnp.where(jax.random.bernoulli(coin), TURN_LEFT, TURN_RIGHT)
        action = jnp.where(at_goal, STOP, jnp.where(blocked, turn, MOVE_FORWARD))
        return State(key=key), action.astype(jnp.int32)


def make_agent(env) -> ReactiveAgent:
    return ReactiveAgent(env)
