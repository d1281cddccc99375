"""Engine configuration: one frozen parameter set per model, loadable from TOML.

A TOML file has one table per model; every key is optional::

    [neighbors]
    radius_m = 80.0

    [field]
    beta = 1.5
    angle = "velocity"
    k_by_kind = { pedestrian = 1.0, bicycle = 0.8 }

    [rss]
    response_time_s = 0.5

    [drf]
    t_la_s = 3.0

    [forecast]
    ego = "cv"
    omega = "decay"
    tau_s = 1.5
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass
from dataclasses import field as default
from pathlib import Path
from typing import Any

from risknet.baselines.drf import DRFParams
from risknet.baselines.rss import RSSParams
from risknet.field import FieldParams
from risknet.neighbors import NeighborParams
from risknet.probabilistic import ForecastParams


class ConfigError(ValueError):
    """A parameter file or override that cannot be used; the message is one line."""


@dataclass(frozen=True)
class EngineConfig:
    neighbors: NeighborParams = default(default_factory=NeighborParams)
    field: FieldParams = default(default_factory=FieldParams)
    rss: RSSParams = default(default_factory=RSSParams)
    drf: DRFParams = default(default_factory=DRFParams)
    forecast: ForecastParams = default(default_factory=ForecastParams)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_CLASSES = {
    "neighbors": NeighborParams,
    "field": FieldParams,
    "rss": RSSParams,
    "drf": DRFParams,
    "forecast": ForecastParams,
}


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _typed(value: object, hint: object, where: str) -> object:
    """``value`` as the parameter's declared type, or a ConfigError naming ``where``
    (the key), the value and the type expected."""
    if hint is float:
        if not _is_number(value) or not math.isfinite(value):
            raise ConfigError(f"{where}: bad value {value!r}; expected a finite number")
        return float(value)
    if hint is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ConfigError(f"{where}: bad value {value!r}; expected an integer")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: bad value {value!r}; expected true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: bad value {value!r}; expected a string")
        return value
    if typing.get_origin(hint) is dict:
        key_type, value_type = typing.get_args(hint)
        if not isinstance(value, dict):
            raise ConfigError(
                f"{where}: bad value {value!r}; expected a table of "
                f"{key_type.__name__} = {value_type.__name__}"
            )
        return {
            _typed(k, key_type, f"{where} key"): _typed(v, value_type, f"{where}.{k}")
            for k, v in value.items()
        }
    return value


def config_from_dict(data: dict[str, Any], source: str = "config") -> EngineConfig:
    unknown = set(data) - set(_CLASSES)
    if unknown:
        raise ConfigError(
            f"{source}: unknown section(s) {sorted(unknown)}; known: {sorted(_CLASSES)}"
        )
    parts = {}
    for section, cls in _CLASSES.items():
        values = data.get(section, {})
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: [{section}] must be a table")
        known = {f.name for f in dataclasses.fields(cls)}
        bad = set(values) - known
        if bad:
            raise ConfigError(
                f"{source}: unknown key(s) {sorted(bad)} in [{section}]; known: {sorted(known)}"
            )
        hints = typing.get_type_hints(cls)
        values = {k: _typed(v, hints[k], f"{source}: {section}.{k}") for k, v in values.items()}
        try:
            parts[section] = cls(**values)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{source}: [{section}] {exc}") from None
    return EngineConfig(**parts)


def with_overrides(config: EngineConfig, items: list[str]) -> EngineConfig:
    """Apply ``SECTION.KEY=VALUE`` overrides; VALUE is a TOML value (``1.5``, ``"velocity"``)."""
    data = config.to_dict()
    for item in items:
        target, sep, raw = item.partition("=")
        section, dot, key = target.strip().partition(".")
        if not sep or not dot or not key:
            raise ConfigError(f"--set expects SECTION.KEY=VALUE, got {item!r}")
        if section not in data:
            raise ConfigError(f"--set {item}: unknown section {section!r}; known: {sorted(data)}")
        if key not in data[section]:
            raise ConfigError(
                f"--set {item}: unknown key {key!r} in [{section}]; known: {sorted(data[section])}"
            )
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()  # a bare word is taken as a string
        data[section][key] = value
    return config_from_dict(data, source="--set")


def load_config(path: str | Path) -> EngineConfig:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"parameter file {path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read parameter file {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return config_from_dict(data, source=str(path))
