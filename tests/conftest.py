import signal

import numpy as np
import pytest

from risknet.frame import AgentKind, Frame, PairIndex, PairScores, ScoredSteps, concat_frames

# A shell script's background job (`pytest ... &`) starts with SIGINT ignored, and every
# process the tests start would inherit that: the tests of Ctrl-C would hear nothing.
# Ctrl-C as an interactive terminal gives it; the tests of an ignored SIGINT set it up.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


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


def batch_of(steps: list[PairScores]) -> ScoredSteps:
    """Steps' scores as the engine hands several over (rows one step after the other)."""
    frame, bounds = concat_frames([s.frame for s in steps])
    i = np.concatenate([s.pairs.i + bounds[k] for k, s in enumerate(steps)]).astype(np.int32)
    j = np.concatenate([s.pairs.j + bounds[k] for k, s in enumerate(steps)]).astype(np.int32)
    measures = {m: np.concatenate([s.measures[m] for s in steps]) for m in steps[0].measures}
    pair_bounds = np.concatenate([[0], np.cumsum([s.pairs.size for s in steps])])
    return ScoredSteps(tuple(s.frame for s in steps), PairScores(frame, PairIndex(i, j), measures),
                       bounds, pair_bounds.astype(np.int64))  # fmt: skip


@pytest.fixture
def frame_factory():
    return make_frame


@pytest.fixture(scope="session", autouse=True)
def isolated_net_cache(tmp_path_factory):
    """One network cache for the whole test session, apart from the user's. The
    compiled kernels are the user's: they are keyed by their source, so sharing them
    is safe, and a session does not compile them again."""
    import os

    from risknet.compiled import cache_root

    cache = tmp_path_factory.mktemp("net-cache")
    kernels = cache_root() / "kernels"
    try:
        kernels.mkdir(parents=True, exist_ok=True)
        (cache / "kernels").symlink_to(kernels, target_is_directory=True)
    except OSError:  # an unwritable home: the session compiles its own
        pass
    old = os.environ.get("RISKNET_CACHE")
    os.environ["RISKNET_CACHE"] = str(cache)
    yield cache
    if old is None:
        os.environ.pop("RISKNET_CACHE", None)
    else:
        os.environ["RISKNET_CACHE"] = old
