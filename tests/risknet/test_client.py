"""``risknet.client`` keeps the core's rule: importing it loads neither zenoh nor pyarrow
(they are imported when a frame is scored), and it encodes frames as the service
expects them (decoded back here with pyarrow)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pyarrow as pa

from risknet.client import encode_frames, frame_columns
from risknet.frame import Frame


def test_importing_the_client_loads_no_zenoh_or_pyarrow():
    code = (
        "import risknet.client, sys; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('zenoh', 'pyarrow', 'bridge')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_frames_are_one_record_batch_each_oldest_first():
    frame = Frame.from_kinematics(
        step=7, time=0.7, agent_id=["a", "b"], kind=[0, 1], x=[0.0, 10.0], y=[0.0, 3.5],
        heading=[0.0, np.pi / 2], speed=[10.0, 2.0], length=[4.5, 12.0], width=[1.8, 2.5],
    )  # fmt: skip
    payload = encode_frames([frame, {**frame_columns(frame), "step": np.full(2, 8)}])
    batches = list(pa.ipc.open_stream(payload))
    assert [b.num_rows for b in batches] == [2, 2]
    first = batches[0].to_pydict()
    assert first["kind"] == ["car", "truck"] and first["step"] == [7, 7]
    assert first["vy"][1] == 2.0 and abs(first["vx"][1]) < 1e-12  # speed along the heading
    assert batches[1].to_pydict()["step"] == [8, 8]
