"""``export``: a stored run to a highD or inD/rounD recording, or an SSAM .trj file."""

from __future__ import annotations

from pathlib import Path

from bridge.recordings.drone_export import write_drone
from bridge.recordings.errors import RecordingError
from bridge.recordings.formats import EXPORT_FORMATS
from bridge.recordings.highd_export import write_highd
from bridge.recordings.ssam import write_trj
from bridge.recordings.stored import read_stored_run

#: runs whose roads run along x, so that highD's axis-aligned boxes describe them
HIGHD_SCENARIOS = ("highway", "replay-highd")


def export_run(root, run_id: str, fmt: str, out, recording: int = 1) -> list[Path]:
    """Write run ``run_id`` of the dataset at ``root`` under ``out``; the files written.
    Everything is checked before the first file is written."""
    if fmt not in EXPORT_FORMATS:
        raise RecordingError(f"unknown format {fmt!r}; expected one of {', '.join(EXPORT_FORMATS)}")
    if fmt != "ssam" and not (isinstance(recording, int) and 1 <= recording <= 99):
        raise RecordingError(f"--recording {recording}: expected a number from 1 to 99 (NN)")
    run = read_stored_run(root, run_id)
    out = Path(out)
    # an earlier export is not replaced: pick another number or folder
    if fmt == "ssam":
        taken = [out / f"{run_id}.trj"] if (out / f"{run_id}.trj").exists() else []
    else:
        taken = sorted((out / "data").glob(f"{recording:02d}_*")) if (out / "data").is_dir() else []
    if taken:
        raise RecordingError(
            f"{taken[0]} exists already: export into another --out"
            + ("" if fmt == "ssam" else " or with another --recording")
        )
    if fmt == "highd":
        if run.scenario not in HIGHD_SCENARIOS:
            raise RecordingError(
                f"run {run_id} is a {run.scenario} run; highD describes straight highways "
                f"({', '.join(HIGHD_SCENARIOS)}): use --format ind, round or ssam"
            )
        return write_highd(run, out, recording)
    if fmt in ("ind", "round"):
        return write_drone(run, out, recording)
    name = f"{run_id}.trj"
    return write_trj(run, out / name)


__all__ = ["EXPORT_FORMATS", "export_run"]
