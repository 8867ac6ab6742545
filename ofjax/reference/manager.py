"""Plain Python reference of the global frontier manager (ofjax/manager.py), one episode.

Frontiers and object hypotheses are dicts in Python lists of slots (None = free) so that "lowest
slot first" tie-breaking matches the array version exactly; the cleared set is a bounded deque.
Every rule is written as a loop, in float64. Parameters are a dict of Python numbers with the
field names of `ofjax.manager.ManagerParams`.
"""

from __future__ import annotations

import math
from collections import deque

EXPLORE, VIEWPOINT, ROTATION = 0, 1, 2
FAIL_NONE, FAIL_NO_FRONTIERS = 0, 1
FAR = 1e9
MIN_DIST = 1e-3
SCORE_CELLS_PER_M = 8.0
_U32 = 0xFFFFFFFF


def wrap(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def xy_dist(a, b) -> float:
    return math.hypot(a[0] - b[0], a[1] - b[1])


def dist3(a, b) -> float:
    return math.sqrt(sum((a[k] - b[k]) ** 2 for k in range(3)))


def _fmix32(h: int) -> int:
    h ^= h >> 16
    h = (h * 0x85EBCA6B) & _U32
    h ^= h >> 13
    h = (h * 0xC2B2AE35) & _U32
    return h ^ (h >> 16)


def position_score(pos) -> float:
    """ofjax.manager.position_score: the xy cell's hash in uint32 arithmetic, r in [0, 1)."""
    qx, qy = (math.floor(pos[k] * SCORE_CELLS_PER_M) & _U32 for k in range(2))
    h = _fmix32(qx ^ _fmix32((qy + 0x9E3779B9) & _U32))
    return (h >> 8) * 2.0 ** -24


def utility(f, pose, p) -> float:
    """SelectBest's u' = (1 - w_random) p^w_prob gain^w_gain / max(d, MIN_DIST)^w_dist
    + w_random r (Python's 0.0 ** 0.0 is 1.0, as jnp.power's)."""
    d = max(xy_dist(f["pos"], pose), MIN_DIST)
    u = f["prob"] ** p["w_prob"] * f["gain"] ** p["w_gain"] / d ** p["w_dist"]
    return (1.0 - p["w_random"]) * u + p["w_random"] * f["rand"]


class RefManager:
    """The manager's state and its Algorithm 1 steps, mutated in place."""

    def __init__(self, max_frontiers=32, max_cleared=64, max_objects=8):
        # frontier dicts: pos, heading, gain, prob, rand, kind, obj
        self.slots = [None] * max_frontiers
        self.cleared = deque(maxlen=max_cleared)  # positions, oldest dropped first
        self.objects = [None] * max_objects  # dicts: pos, count, rejected
        self.selected = -1
        self.stall, self.d_prev = 0, FAR
        self.has_target, self.target = False, [0.0, 0.0, 0.0]
        self.done, self.failure = False, FAIL_NONE
        self.emergency_count, self.g_min_scale = 0, 1.0
        self.vlm_presence_queries = 0

    # -- slot helpers -------------------------------------------------------------------------
    def _slot_for(self, g_new):
        for i, f in enumerate(self.slots):
            if f is None:
                return i
        weakest, g_weak = None, math.inf
        for i, f in enumerate(self.slots):
            if f["kind"] == EXPLORE and f["prob"] * f["gain"] < g_weak:
                weakest, g_weak = i, f["prob"] * f["gain"]
        return weakest if weakest is not None and g_new > g_weak else None

    def _write(self, i, frontier):
        frontier.setdefault("rand", position_score(frontier["pos"]))
        if self.selected == i:
            self.selected = -1
        self.slots[i] = frontier

    def _clear(self, i):
        self.cleared.append(list(self.slots[i]["pos"]))
        self.slots[i] = None

    # -- Algorithm 1 helpers ------------------------------------------------------------------
    def merge_update(self, props, p):
        """props: list of (pos, heading, gain, prob, valid) in proposal order."""
        for pos, heading, gain, prob, valid in props:
            if not valid or gain < p["g_min"] * self.g_min_scale:
                continue
            near, d_near = None, math.inf
            for i, f in enumerate(self.slots):
                if f is None or f["kind"] != EXPLORE:
                    continue
                d = xy_dist(f["pos"], pos) + p["alpha"] * (1 - math.cos(f["heading"] - heading))
                if d < d_near:
                    near, d_near = i, d
            new = dict(pos=list(pos), heading=heading, gain=gain, prob=prob, kind=EXPLORE, obj=-1)
            if near is not None and d_near < p["tau_merge"]:
                # same frontier, newer observation: stays selected, keeps its random score
                self.slots[near] = dict(new, rand=self.slots[near]["rand"])
                continue
            slot = self._slot_for(prob * gain)
            if slot is not None:
                self._write(slot, new)

    def prune(self, p):
        for i, f in enumerate(self.slots):
            if f is None or f["kind"] != EXPLORE:
                continue
            if any(xy_dist(f["pos"], c) < p["r_clear"] for c in self.cleared):
                self.slots[i] = None
                if self.selected == i:
                    self.selected = -1

    def insert_objects(self, dets, robot_pos, p):
        """dets: list of (pos, valid)."""
        for pos, valid in dets:
            if not valid:
                continue
            near, d_near = None, math.inf
            for x, o in enumerate(self.objects):
                if o is not None and dist3(o["pos"], pos) < d_near:
                    near, d_near = x, dist3(o["pos"], pos)
            if near is not None and d_near < p["r_obj_merge"]:
                o = self.objects[near]
                n = o["count"]
                o["pos"] = [(o["pos"][k] * n + pos[k]) / (n + 1) for k in range(3)]
                o["count"] = n + 1
            elif None in self.objects:
                self.objects[self.objects.index(None)] = dict(pos=list(pos), count=1,
                                                              rejected=False)
        for x, o in enumerate(self.objects):
            has_vp = any(f is not None and f["kind"] == VIEWPOINT and f["obj"] == x
                         for f in self.slots)
            if o is None or o["rejected"] or has_vp or self.has_target:
                continue
            dx, dy = o["pos"][0] - robot_pos[0], o["pos"][1] - robot_pos[1]
            n = math.hypot(dx, dy)
            fx, fy = (dx / n, dy / n) if n > 1e-6 else (1.0, 0.0)
            vp = [o["pos"][0] - p["r_sep"] * fx, o["pos"][1] - p["r_sep"] * fy, o["pos"][2]]
            slot = self._slot_for(math.inf)
            if slot is not None:
                self._write(slot, dict(pos=vp, heading=math.atan2(fy, fx), gain=1.0, prob=1.0,
                                       kind=VIEWPOINT, obj=x))

    def _emergency(self, pose, p):
        if self.emergency_count >= p["n_emergency"]:
            self.done, self.failure = True, FAIL_NO_FRONTIERS
            return
        if self.emergency_count > 0:
            self.g_min_scale *= 0.5
        self.emergency_count += 1
        for k, turn in enumerate((math.pi / 2, -math.pi / 2, math.pi)):
            self._write(k, dict(pos=[pose[0], pose[1], 0.0], heading=wrap(pose[2] + turn),
                                gain=1.0, prob=1.0, kind=ROTATION, obj=-1))

    def select_best(self, pose, p):
        if any(f is not None and f["kind"] == EXPLORE for f in self.slots):
            self.emergency_count, self.g_min_scale = 0, 1.0
        if self.done or self.has_target:
            return self.has_target and not self.done
        if all(f is None for f in self.slots):
            self._emergency(pose, p)
            if self.done:
                return False
        vp_only = any(f is not None and f["kind"] == VIEWPOINT for f in self.slots)
        best, u_best = -1, -math.inf
        for i, f in enumerate(self.slots):
            if f is None or (vp_only and f["kind"] != VIEWPOINT):
                continue
            u = utility(f, pose, p)
            if u > u_best:
                best, u_best = i, u
        if best != self.selected:
            self.selected, self.stall, self.d_prev = best, 0, FAR
        return best >= 0

    def after_step(self, pose, presence_p, arrived, unreachable, p):
        if self.done:
            return
        had_target = self.has_target
        if self.selected >= 0 and not self.has_target:
            i = self.selected
            f = self.slots[i]
            d = xy_dist(f["pos"], pose)
            self.stall = 0 if self.d_prev - d >= p["eps_stall"] else self.stall + 1
            self.d_prev = d
            drop = self.stall >= p["t_stall"] or unreachable
            facing = abs(wrap(pose[2] - f["heading"])) < p["yaw_tol"]
            if f["kind"] == ROTATION:
                at = facing
            elif f["kind"] == VIEWPOINT:
                at = (d < p["r_near"] or arrived) and facing
            else:
                at = d < p["r_near"] or arrived
            if drop or at:
                self._clear(i)
                self.selected = -1
                if f["kind"] == VIEWPOINT:
                    o = self.objects[f["obj"]]
                    if drop:
                        o["rejected"] = True
                    else:
                        self.vlm_presence_queries += 1
                        if presence_p > p["p_presence"]:
                            self.has_target, self.target = True, list(o["pos"])
                        else:
                            o["rejected"] = True
        if self.has_target and (xy_dist(self.target, pose) < p["r_goal"]
                                or (had_target and (arrived or unreachable))):
            self.done = True

    def goal(self, pose):
        if self.has_target:
            return self.target[:2], pose[2], False
        if self.selected >= 0:
            f = self.slots[self.selected]
            return f["pos"][:2], f["heading"], f["kind"] in (ROTATION, VIEWPOINT)
        return list(pose[:2]), pose[2], False

    def step(self, pose, keyframe, props, dets, presence_p, arrived, unreachable, p):
        """One agent step in ofjax.manager.manager_step's order; returns ok."""
        self.after_step(pose, presence_p, arrived, unreachable, p)
        if self.done:
            return False
        if keyframe:
            self.merge_update(props, p)
            self.prune(p)
        self.insert_objects(dets, [pose[0], pose[1], 0.0], p)
        return self.select_best(pose, p)
