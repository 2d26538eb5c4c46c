"""The building blocks of the configuration's schema: `ConfigError`, `_field` (a field with
its doc and valid range) and `_Section` (a frozen section that validates itself on
construction). The sections themselves are in `rfusion_jax.config.schema` and
`rfusion_jax.config.channel`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from rfusion_jax.files import one_line

FILE_KEY = "<file>"  # the key of an error about a whole config file (unreadable, not YAML)


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or out of range, or a config file is
    unreadable; `source` names where the key was set (a file, or `--set KEY=VALUE`)."""

    def __init__(self, key: str, value: Any, why: str, source: str | None = None):
        self.key, self.value, self.why, self.source = key, value, why, source
        if key == FILE_KEY:
            super().__init__(f"config file {source or value}: {why}")
        else:
            where = f" (set in {source})" if source else ""
            super().__init__(f"config key '{key}' = {_brief(value)}{where}: {why}")

    def at(self, source: str | None) -> ConfigError:
        """The same error, naming `source` as where its key was set."""
        return ConfigError(self.key, self.value, self.why, source)


def _brief(value: Any) -> str:
    """`repr(value)` on one line, at most 120 characters."""
    return one_line(repr(value), 120)


def _field(default: Any, doc: str, *, lo: float | None = None, hi: float | None = None,
           lo_open: bool = False, choices: tuple[str, ...] | None = None) -> Any:
    """A config field with its doc and valid range [lo, hi] ((lo, hi] when lo_open)."""
    meta = {"doc": doc, "lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices}
    if isinstance(default, type) and dataclasses.is_dataclass(default):
        return dataclasses.field(default_factory=default, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _check_range(name: str, value: Any, meta: dict) -> None:
    items = value if isinstance(value, tuple) else (value,)
    for v in items:
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(name, value, "must be finite")
        lo, hi = meta.get("lo"), meta.get("hi")
        if lo is not None and (v <= lo if meta.get("lo_open") else v < lo):
            raise ConfigError(name, value, f"must be {'>' if meta.get('lo_open') else '>='} {lo}")
        if hi is not None and v > hi:
            raise ConfigError(name, value, f"must be <= {hi}")
    if meta.get("choices") is not None and value not in meta["choices"]:
        raise ConfigError(name, value, f"must be one of {list(meta['choices'])}")


class _Section:
    """Base of every config section: validates its own fields on construction."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            _check_range(f.name, getattr(self, f.name), f.metadata)
        self.check()

    def check(self) -> None:
        """Cross-field checks; raise ConfigError(field_name, value, why)."""


_frozen = dataclasses.dataclass(frozen=True)

Vec3 = tuple[float, float, float]
