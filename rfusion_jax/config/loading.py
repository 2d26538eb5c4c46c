"""Loading a `Config`: YAML files merged in order, dotted `--set KEY=VALUE` overrides, type
coercion against the schema's hints, and the error that names the file or override a bad key
came from; `to_dict`, `config_value`, `config_hash` and `describe` for headers and
documentation.

Entry points: `load_config` (files and overrides), `config_from_dict`, `read_config_file` and
`with_sections`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from rfusion_jax.config.fields import FILE_KEY, ConfigError
from rfusion_jax.config.schema import Config
from rfusion_jax.files import one_line


def _coerce(key: str, value: Any, hint: Any) -> Any:
    """Checks `value` against the field's type hint; ints are accepted for floats."""
    origin = typing.get_origin(hint)
    if origin is tuple:
        elems = typing.get_args(hint)
        if not isinstance(value, (list, tuple)) or len(value) != len(elems):
            raise ConfigError(key, value, f"must be a list of {len(elems)} numbers")
        return tuple(_coerce(key, v, t) for v, t in zip(value, elems))
    if hint is float:
        if isinstance(value, str):  # PyYAML reads 1e-3 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, value, "must be a number")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, value, "must be an integer")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, value, "must be true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(key, value, "must be a string")
        return value
    raise TypeError(f"unsupported config type {hint!r} for {key}")  # a bug in this module


def _build(cls: type, data: Any, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(prefix.rstrip(".") or "<root>", data, "must be a mapping")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in names:
            raise ConfigError(dotted, value, f"unknown key; known: {sorted(names)}")
        hint = hints[key]
        if isinstance(hint, type) and dataclasses.is_dataclass(hint):
            kwargs[key] = _build(hint, value, f"{dotted}.")
        else:
            kwargs[key] = _coerce(dotted, value, hint)
    try:
        return cls(**kwargs)
    except ConfigError as e:
        if e.key.startswith(prefix):  # raised by a nested _build, already dotted
            raise
        raise ConfigError(f"{prefix}{e.key}", e.value, e.why) from None


def _set_dotted(tree: dict, override: str) -> str:
    """Applies one `section.key=value` override to `tree`; returns the dotted key."""
    key, sep, raw = override.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(override, None, "an override must look like section.key=value")
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as e:
        raise ConfigError(key, raw, f"not a YAML value ({getattr(e, 'problem', e)})") from None
    value = _plain(value, key)
    *path, leaf = key.split(".")
    node = tree
    for part in path:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ConfigError(key, value, f"'{part}' is not a section")
        node = child
    node[leaf] = value
    return key


def _plain(value: Any, key: str) -> Any:
    """`value` as plain JSON data (YAML may also give dates, bytes or sets: refused)."""
    if isinstance(value, dict):
        return {str(k): _plain(v, f"{key}.{k}" if key else str(k)) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v, key) for v in value]
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    raise ConfigError(key or "<root>", value, f"a YAML {type(value).__name__} is not a config "
                                              f"value")


def _source_of(key: str, sources: dict[str, str]) -> str | None:
    """Where `key` (or the nearest section above it) was set, if anywhere."""
    parts = key.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in sources:
            return sources[".".join(parts[:n])]
    return None


def _merge(into: dict, tree: dict, sources: dict[str, str], source: str, prefix: str = ""):
    """Merges `tree` into `into` key by key (sections recursively), noting each key's source."""
    for key, value in tree.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value, sources, source, f"{dotted}.")
        else:
            into[key] = value
        sources[dotted] = source


def config_from_dict(data: dict, overrides: Sequence[str] = (),
                     sources: dict[str, str] | None = None) -> Config:
    """Builds a validated Config from a nested dict plus dotted `key=value` overrides.

    `sources` maps dotted keys of `data` to where they were set (a file); a `ConfigError` names
    the source of its key (the file, or the `--set` that set it last).
    """
    data = json.loads(json.dumps(data or {}))  # a deep copy we may edit
    sources = dict(sources or {})
    for override in overrides:
        try:
            sources[_set_dotted(data, override)] = f"--set {override}"
        except ConfigError as e:
            raise e.at(f"--set {override}") from None
    try:
        return _build(Config, data, "")
    except ConfigError as e:
        raise e.at(_source_of(e.key, sources)) from None


def read_config_file(path: str | Path) -> dict:
    """The mapping in one YAML config file; raises `ConfigError` naming the file when it is
    missing, unreadable, not UTF-8, not YAML or not a mapping of sections."""
    path = Path(path)
    fail = lambda why: ConfigError(FILE_KEY, str(path), why, str(path))  # noqa: E731
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise fail("no such config file") from None
    except OSError as e:
        raise fail(f"cannot read it ({e.strerror or e})") from None
    except UnicodeDecodeError as e:
        raise fail(f"not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset {e.start})"
                   ) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise fail(f"not valid YAML: {one_line(getattr(e, 'problem', None) or e)}{where}"
                   ) from None
    except RecursionError:
        raise fail("not valid YAML: nested too deeply") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise fail(f"must be a mapping of sections, got a YAML {type(data).__name__}")
    try:
        return _plain(data, "")
    except ConfigError as e:
        raise e.at(str(path)) from None


def load_config(path: str | Path | Sequence[str | Path], overrides: Sequence[str] = ()
                ) -> Config:
    """Loads one YAML config file, or several merged key by key (later files win), then the
    dotted `overrides`; missing keys take their defaults. A `ConfigError` names the file or
    the `--set` its key came from."""
    paths = [path] if isinstance(path, (str, Path)) else list(path)
    data: dict = {}
    sources: dict[str, str] = {}
    for p in paths:
        _merge(data, read_config_file(p), sources, str(p))
    return config_from_dict(data, overrides, sources)


def with_sections(cfg: Config, source: Config, sections: Sequence[str],
                  overrides: Sequence[str] = ()) -> Config:
    """`cfg` with the named top-level `sections` taken from `source`, then dotted `overrides`:
    e.g. a policy's config (what it was trained with) with the grasping or the robot's own
    sections from the config in use."""
    data = to_dict(cfg)
    for section in sections:
        data[section] = to_dict(getattr(source, section))
    return config_from_dict(data, overrides)


def to_dict(cfg: Any) -> dict:
    """The config as plain nested dicts and lists (YAML/JSON-ready)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def config_value(cfg: Config, key: str) -> Any:
    """The value of the dotted `key` (e.g. 'train.learning_rate') in `cfg`."""
    node = cfg
    for part in key.split("."):
        node = getattr(node, part)
    return node


def config_hash(cfg: Config) -> str:
    """A short stable hash of every value, recorded beside results and checkpoints."""
    blob = json.dumps(to_dict(cfg), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def describe(cls: type = Config, prefix: str = "") -> list[tuple[str, Any, str]]:
    """(dotted key, default, doc) for every field: the CLI prints it for `--help-config`."""
    rows = []
    defaults = cls()
    for f in dataclasses.fields(cls):
        value = getattr(defaults, f.name)
        if dataclasses.is_dataclass(value):
            rows += describe(type(value), f"{prefix}{f.name}.")
        else:
            rows.append((f"{prefix}{f.name}", value, f.metadata["doc"]))
    return rows

