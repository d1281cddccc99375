"""Core types shared by the scenario families (no SUMO import here)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field


class ScenarioError(ValueError):
    """A user error: unknown family, unknown parameter, or a bad value.

    The message is one line naming the problem and the allowed values or range.
    """


_TRUE = {"1", "true", "yes", "on", "y", "t"}
_FALSE = {"0", "false", "no", "off", "n", "f"}


@dataclass(frozen=True)
class ParamSpec:
    """One scenario parameter: its type, default, documentation and allowed values."""

    name: str
    kind: type  # int, float, bool or str
    default: object
    help: str  # includes the unit
    choices: tuple | None = None
    minimum: float | None = None
    maximum: float | None = None
    affects_network: bool = True  # False: pure demand/metadata parameter (not in the net cache key)

    def to_dict(self) -> dict:
        """JSON-able description (for ``risknet scenarios --json``)."""
        return {
            "type": self.kind.__name__,
            "default": self.default,
            "help": self.help,
            "choices": list(self.choices) if self.choices else None,
            "minimum": self.minimum,
            "maximum": self.maximum,
        }

    def allowed(self) -> str:
        """Human-readable description of the allowed values."""
        if self.choices is not None:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        if self.kind is bool:
            return "true or false"
        lo = "-inf" if self.minimum is None else f"{self.minimum:g}"
        hi = "inf" if self.maximum is None else f"{self.maximum:g}"
        return f"a{'n' if self.kind is int else ''} {self.kind.__name__} in [{lo}, {hi}]"

    def coerce(self, family: str, value: object) -> object:
        """Parse/validate ``value`` to this parameter's kind; raise ScenarioError if invalid."""
        where = f"{family}: parameter {self.name!r}"
        bad = ScenarioError(f"{where}: bad value {value!r}; expected {self.allowed()}")
        kind = self.kind
        if kind is bool:
            if isinstance(value, bool):
                out: object = value
            elif isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
                out = value.strip().lower() in _TRUE
            elif isinstance(value, int) and value in (0, 1):
                out = bool(value)
            else:
                raise bad
        elif kind is int:
            if isinstance(value, bool):
                raise bad
            if isinstance(value, int):
                out = int(value)
            elif isinstance(value, float) and value.is_integer():
                out = int(value)
            elif isinstance(value, str):
                try:
                    out = int(value.strip())
                except ValueError:
                    raise bad from None
            else:
                raise bad
        elif kind is float:
            if isinstance(value, bool):
                raise bad
            if isinstance(value, (int, float)):
                out = float(value)
            elif isinstance(value, str):
                try:
                    out = float(value.strip())
                except ValueError:
                    raise bad from None
            else:
                raise bad
            if not math.isfinite(out):
                raise bad
        elif kind is str:
            if not isinstance(value, str):
                raise bad
            out = value.strip()
        else:  # pragma: no cover - programming error
            raise TypeError(f"unsupported parameter kind {kind!r}")
        if self.choices is not None and out not in self.choices:
            raise bad
        if self.minimum is not None and out < self.minimum:  # type: ignore[operator]
            raise bad
        if self.maximum is not None and out > self.maximum:  # type: ignore[operator]
            raise bad
        return out


@dataclass(frozen=True)
class NetSource:
    """Plain-XML network sources plus the netconvert arguments that build them.

    ``files`` maps a file name (e.g. ``"plain.edg.xml"``) to its content;
    ``netconvert_args`` refer to those names relative to the build directory.
    """

    files: tuple[tuple[str, str], ...]
    netconvert_args: tuple[str, ...]


@dataclass(frozen=True)
class Demand:
    """Generated demand: the vType additional file and the route file contents."""

    vtypes_xml: str
    routes_xml: str


@dataclass(frozen=True)
class ScenarioFamily:
    """A parametric scenario family and the functions that build it."""

    name: str
    description: str
    params: tuple[ParamSpec, ...]
    # internal builders
    network: Callable[[Mapping[str, object]], NetSource] = field(  # type: ignore[assignment]
        repr=False, compare=False, default=None
    )
    demand: Callable[..., Demand] = field(  # type: ignore[assignment]
        repr=False, compare=False, default=None
    )
    sumo_options: Callable[[Mapping[str, object]], tuple[str, ...]] = field(
        repr=False, compare=False, default=lambda p: ()
    )
    record_area: Callable[[Mapping[str, object]], tuple[float, float, float, float] | None] = field(
        repr=False, compare=False, default=lambda p: None
    )
    check: Callable[[Mapping[str, object]], None] = field(
        repr=False, compare=False, default=lambda p: None
    )

    def param(self, name: str) -> ParamSpec:
        for p in self.params:
            if p.name == name:
                return p
        raise KeyError(name)
