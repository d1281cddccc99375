"""What one scoring query may ask (light: no pyarrow, so the command line stays fast).

The bounds keep one query's cost known before any work: a payload over
``max_bytes`` is refused unread (and Zenoh itself is told to refuse messages much
larger, ``risknet serve``), a frame over ``max_agents`` before it is converted (the
pairs grow with its square), and a query over ``max_frames`` as the batches are read.
"""

from __future__ import annotations

from dataclasses import dataclass

#: [bytes] default bound of one query's payload
MAX_PAYLOAD_BYTES = 16 * 1024 * 1024
#: default bound of the frames one query carries (history for a forecast, oldest first)
MAX_FRAMES = 64
#: default bound of the agents in one frame (about 25 M ordered pairs at most)
MAX_AGENTS = 5000


@dataclass(frozen=True)
class QueryLimits:
    max_bytes: int = MAX_PAYLOAD_BYTES
    max_frames: int = MAX_FRAMES
    max_agents: int = MAX_AGENTS

    def __post_init__(self) -> None:
        if min(self.max_bytes, self.max_frames, self.max_agents) <= 0:
            raise ValueError("query limits must be > 0")
