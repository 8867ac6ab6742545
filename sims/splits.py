"""Benchmark-like splits, defined as data: ``sims/splits/<name>.json``.

A split names its goal categories (their list index is the task category id, as in habitat's
datasets), the default episode count of the benchmark it mirrors, and the room priors its houses
are furnished from: per room type, furniture groups (``sims.furniture.GROUPS``) with the
probability of trying each, in placement-priority order. The file carries a version; every
house and episode of a split is a function of (split name, seed, index) and the file alone.
"""
from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

from sims.furniture import GROUPS
from sims.house import CATEGORIES, ROOM_TYPES, HouseSpec
from sims.navgrid import NavGridConfig

SPLIT_DIR = Path(__file__).with_name("splits")
PLACEMENTS = ("wall", "free")


@dataclasses.dataclass(frozen=True)
class Layout:
    """How big a split's houses are (the ``house`` block of its file).

    Attributes:
      width_m, depth_m: (lo, hi) outer size drawn uniformly (then swapped with probability 1/2), m.
      rooms: (lo, hi) room count; the draw is area / m2_per_room +- 1, clipped to it.
      m2_per_room: gross floor area per room, m^2.
      max_boxes, max_rooms, max_objects: the HouseSpec capacities that fit these houses.
      grid_cells: side of the square navigation grid at 0.1 m (covers the largest house).
    """

    width_m: tuple[float, float] = (8.0, 14.0)
    depth_m: tuple[float, float] = (6.0, 11.0)
    rooms: tuple[int, int] = (4, 8)
    m2_per_room: float = 17.0
    max_boxes: int = 160
    max_rooms: int = 8
    max_objects: int = 24
    grid_cells: int = 160

    @property
    def spec(self) -> HouseSpec:
        return HouseSpec(max_boxes=self.max_boxes, max_rooms=self.max_rooms,
                         max_objects=self.max_objects)

    @property
    def nav(self) -> NavGridConfig:
        return NavGridConfig(shape=(self.grid_cells, self.grid_cells))


@dataclasses.dataclass(frozen=True)
class Split:
    """One split's definition (see the module docstring).

    Attributes:
      name, version, description: identity; results record name and version.
      goal_categories: goal category names; index = task category id.
      default_episodes: episodes of the benchmark's validation split.
      min_goal_categories: a house is redrawn until this many goal categories are in it.
      room_priors: {room type: ((group, probability, placement), ...)}.
      layout: house size and the capacities that hold it.
    """

    name: str
    version: int
    description: str
    goal_categories: tuple[str, ...]
    default_episodes: int
    min_goal_categories: int
    room_priors: dict
    layout: Layout = Layout()

    @property
    def goal_ids(self) -> tuple[int, ...]:
        """CATEGORIES index of every goal category, in task-id order."""
        return tuple(CATEGORIES.index(c) for c in self.goal_categories)

    def __hash__(self):  # room_priors is a dict; name and version identify a split
        return hash((self.name, self.version))


def available() -> tuple[str, ...]:
    """Names of the splits under ``SPLIT_DIR``."""
    return tuple(sorted(p.stem for p in SPLIT_DIR.glob("*.json")))


def _check(d: dict, path: Path) -> None:
    def fail(msg):
        raise ValueError(f"{path}: {msg}")

    for key in ("name", "version", "goal_categories", "default_episodes", "room_priors"):
        if key not in d:
            fail(f"missing field {key!r}")
    bad = [c for c in d["goal_categories"] if c not in CATEGORIES]
    if bad:
        fail(f"unknown goal category {bad[0]!r} (known: {', '.join(CATEGORIES)})")
    for room, groups in d["room_priors"].items():
        if room not in ROOM_TYPES:
            fail(f"unknown room type {room!r}")
        for entry in groups:
            if len(entry) != 3 or entry[0] not in GROUPS or entry[2] not in PLACEMENTS \
                    or not 0.0 <= float(entry[1]) <= 1.0:
                fail(f"bad room prior {entry!r} in {room!r}: want [group in GROUPS, "
                     f"probability in [0, 1], one of {PLACEMENTS}]")
    missing = [r for r in ROOM_TYPES if r not in d["room_priors"]]
    if missing:
        fail(f"no room priors for {missing}")
    known = {f.name for f in dataclasses.fields(Layout)}
    unknown = set(d.get("house", {})) - known
    if unknown:
        fail(f"unknown house field(s) {sorted(unknown)} (known: {sorted(known)})")


@functools.lru_cache(maxsize=None)
def load_split(name: str) -> Split:
    """The split ``name`` (ValueError naming the known splits if there is no such file)."""
    path = SPLIT_DIR / f"{name}.json"
    if not path.is_file():
        raise ValueError(f"unknown split {name!r}; splits are {', '.join(available())}")
    d = json.loads(path.read_text())
    _check(d, path)
    return Split(
        name=d["name"], version=int(d["version"]), description=d.get("description", ""),
        goal_categories=tuple(d["goal_categories"]), default_episodes=int(d["default_episodes"]),
        min_goal_categories=int(d.get("min_goal_categories", 1)),
        room_priors={r: tuple((g, float(p), m) for g, p, m in v)
                     for r, v in d["room_priors"].items()},
        layout=Layout(**{k: tuple(v) if isinstance(v, list) else v
                         for k, v in d.get("house", {}).items()}))
