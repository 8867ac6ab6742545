"""Global frontier manager: Algorithm 1 (Global Target Management) over fixed slots.

The global frontier set F, the cleared set C and the object hypotheses live in fixed-size arrays
with validity masks. Each helper of Algorithm 1 is a small pure function of (state, inputs,
params); `manager_step` composes them for one agent step. Every threshold is a traced field of
`ManagerParams`, so a grid of settings is one more vmap with a single compilation.

Single episode; vmap outside. Positions in metres (world frame, z up), angles in radians, gains
in m^3. Distances between the robot and frontiers are planar (xy): the robot moves in the plane.
Tie-breaking is always "lowest slot first" so the NumPy reference can match it exactly.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from ofjax import objects as objs

EXPLORE, VIEWPOINT, ROTATION = 0, 1, 2  # frontier kinds
FAIL_NONE, FAIL_NO_FRONTIERS = 0, 1  # failure codes
FAR = 1e9  # d_prev after a (re)selection: the first step always counts as progress
MIN_DIST = 1e-3  # utility denominator floor [m]: u = g / max(d, MIN_DIST)
# The random score r of a frontier hashes its xy quantised to 1/8 m cells: a power of two, so the
# quantisation x * 8 is exact in float32 and in the float64 reference alike.
SCORE_CELLS_PER_M = 8.0


@struct.dataclass
class ManagerParams:
    """Manager thresholds, all traced scalars (paper appendix parameter table unless noted)."""

    tau_merge: jax.Array  # τ_merge [m]: merge when d = |Δp|_xy + α (1 - cos Δheading) < τ_merge
    alpha: jax.Array  # α: our reading, the weight of the heading term in the merge distance
    r_clear: jax.Array  # r_clear [m]: frontiers this close to a cleared position are pruned
    r_near: jax.Array  # r_near [m]: a frontier this close to the robot is reached
    r_goal: jax.Array  # r_goal [m]: STOP this close to the confirmed target x*
    t_stall: jax.Array  # T_stall [steps] (int32): drop after this many non-progress steps
    eps_stall: jax.Array  # ε_stall [m]: minimum decrease of d per step that counts as progress
    p_presence: jax.Array  # p_presence: the VLM presence probability must exceed it
    g_min: jax.Array  # g^min [m^3]: proposals with smaller gain are ignored (times g_min_scale)
    n_emergency: jax.Array  # n_emergency (int32): emergency rotation rounds before no_frontiers
    r_sep: jax.Array  # r_sep [m]: viewpoint offset before the object (public code: 0.7)
    r_obj_merge: jax.Array  # [m]: detections merge into a hypothesis this close (public code)
    yaw_tol: jax.Array  # [rad]: a rotation frontier is reached when |yaw error| < yaw_tol (ours)
    # SelectBest's utility, generalised so that the baselines and ablations are values, not code
    # (ours): u = p^w_prob * ĝ^w_gain / max(d, MIN_DIST)^w_dist, then
    # u' = (1 - w_random) u + w_random r with r in [0, 1) the frontier's fixed random score.
    # All 1, 1, 1, 0 is the paper's u = p ĝ / d; 0, 0, 1, 0 nearest frontier; w_random = 1 a
    # random frontier. Between 0 and 1 w_random mixes scores of different units (u in m^2): only
    # its ends are methods.
    w_prob: jax.Array  # exponent of the VLM relevance p
    w_gain: jax.Array  # exponent of the information gain ĝ
    w_dist: jax.Array  # exponent of the planar distance d
    w_random: jax.Array  # weight of the random score r, in [0, 1]
    # The paper's "prediction interval" [steps] (int32): detection + set-of-marks query every
    # this many steps. Read by the agent (``ofjax.agent.wants_keyframe``), kept here so that it
    # sweeps with the thresholds in one program.
    keyframe_interval: jax.Array


def default_params() -> ManagerParams:
    """The paper's settings (appendix table) and the public code's where the paper has none."""
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    i = lambda v: jnp.asarray(v, jnp.int32)  # noqa: E731
    return ManagerParams(
        tau_merge=f(1.8), alpha=f(10.0), r_clear=f(0.5), r_near=f(0.2), r_goal=f(1.0),
        t_stall=i(15), eps_stall=f(0.1), p_presence=f(0.7), g_min=f(0.5), n_emergency=i(3),
        r_sep=f(0.7), r_obj_merge=f(0.5), yaw_tol=f(0.3),
        w_prob=f(1.0), w_gain=f(1.0), w_dist=f(1.0), w_random=f(0.0), keyframe_interval=i(6),
    )


@dataclasses.dataclass(frozen=True)
class ManagerConfig:
    """Static capacities (they decide shapes)."""

    max_frontiers: int = 32  # F frontier slots
    max_cleared: int = 64  # C cleared positions, a ring buffer (oldest overwritten)
    max_objects: int = 8  # X object hypotheses

    def __post_init__(self):
        if self.max_frontiers < 3:
            raise ValueError("max_frontiers must hold the 3 emergency rotation frontiers")


@struct.dataclass
class ManagerState:
    """One episode's manager state."""

    pos: jax.Array  # (F, 3) float32 frontier position [m]
    heading: jax.Array  # (F,) float32 frontier yaw [rad]
    gain: jax.Array  # (F,) float32 information gain ĝ [m^3]
    prob: jax.Array  # (F,) float32 VLM relevance p in [0, 1]
    rand: jax.Array  # (F,) float32 random score r in [0, 1) (`position_score` when created)
    kind: jax.Array  # (F,) int32 EXPLORE / VIEWPOINT / ROTATION
    obj: jax.Array  # (F,) int32 linked object slot of a viewpoint, else -1
    valid: jax.Array  # (F,) bool slot in use
    cleared_pos: jax.Array  # (C, 3) float32 cleared / dropped frontier positions [m]
    cleared_valid: jax.Array  # (C,) bool
    cleared_next: jax.Array  # () int32 ring-buffer write index
    objects: objs.ObjectSet  # X object hypotheses (pos (X,3), count, valid, rejected (X,))
    selected: jax.Array  # () int32 selected frontier slot, -1 none
    stall: jax.Array  # () int32 consecutive non-progress steps on the selected frontier
    d_prev: jax.Array  # () float32 previous robot -> selected distance [m]
    has_target: jax.Array  # () bool target confirmed
    target: jax.Array  # (3,) float32 confirmed target x* [m]
    done: jax.Array  # () bool episode over (STOP)
    failure: jax.Array  # () int32 FAIL_NONE / FAIL_NO_FRONTIERS
    emergency_count: jax.Array  # () int32 emergency rotation rounds since exploration stopped
    g_min_scale: jax.Array  # () float32 factor on g_min, halved per fruitless emergency round
    vlm_presence_queries: jax.Array  # () int32 VerifyAndSetTarget queries made


@struct.dataclass
class StepInputs:
    """What one agent step gives the manager (K proposals, M object detections)."""

    robot_pose: jax.Array  # (3,) [x, y, yaw] after the previous action [m, rad]
    keyframe: jax.Array  # () bool frontier proposals are fresh this step
    prop_pos: jax.Array  # (K, 3) proposal positions [m]
    prop_heading: jax.Array  # (K,) proposal yaw [rad]
    prop_gain: jax.Array  # (K,) proposal gain [m^3]
    prop_prob: jax.Array  # (K,) proposal VLM relevance
    prop_valid: jax.Array  # (K,) bool
    obj_pos: jax.Array  # (M, 3) target centroids from the segmenter [m]
    obj_valid: jax.Array  # (M,) bool
    presence_p: jax.Array  # () VLM presence probability on the current view
    arrived: jax.Array  # () bool controller: at the closest reachable point to its goal
    unreachable: jax.Array  # () bool controller: its goal cannot be planned to


def init_state(cfg: ManagerConfig) -> ManagerState:
    """Empty frontier, cleared and object sets; Algorithm 1's initialisation."""
    f, c = cfg.max_frontiers, cfg.max_cleared
    return ManagerState(
        pos=jnp.zeros((f, 3), jnp.float32), heading=jnp.zeros((f,), jnp.float32),
        gain=jnp.zeros((f,), jnp.float32), prob=jnp.zeros((f,), jnp.float32),
        rand=jnp.zeros((f,), jnp.float32),
        kind=jnp.zeros((f,), jnp.int32), obj=jnp.full((f,), -1, jnp.int32),
        valid=jnp.zeros((f,), bool),
        cleared_pos=jnp.zeros((c, 3), jnp.float32), cleared_valid=jnp.zeros((c,), bool),
        cleared_next=jnp.int32(0), objects=objs.empty_objects(cfg.max_objects),
        selected=jnp.int32(-1), stall=jnp.int32(0), d_prev=jnp.float32(FAR),
        has_target=jnp.bool_(False), target=jnp.zeros((3,), jnp.float32),
        done=jnp.bool_(False), failure=jnp.int32(FAIL_NONE),
        emergency_count=jnp.int32(0), g_min_scale=jnp.float32(1.0),
        vlm_presence_queries=jnp.int32(0),
    )


def wrap(angle: jax.Array) -> jax.Array:
    """Angle wrapped to [-pi, pi)."""
    return jnp.mod(angle + jnp.pi, 2 * jnp.pi) - jnp.pi


def _xy_dist(points: jax.Array, p: jax.Array) -> jax.Array:
    """Planar distance from points (..., >=2) to p (>=2,) [m]."""
    return jnp.linalg.norm(points[..., :2] - p[:2], axis=-1)


def _fmix32(h: jax.Array) -> jax.Array:
    """MurmurHash3's 32-bit finaliser on uint32 (wrapping products, as in the reference)."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def position_score(pos: jax.Array) -> jax.Array:
    """Deterministic pseudo-random r in [0, 1) of a position (..., >=2) [m], float32.

    A hash of the xy cell (1 / SCORE_CELLS_PER_M m) in integer arithmetic, so the NumPy
    reference reproduces it bit for bit; no key: an episode's random frontier agent is a function
    of what it saw, like every other method. The top 24 bits make r exact in float32.
    """
    q = jnp.floor(pos[..., :2] * SCORE_CELLS_PER_M).astype(jnp.int32)
    u = jax.lax.bitcast_convert_type(q, jnp.uint32)
    h = _fmix32(u[..., 0] ^ _fmix32(u[..., 1] + jnp.uint32(0x9E3779B9)))
    return (h >> 8).astype(jnp.float32) * jnp.float32(2.0 ** -24)


def _pow(x: jax.Array, w: jax.Array) -> jax.Array:
    """x^w with x^1 = x bit for bit (the paper's utility must not depend on pow's rounding) and
    0^0 = 1 (jnp.power's, so w = 0 removes a factor even where it is 0)."""
    return jnp.where(w == 1.0, x, jnp.power(x, w))


def _where_tree(cond, new, old):
    """Select between two pytrees of equal structure."""
    return jax.tree.map(lambda a, b: jnp.where(cond, a, b), new, old)


def _at(i, n: int, do) -> jax.Array:
    """(n,) bool mask of slot i when `do`. Masked writes instead of scatters: they stay
    elementwise under vmap, which keeps the batched programs small to compile."""
    return (jnp.arange(n) == i) & do


def _put(arr: jax.Array, mask: jax.Array, value) -> jax.Array:
    """arr with value written where mask (mask over the leading axis)."""
    return jnp.where(mask.reshape(mask.shape + (1,) * (arr.ndim - 1)), value, arr)


def _write_slot(s: ManagerState, i, do, pos, heading, gain, prob, kind, obj,
                rand=None) -> ManagerState:
    """Write a frontier into slot i when `do` (and unselect it if it held the selected one).
    Its random score is `rand`, by default that of its position (a new frontier)."""
    m = _at(i, s.valid.shape[0], do)
    rand = position_score(pos) if rand is None else rand
    return s.replace(
        pos=_put(s.pos, m, pos), heading=_put(s.heading, m, heading), gain=_put(s.gain, m, gain),
        prob=_put(s.prob, m, prob), rand=_put(s.rand, m, rand), kind=_put(s.kind, m, kind),
        obj=_put(s.obj, m, obj),
        valid=s.valid | m, selected=jnp.where(do & (s.selected == i), -1, s.selected),
    )


def _clear_slot(s: ManagerState, i, do) -> ManagerState:
    """Remove frontier i and record its position in the cleared ring buffer, when `do`."""
    c = s.cleared_next
    m = _at(c, s.cleared_valid.shape[0], do)
    return s.replace(
        valid=s.valid & ~_at(i, s.valid.shape[0], do),
        cleared_pos=_put(s.cleared_pos, m, s.pos[i]),
        cleared_valid=s.cleared_valid | m,
        cleared_next=jnp.where(do, (c + 1) % s.cleared_valid.shape[0], c),
    )


def _slot_for(s: ManagerState, g_new) -> tuple[jax.Array, jax.Array]:
    """Slot for a new frontier of score g_new: the first free one, else the exploration frontier
    with the lowest g = p * gain if g_new beats it (viewpoints and rotations are never evicted).

    Eviction keeps p * gain whatever SelectBest's weights: it is a memory policy, not a choice of
    goal, and one policy for every method keeps the ablations about selection alone. Its weighted
    form would break them: with w_prob = w_gain = 0 every g is 1 and a full set takes nothing new.
    It only acts once all F slots are in use.

    Returns (slot () int32, ok () bool).
    """
    free = ~s.valid
    g = jnp.where(s.valid & (s.kind == EXPLORE), s.prob * s.gain, jnp.inf)
    weakest = jnp.argmin(g)
    has_free = jnp.any(free)
    slot = jnp.where(has_free, jnp.argmax(free), weakest)
    return slot.astype(jnp.int32), has_free | (g_new > g[weakest])


def merge_distance(pos_a, heading_a, pos_b, heading_b, alpha) -> jax.Array:
    """d = |p_a - p_b|_xy + alpha (1 - cos(heading_a - heading_b)), broadcasting [m]."""
    return (jnp.linalg.norm(pos_a[..., :2] - pos_b[..., :2], axis=-1)
            + alpha * (1.0 - jnp.cos(heading_a - heading_b)))


def merge_update(s: ManagerState, prop_pos, prop_heading, prop_gain, prop_prob, prop_valid,
                 params: ManagerParams) -> ManagerState:
    """MergeUpdate(F, proposals, tau_merge): fold K proposals into the frontier set, in order.

    A proposal with gain below g_min * g_min_scale is ignored (the relaxable filtering threshold).
    One whose merge distance to the nearest exploration frontier is < tau_merge replaces it (the
    newer observation); else it takes the first free slot; with none free it evicts the weakest
    exploration frontier if its own g = p * gain is larger, else it is discarded.

    Args: prop_pos (K, 3) [m], prop_heading (K,) [rad], prop_gain (K,) [m^3], prop_prob (K,),
      prop_valid (K,) bool.
    """

    def one(s, prop):
        pos, heading, gain, prob, ok = prop
        ok = ok & (gain >= params.g_min * s.g_min_scale)
        d = merge_distance(s.pos, s.heading, pos, heading, params.alpha)
        d = jnp.where(s.valid & (s.kind == EXPLORE), d, jnp.inf)
        near = jnp.argmin(d).astype(jnp.int32)
        merge = d[near] < params.tau_merge
        slot, room = _slot_for(s, prob * gain)
        slot = jnp.where(merge, near, slot)
        # A merge refreshes the same frontier: keep it selected, unlike an eviction, and keep its
        # random score r, or a random-frontier agent would re-draw its goal at every keyframe.
        keep_sel = merge & (s.selected == near)
        rand = jnp.where(merge, s.rand[near], position_score(pos))
        new = _write_slot(s, slot, ok & (merge | room), pos, heading, gain, prob, EXPLORE, -1,
                          rand)
        return new.replace(selected=jnp.where(keep_sel, s.selected, new.selected)), None

    props = (prop_pos.astype(jnp.float32), prop_heading.astype(jnp.float32),
             prop_gain.astype(jnp.float32), prop_prob.astype(jnp.float32), prop_valid)
    s, _ = jax.lax.scan(one, s, props)
    return s


def prune(s: ManagerState, params: ManagerParams) -> ManagerState:
    """Prune(F, C, r_clear): drop exploration frontiers within r_clear (xy) of a cleared position.

    Viewpoint and rotation frontiers are exempt: both sit where the robot must go regardless of
    what was cleared there before (a viewpoint lost here would lose its object for good).
    """
    d = jnp.linalg.norm(s.pos[:, None, :2] - s.cleared_pos[None, :, :2], axis=-1)  # (F, C)
    near = jnp.any((d < params.r_clear) & s.cleared_valid[None, :], axis=1)
    drop = s.valid & (s.kind == EXPLORE) & near
    return s.replace(valid=s.valid & ~drop,
                     selected=jnp.where((s.selected >= 0) & drop[s.selected], -1, s.selected))


def insert_objects(s: ManagerState, obj_pos, obj_valid, robot_pos,
                   params: ManagerParams) -> ManagerState:
    """InsertViewpointIfAny: absorb detections, then give each active hypothesis a viewpoint.

    Active = valid, not rejected, without a viewpoint frontier yet, and no target confirmed. The
    viewpoint (kind VIEWPOINT, linked to its object slot) takes a free slot or evicts the weakest
    exploration frontier; with neither it waits for a later step.

    Args: obj_pos (M, 3) [m], obj_valid (M,) bool, robot_pos (3,) [m] (xy used).
    """
    s = s.replace(objects=objs.absorb(s.objects, obj_pos, obj_valid, params.r_obj_merge))

    def one(s, x):
        o = s.objects
        has_vp = jnp.any(s.valid & (s.kind == VIEWPOINT) & (s.obj == x))
        want = o.valid[x] & ~o.rejected[x] & ~has_vp & ~s.has_target
        vp_pos, vp_heading = objs.viewpoint_pose(o.pos[x], robot_pos, params.r_sep)
        slot, room = _slot_for(s, jnp.inf)
        return _write_slot(s, slot, want & room, vp_pos, vp_heading, 1.0, 1.0, VIEWPOINT, x), None

    s, _ = jax.lax.scan(one, s, jnp.arange(s.objects.valid.shape[0], dtype=jnp.int32))
    return s


def _emergency(s: ManagerState, robot_pose, params: ManagerParams, empty) -> ManagerState:
    """Emergency rotation when the frontier set is `empty` (appendix).

    Round k inserts three rotation frontiers (g = 1 at the robot, headings yaw + pi/2, yaw - pi/2,
    yaw + pi) into slots 0-2 (all free). Reaching an empty set again with a round already spent
    means that round's rotations are gone and nothing new came: halve g_min_scale before the next
    round. After n_emergency rounds the episode ends with FAIL_NO_FRONTIERS; n_emergency = 0 is
    the ablation without emergency rotation: the first empty set ends the episode.
    """
    fail = empty & (s.emergency_count >= params.n_emergency)
    rotate = empty & ~fail
    s = s.replace(
        g_min_scale=jnp.where(rotate & (s.emergency_count > 0), 0.5 * s.g_min_scale,
                              s.g_min_scale),
        emergency_count=s.emergency_count + rotate.astype(jnp.int32),
        done=s.done | fail, failure=jnp.where(fail, FAIL_NO_FRONTIERS, s.failure),
    )
    x, y, yaw = robot_pose[0], robot_pose[1], robot_pose[2]
    for k, turn in enumerate((jnp.pi / 2, -jnp.pi / 2, jnp.pi)):
        pos = jnp.stack([x, y, 0.0]).astype(jnp.float32)
        s = _write_slot(s, k, rotate, pos, wrap(yaw + turn), 1.0, 1.0, ROTATION, -1)
    return s


def select_best(s: ManagerState, robot_pose, params: ManagerParams):
    """SelectBest(F, p_r): the frontier of highest u = p * gain / max(d_xy, 1e-3).

    Generalised by the weights of ManagerParams: u = p^w_prob * gain^w_gain / max(d, 1e-3)^w_dist
    and u' = (1 - w_random) u + w_random r (r: the frontier's random score); the defaults give the
    paper's u exactly.
    Viewpoints come first (their utility is "effectively infinite") whatever the weights: every
    method verifies what it detects; among them the same u' decides.
    A surviving exploration frontier ends any emergency (count and g_min_scale reset); an empty set
    starts an emergency round. A change of selection resets stall and d_prev. With a confirmed
    target or after termination nothing is selected.

    Args: robot_pose (3,) [x, y, yaw]. Returns (state, ok () bool: something to steer to).
    """
    explore = jnp.any(s.valid & (s.kind == EXPLORE))
    s = s.replace(emergency_count=jnp.where(explore, 0, s.emergency_count),
                  g_min_scale=jnp.where(explore, 1.0, s.g_min_scale))
    searching = ~s.done & ~s.has_target
    s = _emergency(s, robot_pose, params, searching & ~jnp.any(s.valid))
    searching = searching & ~s.done

    d = jnp.maximum(_xy_dist(s.pos, robot_pose), MIN_DIST)
    u = (_pow(s.prob, params.w_prob) * _pow(s.gain, params.w_gain)) / _pow(d, params.w_dist)
    u = (1.0 - params.w_random) * u + params.w_random * s.rand
    vp = s.valid & (s.kind == VIEWPOINT)
    cand = jnp.where(jnp.any(vp), vp, s.valid) & searching
    best = jnp.where(jnp.any(cand), jnp.argmax(jnp.where(cand, u, -jnp.inf)), -1)
    best = jnp.where(searching, best, s.selected).astype(jnp.int32)
    changed = best != s.selected
    s = s.replace(selected=best, stall=jnp.where(changed, 0, s.stall),
                  d_prev=jnp.where(changed, FAR, s.d_prev).astype(jnp.float32))
    return s, (searching & (best >= 0)) | (s.has_target & ~s.done)


def _progress(s: ManagerState, robot_pose, arrived, unreachable, params: ManagerParams):
    """HandleProgress on the selected frontier: (tracking, slot i, distance d, stall count,
    drop, reached), all () (see ``after_step``)."""
    tracking = ~s.done & (s.selected >= 0) & ~s.has_target
    i = jnp.maximum(s.selected, 0)
    d = _xy_dist(s.pos[i], robot_pose)
    stall = jnp.where(s.d_prev - d >= params.eps_stall, 0, s.stall + 1)
    drop = tracking & ((stall >= params.t_stall) | unreachable)
    yaw_ok = jnp.abs(wrap(robot_pose[2] - s.heading[i])) < params.yaw_tol
    near = (d < params.r_near) | arrived
    # A viewpoint is a pose facing its object: the VLM must see the object when it verifies.
    at = jnp.where(s.kind[i] == ROTATION, yaw_ok,
                   jnp.where(s.kind[i] == VIEWPOINT, near & yaw_ok, near))
    return tracking, i, d, stall, drop, tracking & ~drop & at


def wants_presence(s: ManagerState, robot_pose, arrived, unreachable,
                   params: ManagerParams) -> jax.Array:
    """() bool: this step's ``after_step`` verifies a viewpoint, so it reads presence_p. A caller
    with a real VLM asks the presence question only then."""
    _, i, _, _, _, reached = _progress(s, robot_pose, arrived, unreachable, params)
    return reached & (s.kind[i] == VIEWPOINT)


def after_step(s: ManagerState, robot_pose, presence_p, arrived, unreachable,
               params: ManagerParams) -> ManagerState:
    """HandleProgress, drop / clear, VerifyAndSetTarget and the STOP test after one action.

    d is the xy distance robot -> selected frontier. HandleStall: stall resets when d fell by at
    least eps_stall, else counts up; stall >= T_stall or `unreachable` drops the frontier. Else it
    is reached when d < r_near or `arrived` (rotation frontiers: |wrap(yaw - heading)| < yaw_tol
    instead; viewpoints: both, so that the verifying view faces the object). Dropped and reached
    frontiers both go to the cleared set. A reached viewpoint asks
    the VLM (presence_p on the current view): p > p_presence confirms its object as target x*,
    otherwise the hypothesis is rejected; a dropped viewpoint rejects its hypothesis too. With a
    target, ||p_r - x*||_xy < r_goal ends the episode, and so do `arrived` or `unreachable` on a
    target set before this step (the controller is as close as it can get).

    Args: robot_pose (3,) [x, y, yaw]; presence_p (); arrived, unreachable () bool.
    """
    live = ~s.done
    had_target = s.has_target
    tracking, i, d, stall, drop, reached = _progress(s, robot_pose, arrived, unreachable, params)
    is_vp = s.kind[i] == VIEWPOINT
    query = reached & is_vp
    objects, ok, x_star = objs.verify_and_set_target(s.objects, s.obj[i], query, drop & is_vp,
                                                     presence_p, params.p_presence)
    s = _clear_slot(s, i, drop | reached)
    s = s.replace(
        objects=objects, target=jnp.where(ok, x_star, s.target), has_target=s.has_target | ok,
        vlm_presence_queries=s.vlm_presence_queries + query.astype(jnp.int32),
        selected=jnp.where(drop | reached, -1, s.selected),
        stall=jnp.where(tracking, stall, s.stall),
        d_prev=jnp.where(tracking, d, s.d_prev).astype(jnp.float32),
    )
    # "Approach it as closely as possible": within r_goal, or wherever the controller says it is
    # as close as it can get (an object in a corner may have no free cell within r_goal, or only
    # cells it cannot plan to).
    close = ((_xy_dist(s.target, robot_pose) < params.r_goal)
             | (had_target & (arrived | unreachable)))
    return s.replace(done=s.done | (live & s.has_target & close))


def facing_rotation(s: ManagerState, robot_pose, params: ManagerParams):
    """() bool: the selected frontier is a rotation frontier that the robot now faces. The caller
    makes this step a keyframe: a rotation exists only to look there."""
    i = jnp.maximum(s.selected, 0)
    yaw_ok = jnp.abs(wrap(robot_pose[2] - s.heading[i])) < params.yaw_tol
    return ~s.done & (s.selected >= 0) & (s.kind[i] == ROTATION) & yaw_ok


def goal(s: ManagerState, robot_pose):
    """The controller's goal: x* with a target, else the selected frontier, else stay put.

    Returns (goal_xy (2,) [m], goal_yaw () [rad], use_yaw () bool: once there, turn in place to
    goal_yaw; for rotation and viewpoint frontiers).
    """
    i = jnp.maximum(s.selected, 0)
    on_frontier = (s.selected >= 0) & ~s.has_target
    xy = jnp.where(s.has_target, s.target[:2], jnp.where(on_frontier, s.pos[i, :2],
                                                         robot_pose[:2]))
    yaw = jnp.where(on_frontier, s.heading[i], robot_pose[2])
    return xy, yaw, on_frontier & (s.kind[i] != EXPLORE)


def manager_step(s: ManagerState, inp: StepInputs, params: ManagerParams):
    """One agent step of Algorithm 1; returns (state, ok) and leaves a finished episode as is.

    The paper's loop body is rotated so that a step starts from the new observation: first the
    outcome of the previous action (HandleProgress, drop / clear, VerifyAndSetTarget, STOP test,
    all on the current pose and view), then MergeUpdate and Prune (keyframes only: proposals are
    fresh only then), InsertViewpointIfAny, SelectBest. `goal(state, pose)` then feeds the
    controller.
    """
    pose = inp.robot_pose
    after = after_step(s, pose, inp.presence_p, inp.arrived, inp.unreachable, params)
    merged = merge_update(after, inp.prop_pos, inp.prop_heading, inp.prop_gain, inp.prop_prob,
                          inp.prop_valid, params)
    new = _where_tree(inp.keyframe, prune(merged, params), after)
    robot_pos = jnp.stack([pose[0], pose[1], 0.0])
    new = insert_objects(new, inp.obj_pos, inp.obj_valid, robot_pos, params)
    new, ok = select_best(new, pose, params)
    # Once finished (STOP now or earlier) the state is frozen: nothing after after_step applies.
    return _where_tree(after.done, after, new), ok & ~after.done
