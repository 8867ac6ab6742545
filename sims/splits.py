"""Benchmark-like splits, defined as data: ``sims/splits/<name>.json``.

A split names its goal categories (their list index is the task category id, as in habitat's
datasets), the default episode count of the benchmark it mirrors, and the room priors its houses
are furnished from: per room type, furniture groups (``sims.furniture.GROUPS``) with the
probability of trying each, in placement-priority order. The file carries a version; every
house and episode of a split is a function of (split name, seed, index) and the file alone.

An open-vocabulary file (ovon-like) has ``subsets`` instead of goal categories: named lists of
``sims.vocabulary`` names, loaded as ``"ovon-like:val_unseen"`` (the bare name loads its
``default_subset``). Every vocabulary name is also furnished: tried with probability
``vocabulary_probability`` in each room type it lists, after the room's own priors. The subsets
obey OVON's rules (checked on load): val_seen and val_seen_synonyms lie in train, val_unseen
shares no name with it, and a synonym subset's names all have synonyms.
"""
from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import TYPE_CHECKING

from sims import vocabulary

if TYPE_CHECKING:
    from sims.house import HouseSpec
    from sims.navgrid import NavGridConfig

# sims.house, sims.navgrid and sims.furniture (JAX, NumPy) are imported where they are used:
# the split names (``available``, ``canonical_name``) then cost only reading the files, for the
# `ofjax` command's parser.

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
        from sims.house import HouseSpec
        return HouseSpec(max_boxes=self.max_boxes, max_rooms=self.max_rooms,
                         max_objects=self.max_objects)

    @property
    def nav(self) -> NavGridConfig:
        from sims.navgrid import NavGridConfig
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
      house_presence: {category: probability that a house holds it at all}; a house without
        it drops it from every group (HM3D holds plants in half its scenes, many in those).
      layout: house size and the capacities that hold it.
      success_distance: habitat's success distance to a goal view point, m (OVON: 0.25).
      synonym_goals: goals are asked for by a synonym of their category (val_seen_synonyms).
    """

    name: str
    version: int
    description: str
    goal_categories: tuple[str, ...]
    default_episodes: int
    min_goal_categories: int
    room_priors: dict
    house_presence: dict = dataclasses.field(default_factory=dict)
    layout: Layout = Layout()
    success_distance: float = 0.1
    synonym_goals: bool = False

    @property
    def goal_ids(self) -> tuple[int, ...]:
        """CATEGORIES index of every goal category, in task-id order."""
        from sims.house import CATEGORIES
        return tuple(CATEGORIES.index(c) for c in self.goal_categories)

    def __hash__(self):  # room_priors is a dict; name and version identify a split
        return hash((self.name, self.version))


def available() -> tuple[str, ...]:
    """Names of the splits under ``SPLIT_DIR``, ``file:subset`` for each subset of a file."""
    names = []
    for path in sorted(SPLIT_DIR.glob("*.json")):
        subsets = json.loads(path.read_text()).get("subsets", {})
        names += [f"{path.stem}:{k}" for k in subsets] or [path.stem]
    return tuple(names)


def _check(d: dict, path: Path) -> None:
    from sims.furniture import GROUPS
    from sims.house import CATEGORIES, ROOM_TYPES

    def fail(msg):
        raise ValueError(f"{path}: {msg}")

    goals = "subsets" if "subsets" in d else "goal_categories"
    for key in ("name", "version", goals, "default_episodes", "room_priors"):
        if key not in d:
            fail(f"missing field {key!r}")
    lists = d["subsets"] if "subsets" in d else {"goal_categories": d["goal_categories"]}
    for subset, names in lists.items():
        bad = [c for c in names if c not in CATEGORIES]
        if bad:
            fail(f"{subset}: unknown goal category {bad[0]!r} (known: {', '.join(CATEGORIES)})")
    if "subsets" in d:
        _check_subsets(d, fail)
    for room, groups in d["room_priors"].items():
        if room not in ROOM_TYPES:
            fail(f"unknown room type {room!r}")
        for entry in groups:
            if len(entry) != 3 or entry[0] not in GROUPS or entry[2] not in PLACEMENTS \
                    or not 0.0 <= float(entry[1]) <= 1.0:
                fail(f"bad room prior {entry!r} in {room!r}: want [group in GROUPS, "
                     f"probability in [0, 1], one of {PLACEMENTS}]")
    for c, p in d.get("house_presence", {}).items():
        if c not in CATEGORIES or not 0.0 <= float(p) <= 1.0:
            fail(f"bad house_presence {c!r}: {p!r}: want a category and a probability in [0, 1]")
    missing = [r for r in ROOM_TYPES if r not in d["room_priors"]]
    if missing:
        fail(f"no room priors for {missing}")
    known = {f.name for f in dataclasses.fields(Layout)}
    unknown = set(d.get("house", {})) - known
    if unknown:
        fail(f"unknown house field(s) {sorted(unknown)} (known: {sorted(known)})")


def _check_subsets(d: dict, fail) -> None:
    """OVON's rules for the subsets of an open-vocabulary split."""
    sub = {k: set(v) for k, v in d["subsets"].items()}
    for key in ("train", "default_subset"):
        if key not in (sub if key == "train" else d):
            fail(f"an open-vocabulary split needs {key!r}")
    if d["default_subset"] not in sub:
        fail(f"default_subset {d['default_subset']!r} is not a subset")
    for k in ("val_seen", "val_seen_synonyms"):
        if k in sub and sub[k] - sub["train"]:
            fail(f"{k} names not in train: {sorted(sub[k] - sub['train'])[:5]}")
    if "val_unseen" in sub and sub["val_unseen"] & sub["train"]:
        fail(f"val_unseen names in train: {sorted(sub['val_unseen'] & sub['train'])[:5]}")
    for k in d.get("synonym_subsets", ()):
        none = sorted(n for n in sub.get(k, ()) if not vocabulary.synonyms(n))
        if k not in sub or none:
            fail(f"synonym subset {k!r} is missing or has names without synonyms: {none[:5]}")


def _vocabulary_priors(priors: dict, probability: float) -> dict:
    """Room priors with every vocabulary name appended to the room types it lists."""
    out = {r: list(v) for r, v in priors.items()}
    for name, entry in vocabulary.NAMES.items():
        for room in entry.rooms:
            out[room].append((name, probability, "wall"))
    return out


def canonical_name(name: str) -> str:
    """The name of the split ``name`` loads: ``file``, or ``file:subset`` for a file with
    subsets (its bare name: the ``default_subset``, "ovon-like" -> "ovon-like:val_unseen").
    Reads the file only; ValueError naming the known splits if there is no such file or subset."""
    stem, _, subset = name.partition(":")
    path = SPLIT_DIR / f"{stem}.json"
    if not path.is_file():
        raise ValueError(f"unknown split {name!r}; splits are {', '.join(available())}")
    d = json.loads(path.read_text())
    if "subsets" not in d:
        if subset:
            raise ValueError(f"split {stem!r} has no subsets; splits are "
                             f"{', '.join(available())}")
        return stem
    subset = subset or d.get("default_subset", "")
    if subset not in d["subsets"]:
        raise ValueError(f"unknown split {name!r}; splits are {', '.join(available())}")
    return f"{stem}:{subset}"


@functools.lru_cache(maxsize=None)
def load_split(name: str) -> Split:
    """The split ``name``, ``file`` or ``file:subset`` (ValueError naming the known splits if
    there is no such file or subset)."""
    name = canonical_name(name)
    stem, _, subset = name.partition(":")
    path = SPLIT_DIR / f"{stem}.json"
    d = json.loads(path.read_text())
    _check(d, path)
    priors = d["room_priors"]
    if subset:
        goals = d["subsets"][subset]
        priors = _vocabulary_priors(priors, float(d["vocabulary_probability"]))
    else:
        goals = d["goal_categories"]
    return Split(
        name=name, version=int(d["version"]), description=d.get("description", ""),
        goal_categories=tuple(goals), default_episodes=int(d["default_episodes"]),
        min_goal_categories=int(d.get("min_goal_categories", 1)),
        room_priors={r: tuple((g, float(p), m) for g, p, m in v) for r, v in priors.items()},
        house_presence={c: float(p) for c, p in d.get("house_presence", {}).items()},
        layout=Layout(**{k: tuple(v) if isinstance(v, list) else v
                         for k, v in d.get("house", {}).items()}),
        success_distance=float(d.get("success_distance", 0.1)),
        synonym_goals=subset in d.get("synonym_subsets", ()))
