"""Field declarations, lookups by dotted key, parsing and checks of single values.

Knows nothing of the sections themselves: it walks whatever dataclasses it is given, so the
schema, the migrations and the public functions share one way to find, parse and judge a key.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable, Iterator
from dataclasses import field
from typing import Any

from qgmg.errors import QgmgError


class ConfigError(QgmgError, ValueError):
    """A config key is unknown, or a value has the wrong type or is out of its allowed range."""


def num(default: float | int, lo: float | None = None, hi: float | None = None, **kw: Any):
    """A numeric field with an inclusive allowed range [lo, hi] (None = unbounded)."""
    return field(default=default, metadata={"range": (lo, hi), **kw})


def choice(default: str, *options: str):
    """A string field restricted to ``options``."""
    return field(default=default, metadata={"choices": options})


def iter_fields(owner: Any, prefix: str = "") -> Iterator[tuple[str, Any, dataclasses.Field]]:
    """(dotted section name, section, field) of every single value, sections within sections too."""
    for f in dataclasses.fields(owner):
        value = getattr(owner, f.name)
        if dataclasses.is_dataclass(value):
            yield from iter_fields(value, f"{prefix}{f.name}.")
        else:
            yield prefix.rstrip("."), owner, f


def flatten(default: Any, prefix: str, value: Any, flat: dict[str, Any]) -> None:
    """A section's object in ``from_dict`` data as dotted keys into ``flat`` (objects of its
    sub-sections too; any other value is left to ``lookup`` and ``check`` to judge)."""
    if not isinstance(value, dict):
        raise ConfigError(f"{prefix}={value!r}: {prefix} is a section; expected an object")
    for sub, v in value.items():
        inner = getattr(default, sub, None) if isinstance(sub, str) else None
        if dataclasses.is_dataclass(inner):
            flatten(inner, f"{prefix}.{sub}", v, flat)
        else:
            flat[f"{prefix}.{sub}"] = v


def field_type(owner: Any, f: dataclasses.Field) -> type:
    """The declared type of field ``f`` of section ``owner`` (annotations are strings here)."""
    hints = typing.get_type_hints(type(owner))
    return hints[f.name]


def lookup(
    cfg: Any, key: str, gone: Callable[[str], str | None] = lambda key: None
) -> tuple[Any, dataclasses.Field]:
    """The section (or the Config) holding ``key`` and its field; ConfigError if there is none.

    ``gone(key)`` says why a key that is no longer there went (None: it never was a key)."""
    parts = key.split(".")
    owner: Any = cfg
    for i, part in enumerate(parts):
        here = ".".join(parts[: i + 1])
        fields = {f.name: f for f in dataclasses.fields(owner)}
        if part not in fields:
            why = gone(key)
            if why is not None:
                raise ConfigError(f"config key {key!r} is gone: {why}")
            if owner is cfg:
                known = ", ".join(sorted(fields))
                raise ConfigError(f"unknown config key {key!r}; sections are: {known}")
            where = ".".join(parts[:i])
            raise ConfigError(
                f"unknown config key {key!r}; {where} has: {', '.join(sorted(fields))}"
            )
        value = getattr(owner, part)
        if i == len(parts) - 1:
            if dataclasses.is_dataclass(value):
                first = dataclasses.fields(value)[0].name
                raise ConfigError(
                    f"config key {key!r} is a section: set one of its keys, "
                    f"e.g. {here}.{first}=VALUE"
                )
            return owner, fields[part]
        if not dataclasses.is_dataclass(value):
            raise ConfigError(
                f"unknown config key {key!r}: {here} is a single value, not a section "
                f"({here}=VALUE)"
            )
        owner = value
    raise ConfigError(f"unknown config key {key!r}")  # not reached: the loop returns or raises


def parse(owner: Any, f: dataclasses.Field, key: str, raw: str) -> Any:
    """The string ``raw`` of ``--set key=raw`` as a value of the field's declared type."""
    typ = field_type(owner, f)
    try:
        if typ is bool:
            low = raw.lower()
            if low not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return low in ("true", "1", "yes")
        if typ is int:
            return int(raw)
        if typ is float:
            return float(raw)
        return raw
    except ValueError:
        raise ConfigError(f"{key}={raw!r}: expected a value of type {typ.__name__}") from None


def check(key: str, f: dataclasses.Field, value: Any) -> None:
    """ConfigError naming ``key`` unless ``value`` has the field's type, range and choices."""
    lo, hi = f.metadata.get("range", (None, None))
    choices = f.metadata.get("choices")
    if isinstance(value, bool) and (lo is not None or hi is not None):
        raise ConfigError(f"{key}={value!r}: expected a number in [{lo}, {hi}]")
    if isinstance(f.default, bool) and not isinstance(value, bool):
        raise ConfigError(f"{key}={value!r}: expected true or false")
    if isinstance(f.default, int) and not isinstance(f.default, bool):
        if not isinstance(value, int) or isinstance(value, bool):
            raise ConfigError(f"{key}={value!r}: expected an integer in [{lo}, {hi}]")
    if isinstance(f.default, float) and not isinstance(value, (int, float)):
        raise ConfigError(f"{key}={value!r}: expected a number in [{lo}, {hi}]")
    if isinstance(value, float) and math.isnan(value):  # NaN passes every comparison
        raise ConfigError(f"{key}=nan is not a number: expected a number in [{lo}, {hi}]")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{key}={value!r} is out of range: allowed [{lo}, {hi}]")
    if choices is not None and value not in choices:
        raise ConfigError(f"{key}={value!r}: expected one of {', '.join(choices)}")


def coerce(f: dataclasses.Field, value: Any) -> Any:
    """JSON and dict overrides write 1 for 1.0: a float field keeps a float."""
    if isinstance(f.default, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def replace(owner: Any, changes: dict[str, Any]) -> Any:
    """``owner`` with nested ``changes`` applied, sections within sections replaced in turn."""
    return dataclasses.replace(
        owner,
        **{
            k: replace(getattr(owner, k), v) if dataclasses.is_dataclass(getattr(owner, k)) else v
            for k, v in changes.items()
        },
    )


def check_section(default: Any, name: str, values: Any) -> Any:
    """Section ``default`` with ``values`` (a {key: value} dict, sub-sections as dicts) applied,
    every field checked; ConfigError naming the key."""
    if not isinstance(values, dict):
        raise ConfigError(f"config section {name!r} must be an object, got {values!r}")
    names = {f.name: f for f in dataclasses.fields(default)}
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ConfigError(f"unknown config key {name}.{unknown[0]}; {name} has: {', '.join(names)}")
    changes = {}
    for k, v in values.items():
        inner = getattr(default, k)
        if dataclasses.is_dataclass(inner):
            changes[k] = check_section(inner, f"{name}.{k}", v)
        else:
            changes[k] = coerce(names[k], v)
    sec = dataclasses.replace(default, **changes)
    for f in dataclasses.fields(sec):
        if not dataclasses.is_dataclass(getattr(sec, f.name)):
            check(f"{name}.{f.name}", f, getattr(sec, f.name))
    return sec


def check_cross_fields(cfg: Any) -> None:
    """ConfigError naming the keys where fields that must agree do not."""
    if cfg.queries.t_window_min > cfg.queries.t_window_max:
        raise ConfigError("queries.t_window_min must be <= queries.t_window_max")
    if cfg.queries.t_window_max > cfg.queries.trajectory_steps:
        raise ConfigError("queries.t_window_max must be <= queries.trajectory_steps")
    q = cfg.queries
    if q.queries_per_trajectory > q.t_window_max - q.t_window_min + 1:
        raise ConfigError(
            "queries.queries_per_trajectory must be <= the number of cut-offs "
            "t_window_max - t_window_min + 1 (each query of a trajectory has its own)"
        )
    if not cfg.stage2.k_max_min <= cfg.stage2.k_max0 <= cfg.stage2.k_max_max:
        raise ConfigError("stage2 needs k_max_min <= k_max0 <= k_max_max")
    if cfg.stage2.r0 > cfg.stage2.r_max:
        raise ConfigError("stage2 needs r0 <= r_max (the evidence rule's episodes per candidate)")
    if cfg.graph.n_full_vertices > cfg.tree.n_particles:
        raise ConfigError("graph.n_full_vertices must be <= tree.n_particles")
    for use in dataclasses.fields(cfg.push):
        push = getattr(cfg.push, use.name)
        for lo, hi in (
            ("gap_min", "gap_max"),
            ("speed_min", "speed_max"),
            ("depth_min", "depth_max"),
        ):
            if getattr(push, lo) > getattr(push, hi):
                raise ConfigError(f"push.{use.name}.{lo} must be <= push.{use.name}.{hi}")
    g = cfg.generator
    if g.sample_steps > g.diffusion_steps:
        raise ConfigError(
            f"generator.sample_steps={g.sample_steps} must be <= generator.diffusion_steps="
            f"{g.diffusion_steps} (sampling respaces the trained chain; 0 = every step)"
        )
    if cfg.plan.replan_every > cfg.plan.horizon:
        raise ConfigError(
            f"plan.replan_every={cfg.plan.replan_every} must be <= plan.horizon="
            f"{cfg.plan.horizon}: MPC executes that many steps of each plan"
        )
    if cfg.plan.elites >= cfg.plan.samples:
        raise ConfigError(
            f"plan.elites={cfg.plan.elites} must be < plan.samples={cfg.plan.samples}: sample 0 "
            "is the plan itself, the elites fill the next ones"
        )
