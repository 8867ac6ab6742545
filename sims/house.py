"""House arrays: the fixed-capacity description of one procedural house.

Every house is a set of axis-aligned boxes (floor, walls, ceiling, object parts) plus room and
object tables. Capacities are static (``HouseSpec``) so that thousands of different houses stack
into one batch and fill the slots of one MJX model template. Empty slots have ``valid=False`` and
are parked far below the floor, so they are never hit by a ray nor touched by the agent.

Frame: MuJoCo world, z up, metres; the floor top is at z = 0.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from flax import struct

from sims import vocabulary

# HM3D ObjectNav goal categories; the list index is habitat's task category id.
GOAL_CATEGORIES = ("chair", "bed", "plant", "toilet", "tv_monitor", "sofa")
# Furniture that is never a goal in the hm3d-like split: clutter and look-alikes.
DISTRACTOR_CATEGORIES = ("table", "cabinet", "sink", "bathtub", "counter", "shelf", "desk")
# Further object classes (the rest of MP3D's 21 ObjectNav categories); appended so that the
# indices above never change.
MORE_CATEGORIES = ("picture", "cushion", "chest_of_drawers", "stool", "towel", "shower",
                   "fireplace", "gym_equipment", "seating", "clothes")
BASE_CATEGORIES = GOAL_CATEGORIES + DISTRACTOR_CATEGORIES + MORE_CATEGORIES
# Then the open vocabulary of the ovon-like split (sims/vocabulary.json), in file order.
CATEGORIES = BASE_CATEGORIES + tuple(vocabulary.NAMES)
ROOM_TYPES = ("bedroom", "bathroom", "kitchen", "living_room", "dining_room", "office", "hallway")

# Named paint colours of "the red sofa" goals: (name, rgb). Furniture in COLOURED_PARTS gets one.
COLOURS = (("red", (0.72, 0.14, 0.12)), ("blue", (0.16, 0.30, 0.68)),
           ("green", (0.20, 0.52, 0.24)), ("yellow", (0.90, 0.76, 0.18)),
           ("white", (0.93, 0.93, 0.91)), ("black", (0.09, 0.09, 0.10)),
           ("grey", (0.52, 0.52, 0.54)), ("brown", (0.44, 0.28, 0.16)))

PARK_Z = -50.0  # where unused box slots live: far below the floor


@dataclasses.dataclass(frozen=True)
class HouseSpec:
    """Static capacities (they decide array shapes, so they are never traced)."""

    max_boxes: int = 160  # G: floor + ceiling + wall segments + object parts
    max_rooms: int = 8  # R
    max_objects: int = 24  # O
    wall_height: float = 2.5  # m
    wall_thickness: float = 0.1  # m


@struct.dataclass
class House:
    """One house (or a batch, with a leading axis on every field).

    Attributes:
      box_pos: (G, 3) float32 box centres, m.
      box_half: (G, 3) float32 half extents, m.
      box_rgba: (G, 4) float32 colours in [0, 1].
      box_tex: (G,) int32 surface texture, an index into ``sims.textures.TEXTURES`` (0 plain).
      box_inst: (G,) int32 object instance id (``object index + 1``), 0 for structure.
      box_valid: (G,) bool, False for empty slots.
      room_rect: (R, 4) float32 [xmin, ymin, xmax, ymax] of each room, m.
      room_type: (R,) int32 index into ``ROOM_TYPES``.
      room_valid: (R,) bool.
      obj_category: (O,) int32 index into ``CATEGORIES``.
      obj_room: (O,) int32 room index of each object.
      obj_aabb: (O, 6) float32 [xmin, ymin, zmin, xmax, ymax, zmax], m.
      obj_valid: (O,) bool.
      obj_colour: (O,) int32 paint colour, an index into ``COLOURS``; -1 unpainted.
      bounds: (4,) float32 [xmin, ymin, xmax, ymax] of the whole house, m.
    """

    box_pos: np.ndarray
    box_half: np.ndarray
    box_rgba: np.ndarray
    box_tex: np.ndarray
    box_inst: np.ndarray
    box_valid: np.ndarray
    room_rect: np.ndarray
    room_type: np.ndarray
    room_valid: np.ndarray
    obj_category: np.ndarray
    obj_room: np.ndarray
    obj_aabb: np.ndarray
    obj_valid: np.ndarray
    obj_colour: np.ndarray
    bounds: np.ndarray


def empty_house(spec: HouseSpec) -> dict[str, np.ndarray]:
    """Field arrays of a house with every slot empty (a mutable builder's starting point)."""
    g, r, o = spec.max_boxes, spec.max_rooms, spec.max_objects
    box_pos = np.zeros((g, 3), np.float32)
    box_pos[:, 2] = PARK_Z
    return dict(
        box_pos=box_pos,
        box_half=np.full((g, 3), 1e-3, np.float32),
        box_rgba=np.zeros((g, 4), np.float32),
        box_tex=np.zeros((g,), np.int32),
        box_inst=np.zeros((g,), np.int32),
        box_valid=np.zeros((g,), bool),
        room_rect=np.zeros((r, 4), np.float32),
        room_type=np.zeros((r,), np.int32),
        room_valid=np.zeros((r,), bool),
        obj_category=np.zeros((o,), np.int32),
        obj_room=np.zeros((o,), np.int32),
        obj_aabb=np.zeros((o, 6), np.float32),
        obj_valid=np.zeros((o,), bool),
        obj_colour=np.full((o,), -1, np.int32),
        bounds=np.zeros((4,), np.float32),
    )


def stack_houses(houses: list[House]) -> House:
    """Stacks houses of one ``HouseSpec`` into a batch (leading axis)."""
    return House(**{f.name: np.stack([getattr(h, f.name) for h in houses])
                    for f in dataclasses.fields(House)})


def pad_houses(houses: list[House]) -> House:
    """Stacks houses of any capacities into a batch (leading axis) with the largest box, room
    and object counts: a house's own slots first, then empty ones (``empty_house``: boxes
    parked below the floor, nothing valid), so that every index keeps its meaning."""
    spec = HouseSpec(max_boxes=max(h.box_pos.shape[0] for h in houses),
                     max_rooms=max(h.room_rect.shape[0] for h in houses),
                     max_objects=max(h.obj_valid.shape[0] for h in houses))
    out = []
    for h in houses:
        fields = empty_house(spec)
        for name, full in fields.items():
            own = np.asarray(getattr(h, name))
            if full.ndim == 0 or name == "bounds":
                fields[name] = own.astype(full.dtype)
            else:
                full[:own.shape[0]] = own
        out.append(House(**fields))
    return stack_houses(out)


def box_bounds(house: House) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) corners of every box slot, each (..., G, 3)."""
    return house.box_pos - house.box_half, house.box_pos + house.box_half
