"""Parametric SUMO scenario families (highD/inD/rounD-like) built with netconvert.

Networks are generated as plain XML, converted by the eclipse-sumo wheel's
``netconvert`` and cached by content hash; demand is generated from a numpy seed.
"""

from ._types import ParamSpec, ScenarioError, ScenarioFamily
from .core import (
    FAMILIES,
    MAX_DURATION_S,
    MAX_SEED,
    BuiltScenario,
    build,
    build_network,
    check_duration,
    check_seed,
    coerce_param,
    default_cache_dir,
    resolve_params,
)
from .netbuild import SCHEMA_VERSION

__all__ = [
    "FAMILIES",
    "MAX_DURATION_S",
    "MAX_SEED",
    "SCHEMA_VERSION",
    "BuiltScenario",
    "ParamSpec",
    "ScenarioError",
    "ScenarioFamily",
    "build",
    "build_network",
    "check_duration",
    "check_seed",
    "default_cache_dir",
    "coerce_param",
    "resolve_params",
]
