"""Cutting a recording into Frames: the per-recording columns made once give the Frames
that the plain per-frame definition gives, and row lookups never cross frames."""

from __future__ import annotations

import numpy as np
from synthetic import highd_vehicles, write_highd

from bridge.recordings.highd import read_highd
from bridge.recordings.recording import find_rows, frames


def test_find_rows_never_spills_into_the_next_frame():
    frame = np.array([1, 1, 2, 2])
    track = np.array([0, 1, 0, 1])
    # track 2 is not in frame 1; with a key stride of max(track) + 1 = 2 its key would be
    # frame 2's track 0
    rows = find_rows(frame, track, np.array([1, 1, 2, 2]), np.array([1, 2, 0, -1]))
    assert rows.tolist() == [1, -1, 2, -1]


def test_recorded_leaders_count_only_in_frames_where_the_leader_is(tmp_path):
    vehicles = highd_vehicles(n_frames=5, count=3)
    vehicles[1]["frames"] = np.arange(1, 3)  # vehicle 2 leaves after frame 2
    write_highd(tmp_path, vehicles)
    rec, _ = read_highd(tmp_path)
    seen = list(frames(rec))
    assert [f.step for f in seen] == [1, 2, 3, 4, 5]
    for f in seen:
        # the plain definition, frame by frame
        rows = rec.frame == f.step
        leader, track = rec.leader[rows], rec.track[rows]
        present = np.isin(leader, track)
        expected_id = np.where(present, leader.astype(str), "")
        expected_gap = np.where(present, rec.leader_gap[rows], np.nan)
        assert f.leader_id.tolist() == expected_id.tolist()
        np.testing.assert_array_equal(f.leader_gap, expected_gap)
        assert f.leader_id.dtype == object and f.agent_id.dtype == object
    follower = list(seen[0].agent_id).index("1")
    assert [f.leader_id[follower] for f in seen] == ["2", "2", "", "", ""]
