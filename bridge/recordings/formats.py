"""The recording formats by name: what ``risknet replay`` reads and ``risknet export``
writes (``bridge.recordings.replay.read_recording``, ``bridge.recordings.export``).

It imports nothing: the CLI builds its parser from these names without paying
for pandas and the engine.
"""

from __future__ import annotations

#: the leveLXData drone datasets with centred boxes and headings (bridge.recordings.drone)
DRONE_DATASETS = ("ind", "round", "exid")
REPLAY_FORMATS = ("highd", *DRONE_DATASETS)
EXPORT_FORMATS = ("highd", "ind", "round", "ssam")
