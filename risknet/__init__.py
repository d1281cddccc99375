"""RiskNet risk engine: pure computation on Frames (no SUMO, no Zenoh, no files)."""

from risknet.config import ConfigError, EngineConfig, load_config
from risknet.engine import score_frame
from risknet.field import FieldParams, interaction_field
from risknet.frame import AgentKind, Frame, PairIndex, PairScores
from risknet.neighbors import NeighborParams, interacting_pairs

__all__ = [
    "AgentKind",
    "ConfigError",
    "EngineConfig",
    "FieldParams",
    "Frame",
    "NeighborParams",
    "PairIndex",
    "PairScores",
    "interacting_pairs",
    "interaction_field",
    "load_config",
    "score_frame",
]
