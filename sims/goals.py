"""Goals with context: a category plus a relation that picks some of its instances.

  none      "chair"                    every instance of the category
  in_room   "plant in the bathroom"    instances in a room of that type
  near      "chair near a tv monitor"  instances whose footprint is within ``NEAR_M`` of a
                                       valid instance of the other category
  colour    "the red sofa"             instances painted that colour (``House.obj_colour``)

Success, the DistanceToGoal field, the oracle and the simulated VLM's verification all count
only the instances that satisfy the goal (``satisfies``); the segmenter is still prompted with
the category noun, so a plant in the wrong room reaches verification and must be rejected there.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from sims.house import CATEGORIES, COLOURS, ROOM_TYPES, House

RELATIONS = ("none", "in_room", "near", "colour")
NEAR_M = 1.0  # m, largest xy gap between two footprints that still reads as "near"


@dataclasses.dataclass(frozen=True)
class Goal:
    """One episode's goal.

    Attributes:
      category: index into ``CATEGORIES``.
      relation: one of ``RELATIONS``.
      arg: the relation's argument: a ``ROOM_TYPES`` index (in_room), a ``CATEGORIES`` index
        (near) or a ``COLOURS`` index (colour); -1 for none.
      name: the word the goal uses for its category: a synonym (val_seen_synonyms), or "" for
        the category's own name. Only the text changes; the instances are the category's.
    """

    category: int
    relation: str = "none"
    arg: int = -1
    name: str = ""

    @property
    def text(self) -> str:
        """The goal as a person would say it, e.g. "plant in the bathroom"; a plain goal is its
        category name as habitat's datasets write it ("tv_monitor")."""
        word = self.name or CATEGORIES[self.category]
        if self.relation == "none":
            return word
        noun = display(word)
        if self.relation == "in_room":
            return f"{noun} in the {display(ROOM_TYPES[self.arg])}"
        if self.relation == "near":
            return f"{noun} near a {display(CATEGORIES[self.arg])}"
        return f"the {COLOURS[self.arg][0]} {noun}"


def display(name: str) -> str:
    """"tv_monitor" -> "tv monitor"."""
    return name.replace("_", " ")


def footprint_gaps(house: House) -> np.ndarray:
    """(O, O) float32 xy gap between object footprints (0 where they touch or overlap), m."""
    lo, hi = house.obj_aabb[:, :2], house.obj_aabb[:, 3:5]
    gap = np.maximum(np.maximum(lo[None] - hi[:, None], lo[:, None] - hi[None]), 0.0)  # (O, O, 2)
    return np.linalg.norm(gap, axis=-1).astype(np.float32)


def satisfies(house: House, goal: Goal) -> np.ndarray:
    """(O,) bool: the valid instances of ``goal.category`` that satisfy its relation."""
    mask = house.obj_valid & (house.obj_category == goal.category)
    if goal.relation == "in_room":
        mask &= house.room_type[house.obj_room] == goal.arg
    elif goal.relation == "near":
        other = house.obj_valid & (house.obj_category == goal.arg)
        mask &= (footprint_gaps(house)[:, other] <= NEAR_M).any(axis=1)
    elif goal.relation == "colour":
        mask &= house.obj_colour == goal.arg
    elif goal.relation != "none":
        raise ValueError(f"unknown relation {goal.relation!r}; relations are {RELATIONS}")
    return mask


def context_goals(house: House, category: int, reachable: np.ndarray) -> list[Goal]:
    """Every goal with a relation that picks a non-empty set of ``reachable`` (O,) instances of
    ``category`` in this house, in a fixed order (so a seeded draw from it is reproducible)."""
    mine = house.obj_valid & (house.obj_category == category)
    rooms = sorted({int(house.room_type[house.obj_room[k]]) for k in np.flatnonzero(mine)})
    colours = sorted({int(c) for c in house.obj_colour[mine] if c >= 0})
    others = sorted({int(c) for c in house.obj_category[house.obj_valid] if c != category})
    goals = ([Goal(category, "in_room", r) for r in rooms]
             + [Goal(category, "near", c) for c in others]
             + [Goal(category, "colour", c) for c in colours])
    return [g for g in goals if (satisfies(house, g) & reachable).any()]
