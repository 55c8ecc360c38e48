"""Every number of qgmg in one typed, frozen config tree: the one public face of the package.

The defaults are the paper's numbers (preset ``paper``). ``local`` scales the paper down so the
whole pipeline finishes on 2 CPU cores in minutes; ``local-large`` is ``local`` with more training
labels; ``tiny`` is for tests. Same code, all four (``PRESETS``).

A field's allowed range lives in its metadata (``num(default, lo, hi)``); ``validate`` checks every
field, and ``override`` parses ``section.key=value`` strings against the field's declared type.
The parts: ``schema`` (the sections), ``presets``, ``migrate`` (keys of earlier layouts) and
``fields`` (lookups, parsing, checks); the reasons behind the values are in docs/decisions.md.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from qgmg.config import fields as _fields
from qgmg.config import migrate as _migrate
from qgmg.config.fields import ConfigError, choice, num
from qgmg.config.migrate import RenamedKeyWarning
from qgmg.config.presets import DEFAULT_PRESET, PRESETS, preset_overrides
from qgmg.config.schema import (
    Config,
    EvalConfig,
    GeneratorConfig,
    GraphConfig,
    InteractionsConfig,
    ModelConfig,
    PlanConfig,
    PushConfig,
    PushesConfig,
    QueriesConfig,
    RayConfig,
    SimConfig,
    Stage1Config,
    Stage2Config,
    StoreConfig,
    TrainConfig,
    TreeConfig,
)

__all__ = [
    "DEFAULT_PRESET",
    "PRESETS",
    "Config",
    "ConfigError",
    "EvalConfig",
    "GeneratorConfig",
    "GraphConfig",
    "InteractionsConfig",
    "ModelConfig",
    "PlanConfig",
    "PushConfig",
    "PushesConfig",
    "QueriesConfig",
    "RayConfig",
    "RenamedKeyWarning",
    "SimConfig",
    "Stage1Config",
    "Stage2Config",
    "StoreConfig",
    "TrainConfig",
    "TreeConfig",
    "add_arguments",
    "choice",
    "dumps",
    "from_arguments",
    "from_dict",
    "load",
    "num",
    "override",
    "preset",
    "save",
    "section",
    "to_dict",
    "validate",
]

# The package is the error's public home (tracebacks and pickles name it there).
ConfigError.__module__ = __name__

# The fields of Config that are sections (objects of keys), not single values like seed.
_SECTIONS = frozenset(
    f.name for f in dataclasses.fields(Config) if f.default_factory is not dataclasses.MISSING
)


def preset(name: str, overrides: list[str] | dict[str, Any] | None = None) -> Config:
    """The named preset (``paper`` | ``local`` | ``local-large`` | ``tiny``), with optional
    dotted overrides."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; expected one of {', '.join(PRESETS)}")
    cfg = _apply(Config(preset=name), preset_overrides(name))
    if overrides:
        cfg = override(cfg, overrides)
    return cfg


def override(cfg: Config, overrides: list[str] | dict[str, Any]) -> Config:
    """Apply ``["sim.substeps=30", ...]`` (parsed by field type) or a {dotted: value} dict.
    A renamed key is read as its new one, with a ``RenamedKeyWarning``."""
    if isinstance(overrides, dict):
        return _apply(cfg, overrides)
    given: list[tuple[str, Any]] = []
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form section.key=value")
        key, raw = item.split("=", 1)
        key = key.strip()
        owner, f = _lookup(cfg, _migrate.RENAMED.get(key, key))
        given.append((key, _fields.parse(owner, f, key, raw.strip())))
    return _apply(cfg, _migrate.rename_pairs(given))


def to_dict(cfg: Config) -> dict[str, Any]:
    """A plain JSON-able dict of the config."""
    return dataclasses.asdict(cfg)


def dumps(cfg: Config) -> str:
    """The config as indented JSON."""
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)


def from_dict(data: dict[str, Any], base: str = "paper", *, source: str | None = None) -> Config:
    """Rebuild and validate a config from ``to_dict`` output (or a hand-written part of one).

    The values start from the preset the data names in ``preset`` (else from ``base``), and the
    data's own values replace that preset's: a full ``to_dict`` output comes back exactly, and
    ``{"preset": "tiny", "sim": {"substeps": 30}}`` is the tiny preset with 30 substeps.
    ``custom`` starts from the paper's values. Keys of earlier layouts are read in today's
    (``qgmg.config.migrate``); unknown keys and misplaced values are errors. ``source`` names
    where stored data came from (a run's URI): its renamed keys are warned of once per process.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"expected an object of config sections, got {type(data).__name__}")
    flat: dict[str, Any] = {}
    for key, value in _migrate.migrate(data, source).items():
        if key in _SECTIONS:
            _fields.flatten(getattr(Config(), key), key, value, flat)
        elif isinstance(value, dict):
            _lookup(Config(), key)  # an unknown key: its error lists the sections
            raise ConfigError(f"{key}={value!r}: {key} is a single value, not an object")
        else:
            flat[key] = value
    name = flat.pop("preset", base)
    return _apply(_base(name), {"preset": name, **flat})


def load(path: str | Path, base: str = "paper") -> Config:
    """Load a config JSON file written by ``save`` (or by hand; see ``from_dict``)."""
    try:
        text = Path(path).read_bytes()
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder; expected a config JSON file") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read it ({e.strerror or e})") from None
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:  # json.loads decodes the bytes
        raise ConfigError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a JSON object of config sections")
    try:
        return from_dict(data, base)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def save(cfg: Config, path: str | Path) -> None:
    """Write the config as JSON."""
    Path(path).write_text(dumps(cfg) + "\n")


def validate(cfg: Config) -> Config:
    """Check every field's type and range and the fields that must agree; raise ConfigError
    naming the keys, else return cfg."""
    for sec_name, sec, f in _fields.iter_fields(cfg):
        key = f"{sec_name}.{f.name}" if sec_name else f.name
        _fields.check(key, f, getattr(sec, f.name))
    _fields.check_cross_fields(cfg)
    return cfg


def section(name: str, values: dict[str, Any], *, source: str | None = None) -> Any:
    """One config section (e.g. ``store``) from a {key: value} dict, every field checked as in
    ``validate``; ConfigError naming the key. Lets a layer check its own section alone.
    ``source`` as in ``from_dict``."""
    default = getattr(Config(), name, None)
    if not dataclasses.is_dataclass(default):
        raise ConfigError(f"unknown config section {name!r}")
    if isinstance(values, dict):
        values = _migrate.rename_section(name, values, source)
    return _fields.check_section(default, name, values)


def add_arguments(parser: Any) -> None:
    """Add ``--preset``, ``--config`` and repeatable ``--set section.key=value`` to a parser."""
    parser.add_argument(
        "--preset", default=None, choices=PRESETS, help=f"config preset (default: {DEFAULT_PRESET})"
    )
    parser.add_argument(
        "--config",
        default=None,
        help="a config JSON file: the preset it names (else --preset) with its values",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config value, e.g. --set sim.substeps=30 (repeatable)",
    )


def from_arguments(args: Any) -> Config:
    """The config named by parsed ``add_arguments`` options: ``--config`` (from the preset it
    names, else from ``--preset``; the two may not contradict), else ``--preset``, then
    ``--set``."""
    name = args.preset
    if args.config:
        cfg = load(args.config, base=name or DEFAULT_PRESET)
        if name is not None and cfg.preset != name:
            raise ConfigError(
                f"--preset {name} contradicts --config {args.config}, which holds preset "
                f"{cfg.preset!r}: give one of them"
            )
    else:
        cfg = preset(name or DEFAULT_PRESET)
    return override(cfg, args.overrides) if args.overrides else cfg


# --------------------------------------------------------------------------------------------
# internals
# --------------------------------------------------------------------------------------------


def _lookup(cfg: Config, key: str) -> tuple[Any, dataclasses.Field]:
    """The section holding ``key`` and its field; a key of an earlier layout says where it went."""
    return _fields.lookup(cfg, key, _migrate.gone_reason)


def _base(name: Any) -> Config:
    """The config a file's values start from: its named preset (``custom``: the paper's)."""
    if name == "custom":
        return Config(preset="custom")
    if not isinstance(name, str) or name not in PRESETS:
        choices = ", ".join((*PRESETS, "custom"))
        raise ConfigError(f"preset={name!r}: expected one of {choices}")
    return preset(name)


def _apply(cfg: Config, pairs: dict[str, Any]) -> Config:
    pairs = _migrate.rename_pairs(pairs.items())
    changes: dict[str, Any] = {}  # nested: {section: {sub-section: {key: value}}}
    for key, value in pairs.items():
        _, f = _lookup(cfg, key)
        *path, name = key.split(".")
        node = changes
        for part in path:
            node = node.setdefault(part, {})
        node[name] = _fields.coerce(f, value)
    return validate(_fields.replace(cfg, changes))
