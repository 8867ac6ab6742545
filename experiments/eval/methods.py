"""The named methods: the paper's method, its baselines and ablations, and reference agents, as
values.

Each method is overrides of traced ``ManagerParams`` fields, and for the baselines that need one
the simulated VLM answering (``sims.vlm_kinds.VLM_KINDS``; None: the run's own VLM, which
may be a real one), never different code: all of them, and threshold sweeps on top,
run in one vmapped program over (method x episode) compiled once, on identical episodes. A
reference agent (``driver`` other than "agent") takes its actions from the simulator's ground
truth instead (``sims.reference_agents``), traced too (``EpisodeTruth.driver``), so it runs in
the same program on the same episodes; the method's agent still steps beside it, unheard.
``manager_params`` builds one method's parameters, ``stack_params`` the leading method axis.
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from sims.vlm_kinds import VLM_KINDS

if TYPE_CHECKING:
    from ofjax.manager import ManagerParams

# JAX and the manager are imported where the parameters are built: the method names (METHODS)
# are then cheap for the `ofjax` command's parser.


# Who chooses an episode's actions; ``EpisodeTruth.driver`` indexes these.
DRIVERS = ("agent", "gt_path", "gt_semantics", "random_actions")


@dataclasses.dataclass(frozen=True)
class Method:
    """vlm: a simulated backend of VLM_KINDS, or None for the run's VLM; manager: ManagerParams
    field -> value; doc; driver: one of DRIVERS; perception: ``sims.perception.PerceptionParams``
    field -> value, over the run's (an upper bound's perfect perception)."""

    vlm: str | None
    manager: dict
    doc: str
    driver: str = "agent"
    perception: dict = dataclasses.field(default_factory=dict)


# No misses, false detections, mask noise or verification errors, and the VLM's full answer.
PERFECT_PERCEPTION = {"vlm_quality": 1.0, "seg_miss": 0.0, "seg_false": 0.0,
                      "seg_mask_shift": 0.0, "verify_false_accept": 0.0,
                      "verify_false_reject": 0.0}


METHODS: dict[str, Method] = {
    "openfrontier": Method(None, {}, "the paper's method: u = p ĝ / d"),
    "exploration_only": Method("constant", {}, "p = 0.5 for every frontier: u = ĝ / d up to a "
                                               "constant, pure gain-driven exploration"),
    "nearest_frontier": Method("constant", {"w_prob": 0.0, "w_gain": 0.0},
                               "classic frontier exploration: u = 1 / d, the nearest frontier"),
    "random_frontier": Method("constant", {"w_random": 1.0},
                              "a random frontier: u' = r, a fixed per-frontier hash, so the "
                              "choice holds until the frontier is reached or dropped"),
    "no_gain": Method(None, {"w_gain": 0.0}, "ablation, ĝ = 1: u = p / d"),
    # VerifyAndSetTarget confirms when p > p_presence; every probability is >= 0 > -1.
    "no_verification": Method(None, {"p_presence": -1.0},
                              "ablation: every target hypothesis is accepted once its "
                              "viewpoint is reached (the VLM's answer is ignored)"),
    # _emergency fails once emergency_count >= n_emergency: with 0 the first empty frontier set
    # ends the episode (FAIL_NO_FRONTIERS), without rotations or g_min relaxation.
    "no_emergency": Method(None, {"n_emergency": 0},
                           "ablation: no emergency rotation; an empty frontier set ends the "
                           "episode"),
    "oracle_vlm": Method("oracle", {}, "upper bound: the VLM knows the geodesic progress "
                                       "toward the goal each frontier offers, and perception "
                                       "is perfect", perception=PERFECT_PERCEPTION),
    "gt_path": Method("constant", {}, "reference: the shortest path to the nearest view point "
                                      "of a goal instance, then STOP (SR about 1: a check of "
                                      "episodes, view points and metrics)", driver="gt_path"),
    "gt_semantics": Method(None, {}, "reference: the method explores until an instance of the "
                                     "goal has been in view, then takes the shortest path to "
                                     "the goal's nearest view point (of any instance, seen or "
                                     "not) and STOPs (ground-truth semantics with a planner)",
                           driver="gt_semantics"),
    "random_actions": Method("constant", {}, "reference: uniformly random habitat actions, "
                                             "STOP included (the floor)",
                             driver="random_actions"),
}

assert all(m.vlm in VLM_KINDS + (None,) and m.driver in DRIVERS for m in METHODS.values())


def method(name: str) -> Method:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; known methods: {', '.join(METHODS)}")
    return METHODS[name]


def manager_params(method_name: str, base: ManagerParams | None = None, **extra) -> ManagerParams:
    """``base`` (default: ``default_params()``) with ``method_name``'s overrides, then ``extra``.

    Each value takes its field's dtype and shape in ``base`` (int32 fields stay int32, so a
    stacked grid keeps one compilation; a batched base gets the value on every row). A
    non-integral value for an int32 field is an error rather than a silent truncation.
    """
    import jax.numpy as jnp
    import numpy as np

    from ofjax.manager import ManagerParams, default_params

    fields = tuple(f.name for f in dataclasses.fields(ManagerParams))
    overrides = {**method(method_name).manager, **extra}
    bad = [k for k in overrides if k not in fields]
    if bad:
        raise ValueError(f"unknown ManagerParams field {bad[0]!r}; known fields: "
                         f"{', '.join(fields)}")
    base = default_params() if base is None else base
    new = {}
    for k, v in overrides.items():
        old = getattr(base, k)
        value = np.asarray(v)
        if jnp.issubdtype(old.dtype, jnp.integer) and not np.all(np.mod(value, 1) == 0):
            raise ValueError(f"ManagerParams.{k} is {old.dtype}; got non-integral {v!r}")
        new[k] = jnp.broadcast_to(jnp.asarray(value, old.dtype), old.shape)
    return base.replace(**new)


def stack_params(params: list[ManagerParams]) -> ManagerParams:
    """Stack along a new leading axis (one row per entry) for ``jax.vmap(..., in_axes=0)``."""
    import jax
    import jax.numpy as jnp

    if not params:
        raise ValueError("stack_params needs at least one ManagerParams")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *params)
