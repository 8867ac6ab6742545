"""Prompt sets: the VLM prompt templates as versioned data (``ofjax/prompt_sets/*.json``).

A prompt set holds the frontier-probability (set-of-marks) template, which takes {labels} and
{target_object}, the target-presence template, which takes {target_object}, and optionally a
history add-on for queries that carry recent keyframes as extra images. Templates are
``str.format`` strings, so literal braces are doubled (the paper's ``{{"A": ...}}``). A frontier
template with a history add-on marks where the add-on goes with {history}; it is filled with ""
when no history images are attached, so ``paper_history`` without history is the paper's prompt.

Every result records the set's ``id`` ("name@vN"): bump ``version`` whenever a template's text
changes. Sets shipped: ``paper`` (the default, verbatim from the paper's appendix),
``paper_history`` (plus the appendix's history add-on) and the study variants ``no_reasons``,
``numeric_only`` and ``rephrased``. Answers are parsed by ``ofjax.answers``.

A data file is a JSON object with keys name, version (int >= 1), description, frontier, presence
and optionally history; a template is a string or a list of lines (joined with newlines).
"""
from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import json
import re
import string
from collections.abc import Sequence

_PROMPT_DIR = "prompt_sets"
_NAME = re.compile(r"[a-z0-9_]+")
# Placeholders each template may use, and those it must use.
_ALLOWED = {"frontier": {"labels", "target_object", "history"},
            "presence": {"target_object"},
            "history": set()}
_REQUIRED = {"frontier": {"labels", "target_object"}, "presence": {"target_object"},
             "history": set()}
_KEYS = {"name", "version", "description", "frontier", "presence", "history"}


def _placeholders(template: str, field: str, set_name: str) -> set[str]:
    """Names of the {placeholders} in a template ("labels" for "{labels!r:>5}")."""
    try:
        parsed = list(string.Formatter().parse(template))
    except ValueError as e:  # a lone "{" or "}"
        raise ValueError(f"prompt set {set_name!r}: {field} template: {e} "
                         "(literal braces must be doubled)") from None
    return {re.split(r"[.\[]", name, maxsplit=1)[0] for _, name, _, _ in parsed
            if name is not None}


def _check_template(template, field: str, set_name: str) -> None:
    """Raises ValueError unless ``template`` is a string using only allowed placeholders and
    every required one."""
    if not isinstance(template, str):
        raise ValueError(f"prompt set {set_name!r}: {field} must be a string, "
                         f"got {type(template).__name__}")
    used = _placeholders(template, field, set_name)
    unknown = used - _ALLOWED[field]
    if unknown:
        names = ", ".join("{" + n + "}" for n in sorted(unknown))
        raise ValueError(f"prompt set {set_name!r}: {field} template has unknown "
                         f"placeholder(s) {names}; allowed: {sorted(_ALLOWED[field])}")
    absent = _REQUIRED[field] - used
    if absent:
        names = ", ".join("{" + n + "}" for n in sorted(absent))
        raise ValueError(f"prompt set {set_name!r}: {field} template lacks {names}")


@dataclasses.dataclass(frozen=True)
class PromptSet:
    """A named, versioned pair of prompt templates (plus an optional history add-on).

    Attributes:
      name: short identifier, e.g. "paper".
      version: int >= 1, bumped whenever a template changes.
      frontier: set-of-marks template with {labels} and {target_object} (and {history} where
        the set has a history add-on).
      presence: target-presence template with {target_object}.
      history: add-on paragraph placed at {history} when history images are attached, or None.
      description: what the set is for.
    """

    name: str
    version: int
    frontier: str
    presence: str
    history: str | None = None
    description: str = ""

    def __post_init__(self):
        if not isinstance(self.name, str) or not _NAME.fullmatch(self.name):
            raise ValueError(f"prompt set name must match [a-z0-9_]+, got {self.name!r}")
        if isinstance(self.version, bool) or not isinstance(self.version, int) \
                or self.version < 1:
            raise ValueError(f"prompt set {self.name!r}: version must be an int >= 1, "
                             f"got {self.version!r}")
        _check_template(self.frontier, "frontier", self.name)
        _check_template(self.presence, "presence", self.name)
        if self.history is not None:
            _check_template(self.history, "history", self.name)
            if "history" not in _placeholders(self.frontier, "frontier", self.name):
                raise ValueError(f"prompt set {self.name!r} has a history add-on but its "
                                 "frontier template has no {history} to place it")

    @property
    def id(self) -> str:
        """"name@vN", recorded with every result."""
        return f"{self.name}@v{self.version}"


def _text(value, field: str, set_name: str):
    """A template from a data file: a string, or a list of lines joined with newlines."""
    if isinstance(value, list) and all(isinstance(line, str) for line in value):
        return "\n".join(value)
    if isinstance(value, str) or value is None:
        return value
    raise ValueError(f"prompt set {set_name!r}: {field} must be a string or a list of strings")


def prompt_set_from_dict(data: dict) -> PromptSet:
    """A PromptSet from the parsed JSON of a data file (see the module docstring)."""
    if not isinstance(data, dict):
        raise ValueError(f"a prompt set must be a JSON object, got {type(data).__name__}")
    name = data.get("name", "?")
    unknown, absent = set(data) - _KEYS, {"name", "version", "frontier", "presence"} - set(data)
    if unknown or absent:
        raise ValueError(f"prompt set {name!r}: unknown keys {sorted(unknown)}, "
                         f"missing keys {sorted(absent)}")
    return PromptSet(name=name, version=data["version"],
                     frontier=_text(data["frontier"], "frontier", name),
                     presence=_text(data["presence"], "presence", name),
                     history=_text(data.get("history"), "history", name),
                     description=data.get("description", ""))


def available_prompt_sets() -> tuple[str, ...]:
    """Names of the shipped prompt sets, sorted."""
    folder = importlib.resources.files("ofjax") / _PROMPT_DIR
    return tuple(sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".json")))


@functools.cache
def load_prompt_set(name: str) -> PromptSet:
    """The shipped prompt set ``name`` (one of ``available_prompt_sets()``), validated."""
    if name not in available_prompt_sets():
        raise ValueError(f"unknown prompt set {name!r}; available: {available_prompt_sets()}")
    path = importlib.resources.files("ofjax") / _PROMPT_DIR / f"{name}.json"
    prompts = prompt_set_from_dict(json.loads(path.read_text(encoding="utf-8")))
    if prompts.name != name:
        raise ValueError(f"{path} holds prompt set {prompts.name!r}, not {name!r}")
    return prompts


DEFAULT_PROMPTS = load_prompt_set("paper")


def frontier_prompt(labels: Sequence[str], target: str, prompts: PromptSet = DEFAULT_PROMPTS,
                    history: int = 0) -> str:
    """Set-of-marks prompt for the labels (['A', 'B'] -> "A, B") and a target.

    Args:
      labels: letters of the marks drawn, at least one.
      target: goal text, e.g. "plant in the bathroom".
      prompts: the prompt set.
      history: number of history images attached to the query; > 0 adds the set's history
        add-on (a set without one raises ValueError).
    """
    labels = list(labels)
    if not labels or not all(isinstance(label, str) and label for label in labels):
        raise ValueError(f"labels must be non-empty strings, at least one; got {labels!r}")
    if history < 0:
        raise ValueError(f"history must be >= 0, got {history}")
    if history and prompts.history is None:
        raise ValueError(f"prompt set {prompts.id} has no history add-on (use e.g. "
                         "paper_history)")
    addon = prompts.history.strip() + "\n\n" if history else ""
    fields = {"labels": ", ".join(labels), "target_object": target, "history": addon}
    return prompts.frontier.format(**fields)


def presence_prompt(target: str, prompts: PromptSet = DEFAULT_PROMPTS) -> str:
    """Target presence verification prompt."""
    return prompts.presence.format(target_object=target)
