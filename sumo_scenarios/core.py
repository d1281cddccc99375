"""Public API: families registry, parameter resolution and build()."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import city, highway, intersection, roundabout
from ._types import ScenarioError, ScenarioFamily
from .netbuild import ensure_net

FAMILIES: dict[str, ScenarioFamily] = {
    f.name: f for f in (highway.FAMILY, intersection.FAMILY, roundabout.FAMILY, city.FAMILY)
}

ROUTES_NAME = "routes.rou.xml"
VTYPES_NAME = "vtypes.add.xml"

#: [s] the longest run: the whole demand is drawn and written as XML before SUMO
#: starts, so a duration is bounded to keep that in memory (one simulated day is
#: ~130,000 vehicles at the highway's highest demand; split longer studies into runs).
MAX_DURATION_S = 86_400.0


def check_duration(value: object) -> float:
    """``value`` as simulated seconds in (0, MAX_DURATION_S], or a ScenarioError."""
    try:
        duration = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        duration = float("nan")
    if isinstance(value, bool) or not 0 < duration <= MAX_DURATION_S:
        raise ScenarioError(
            f"bad duration {value!r}; expected simulated seconds in (0, {MAX_DURATION_S:g}]"
        )
    return duration


#: the largest seed: SUMO's --seed is a C int, and SUMO refuses more only once it
#: starts, after the network and the demand are built
MAX_SEED = 2**31 - 1


def check_seed(value: object) -> int:
    """``value`` as a seed in [0, MAX_SEED], or a ScenarioError."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ScenarioError(f"bad seed {value!r}; expected a whole number from 0 to {MAX_SEED}")
    if not 0 <= value <= MAX_SEED:
        raise ScenarioError(f"bad seed {value!r}; expected a whole number from 0 to {MAX_SEED}")
    return int(value)


def get_family(family: str) -> ScenarioFamily:
    try:
        return FAMILIES[family]
    except (KeyError, TypeError):
        raise ScenarioError(
            f"unknown scenario family {family!r}; allowed: {', '.join(sorted(FAMILIES))}"
        ) from None


def coerce_param(family: str, key: str, value: object) -> object:
    """One parameter's value parsed and range-checked on its own, without the family's
    checks across parameters (which need the other values: a sweep checks those per
    combination). ScenarioError as :func:`resolve_params` raises it."""
    specs = {p.name: p for p in get_family(family).params}
    if key not in specs:
        raise ScenarioError(f"{family}: unknown parameter {key!r}; allowed: {', '.join(specs)}")
    return specs[key].coerce(family, value)


def resolve_params(family: str, overrides: Mapping[str, object] | None) -> dict[str, object]:
    """Defaults merged with overrides; strings like "3", "true", "0.2" are parsed to the
    declared kind. Raises ScenarioError for unknown family, unknown parameter, bad type,
    out of range."""
    fam = get_family(family)
    out: dict[str, object] = {p.name: p.default for p in fam.params}
    for key, value in (overrides or {}).items():
        out[key] = coerce_param(family, key, value)
    fam.check(out)
    return out


@dataclass(frozen=True)
class BuiltScenario:
    family: str
    params: dict
    seed: int
    net_file: str  # path to the .net.xml (in the cache)
    route_files: tuple[str, ...]  # generated demand (written in out_dir)
    additional_files: tuple[str, ...]  # vTypes
    sumo_options: tuple[str, ...]  # family-specific SUMO options
    record_area: tuple[float, float, float, float] | None  # (xmin, xmax, ymin, ymax)
    net_hash: str

    def sumo_args(self) -> list[str]:
        """Convenience: ``-n/-r/-a`` plus the family options (without the binary)."""
        args = ["-n", self.net_file, "-r", ",".join(self.route_files)]
        if self.additional_files:
            args += ["-a", ",".join(self.additional_files)]
        return args + list(self.sumo_options)


def default_cache_dir() -> Path:
    """Where built networks are cached: the project's cache (``RISKNET_CACHE``, else
    ``~/.cache/risknet``), shared with the compiled kernels."""
    from risknet.compiled import cache_root

    return cache_root()


def build(
    family: str,
    params: Mapping[str, object] | None,
    seed: int,
    duration: float,
    out_dir: str | os.PathLike,
    cache_dir: str | os.PathLike | None = None,
) -> BuiltScenario:
    """Resolve params, build (or reuse) the cached network, write the seeded demand into
    out_dir."""
    fam = get_family(family)
    p = resolve_params(family, params)
    seed = check_seed(seed)
    duration = check_duration(duration)
    net_params = {s.name: p[s.name] for s in fam.params if s.affects_network}
    src = fam.network(p)
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    net, h, _ = ensure_net(family, net_params, src, cache)

    rng = np.random.default_rng(int(seed))
    dem = fam.demand(p, rng, duration)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    routes = out / ROUTES_NAME
    vtypes = out / VTYPES_NAME
    _write_atomic(vtypes, dem.vtypes_xml)
    _write_atomic(routes, dem.routes_xml)
    return BuiltScenario(
        family=family,
        params=dict(p),
        seed=int(seed),
        net_file=str(net.resolve()),
        route_files=(str(routes.resolve()),),
        additional_files=(str(vtypes.resolve()),),
        sumo_options=tuple(fam.sumo_options(p)),
        record_area=fam.record_area(p),
        net_hash=h,
    )


def build_network(
    family: str, params: Mapping[str, object] | None, cache_dir: str | os.PathLike | None = None
) -> tuple[Path, str]:
    """``(net file, net hash)`` of a family with ``params``: the network alone, from the
    cache or built now (a viewer of a stored run needs the road, not the demand)."""
    fam = get_family(family)
    p = resolve_params(family, params)
    net_params = {s.name: p[s.name] for s in fam.params if s.affects_network}
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    net, h, _ = ensure_net(family, net_params, fam.network(p), cache)
    return net.resolve(), h


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
