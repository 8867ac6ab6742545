"""The open vocabulary: object names beyond the 23 base categories, defined as data.

``sims/vocabulary.json`` lists, for every name, the base category whose furniture template it
varies (``sims.furniture``), a scale (u along the wall, v away from it, z up), part colours,
synonyms and the room types it is placed in. The names are appended to ``sims.house.CATEGORIES``
in file order, so the base categories' indices never change. A name is a category like any
other: houses hold its instances, episodes target it, and the simulated VLMs know it.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

VOCABULARY_FILE = Path(__file__).with_name("vocabulary.json")


@dataclasses.dataclass(frozen=True)
class Name:
    """One open-vocabulary object name.

    Attributes:
      base: the base category whose part builder makes it.
      scale: (su, sv, sz) applied to the base's parts: u about 0, v from the wall, z from the
        object's lowest point (wall-mounted parts keep their height).
      rgb: {part name: (r, g, b)} colours replacing the base's.
      synonyms: other words for it (val_seen_synonyms goals use them).
      rooms: room types it is placed in.
    """

    base: str
    scale: tuple[float, float, float]
    rgb: dict
    synonyms: tuple[str, ...]
    rooms: tuple[str, ...]


def _load() -> tuple[dict[str, Name], dict[str, tuple[str, ...]], int]:
    d = json.loads(VOCABULARY_FILE.read_text())
    names = {n: Name(base=e["base"], scale=tuple(float(s) for s in e["scale"]),
                     rgb={p: tuple(c) for p, c in (e.get("rgb") or {}).items()},
                     synonyms=tuple(e.get("synonyms", ())), rooms=tuple(e["rooms"]))
             for n, e in d["names"].items()}
    base = {c: tuple(s) for c, s in d.get("base_synonyms", {}).items()}
    return names, base, int(d["version"])


NAMES, BASE_SYNONYMS, VERSION = _load()


def synonyms(category: str) -> tuple[str, ...]:
    """The synonyms of a category name (base or open-vocabulary); () if it has none."""
    return NAMES[category].synonyms if category in NAMES else BASE_SYNONYMS.get(category, ())


def base_of(category: str) -> str:
    """The base category an open-vocabulary name varies; a base category is its own."""
    return NAMES[category].base if category in NAMES else category
