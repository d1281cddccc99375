import numpy as np
import pytest

from risknet.frame import AgentKind, Frame


def make_frame(agents, step=0, time=0.0):
    """agents: list of dicts with id, kind, x, y, heading, speed and optional extras."""
    def col(key, default):
        return [a.get(key, default) for a in agents]

    return Frame.from_kinematics(
        step=step,
        time=time,
        agent_id=col("id", None),
        kind=[int(k) for k in col("kind", AgentKind.CAR)],
        x=col("x", 0.0),
        y=col("y", 0.0),
        heading=col("heading", 0.0),
        speed=col("speed", 0.0),
        length=col("length", 4.5),
        width=col("width", 1.8),
        lane=col("lane", ""),
        speed_limit=col("speed_limit", np.nan),
    )


@pytest.fixture
def frame_factory():
    return make_frame
