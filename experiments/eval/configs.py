"""Experiment config files (TOML) and `section.field=value` overrides.

A config file has three tables: ``[run]`` holds `runner.RunConfig` fields (split, episodes,
VLM, sensor, ...), ``[manager]`` the frontier manager's thresholds (`ofjax.manager.
ManagerParams`, the paper's symbols) and ``[perception]`` the simulated perception's quality
(`sims.perception.PerceptionParams`: the VLM's q, the segmenter's and the verification's
error rates). `experiments/eval/configs/*.toml` give the paper's setup per
split; `ofjax run --config NAME` takes a name from there or a path. Overrides use the same
dotted names, typed by the field they replace: ``run.episodes=100``, ``manager.tau_merge=2``,
or a bare field name that only one section has: ``tau_merge=2``.
"""
from __future__ import annotations

import dataclasses
import os
import tomllib

# The fields' modules (ofjax.manager, the runner) load JAX: they are imported where the fields
# are needed, so the config names (``available``) are cheap for the `ofjax` command's parser.

CONFIG_DIR = os.path.join(os.path.dirname(__file__), "configs")
SECTIONS = ("run", "manager", "perception")


def available() -> list[str]:
    """Names of the shipped configs (experiments/eval/configs/*.toml)."""
    return sorted(f[:-5] for f in os.listdir(CONFIG_DIR) if f.endswith(".toml"))


def config_path(name: str) -> str:
    """A shipped config's path, or ``name`` itself when it is a file; ValueError otherwise."""
    if os.path.isfile(name):
        return name
    path = os.path.join(CONFIG_DIR, f"{name}.toml")
    if os.path.isfile(path):
        return path
    raise ValueError(f"no config {name!r}: not a file, nor one of {', '.join(available())}")


def run_fields() -> dict:
    """RunConfig's fields and defaults (imported late: the runner pulls in the simulator), less
    those a config does not set: the run folder (--out), the thresholds ([manager]) and the
    grid (`ofjax sweep --grid`)."""
    from experiments.eval.runner import RunConfig
    return {f.name: f.default for f in dataclasses.fields(RunConfig)
            if f.name not in ("out", "manager", "perception", "grid", "tags")}


def manager_fields() -> dict:
    """ManagerParams' fields and their default values (NumPy scalars: dtype int32 or float32)."""
    import numpy as np

    from ofjax.manager import ManagerParams, default_params

    p = default_params()
    return {f.name: np.asarray(getattr(p, f.name)) for f in dataclasses.fields(ManagerParams)}


def perception_fields() -> dict:
    """PerceptionParams' fields and their default values (NumPy float32 scalars)."""
    import numpy as np

    from sims.perception import PERCEPTION_DEFAULTS

    return {k: np.asarray(v, np.float32) for k, v in PERCEPTION_DEFAULTS.items()}


def _coerce(key: str, default, value):
    """``value`` (TOML-typed, or a command-line string) as the type of ``default``."""
    import numpy as np

    text = isinstance(value, str)
    try:
        if isinstance(default, np.ndarray):  # a manager threshold or a perception rate
            kind = int if default.dtype.kind == "i" else float
            if isinstance(value, bool) or (kind is int and isinstance(value, float)):
                raise ValueError
            return kind(value)
        if isinstance(default, bool):
            if text and value.lower() in ("true", "false", "1", "0"):
                return value.lower() in ("true", "1")
            if isinstance(value, bool):
                return value
            raise ValueError
        if isinstance(default, tuple):
            items = value.split(",") if text else list(value)
            return tuple(i for i in items if i != "")
        if isinstance(default, float):
            return float(value)
        if isinstance(default, int) or default is None:  # batch: None or a count
            if key == "run.episodes" and value == "benchmark":
                return value
            if isinstance(value, float) or isinstance(value, bool):
                raise ValueError
            return int(value)
        return str(value)
    except (TypeError, ValueError):
        if isinstance(default, np.ndarray):
            kind = "an integer" if default.dtype.kind == "i" else "a number"
        else:
            kind = {bool: "true or false", float: "a number"}.get(type(default), "an integer")
        raise ValueError(f"{key}: {value!r} is not {kind}") from None


def _field(key: str) -> tuple[str, str, object]:
    """(section, field, default) of a dotted key; ValueError naming the known fields."""
    section, _, name = key.partition(".")
    if section not in SECTIONS or not name:
        raise ValueError(f"{key!r}: expected SECTION.FIELD with SECTION one of "
                         f"{', '.join(SECTIONS)}")
    fields = _fields_of(section)
    if name not in fields:
        raise ValueError(f"unknown field {key!r}; {section} fields: {', '.join(sorted(fields))}")
    return section, name, fields[name]


def _fields_of(section: str) -> dict:
    return {"run": run_fields, "manager": manager_fields,
            "perception": perception_fields}[section]()


def qualified(key: str) -> str:
    """``key`` as SECTION.FIELD: a bare field name ("tau_merge") stands for the one field of
    that name across the sections; ValueError when no section or several have it."""
    if "." in key:
        return key
    found = [f"{s}.{key}" for s in SECTIONS if key in _fields_of(s)]
    if len(found) > 1:
        raise ValueError(f"{key!r} names several fields: {', '.join(found)}; write one of them")
    if not found:
        raise ValueError(f"{key!r}: no section has this field; expected SECTION.FIELD with "
                         f"SECTION one of {', '.join(SECTIONS)}")
    return found[0]


def parse_override(text: str) -> tuple[str, str]:
    """``"section.field=value"`` (or ``"field=value"``, see ``qualified``) -> (SECTION.FIELD,
    raw value); ValueError on a malformed one."""
    key, eq, value = text.partition("=")
    if not eq or not key.strip():
        raise ValueError(f"bad override {text!r}: expected SECTION.FIELD=VALUE")
    key = qualified(key.strip())
    _field(key)
    return key, value.strip()


def coerce(key: str, value):
    """``value`` for the dotted ``key``, typed by its field; ValueError on a bad key or value."""
    return _coerce(key, _field(key)[2], value)


@dataclasses.dataclass(frozen=True)
class Experiment:
    """A resolved config: ``run`` RunConfig keyword arguments, ``manager`` threshold and
    ``perception`` overrides ({field: value}), all plain Python values."""

    run: dict
    manager: dict
    perception: dict = dataclasses.field(default_factory=dict)

    def with_overrides(self, overrides) -> "Experiment":
        """A copy with ``overrides`` ({dotted key: value}, values typed or strings) applied."""
        tables = dict(run=dict(self.run), manager=dict(self.manager),
                      perception=dict(self.perception))
        for key, value in overrides.items():
            section, name, _ = _field(key)
            tables[section][name] = coerce(key, value)
        return Experiment(**tables)

    def run_kwargs(self) -> dict:
        """RunConfig keyword arguments: ``run`` with the ``manager`` and ``perception``
        overrides."""
        return dict(self.run, manager=self.manager, perception=self.perception)


def load(name: str, overrides=()) -> Experiment:
    """The config file ``name`` (a shipped name or a path) with ``overrides`` applied, each
    ``"section.field=value"``. ValueError (naming the file and field) on unknown sections or
    fields, badly typed values and TOML syntax errors."""
    path = config_path(name)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: {e}") from None
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ValueError(f"{path}: unknown table [{unknown[0]}]; expected {', '.join(SECTIONS)}")
    flat = {}
    for section in SECTIONS:
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise ValueError(f"{path}: {section} must be a table")
        flat.update({f"{section}.{k}": v for k, v in table.items()})
    try:
        exp = Experiment({}, {}).with_overrides(flat)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    return exp.with_overrides(dict(parse_override(o) for o in overrides))
