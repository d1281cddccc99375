"""One campaign into one dataset root at a time, its worker processes included.

The campaign's process takes an exclusive ``flock`` on a lock file beside the
data, which fails at once if another process holds the file, then turns it into a
shared lock. Each local worker process takes a shared lock on the same file as it
starts. A second ``risknet campaign`` of the same name into the same root asks for
the exclusive lock, and is refused while the campaign's process **or any of its
workers** is alive: a worker whose parent was killed with SIGKILL must not write
the runs that the second campaign is redoing. (Such a worker stops soon anyway:
``bridge.campaign.workers`` asks the kernel to interrupt it when its parent dies.)

``flock`` belongs to Linux and the BSDs; campaigns need it, as the rest of the
service needs libsumo on Linux.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
from pathlib import Path

from bridge.campaign.spec import CampaignError


def lock_path(root: Path, name: str) -> Path:
    digest = hashlib.sha256(name.encode()).hexdigest()[:8]
    return Path(root) / f".campaign-{digest}.lock"


@contextlib.contextmanager
def campaign_lock(root: Path, name: str):
    """Hold the campaign's lock in this process for the ``with`` block; yields the lock
    file's path (for the workers, :func:`hold_shared`). Raises CampaignError if another
    process (a campaign or one of its workers) holds it."""
    root.mkdir(parents=True, exist_ok=True)
    path = lock_path(root, name)
    with open(path, "a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            # shared from here, so that the workers can hold it too; a second campaign's
            # exclusive request still fails while any of them does
            fcntl.flock(lock, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            raise CampaignError(
                f"campaign {name!r} is already running into {root} (another risknet process, "
                "or a worker of one that was killed and is still stopping)"
            ) from None
        try:
            yield path
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def hold_shared(path: Path):
    """In a worker: the campaign's lock, shared, held until this process exits (the open
    file is returned; keep it). None if the lock is held exclusively: a new campaign
    has started since this worker's own campaign died, and the worker must not run."""
    lock = open(path, "a+")  # noqa: SIM115 - held for the process's life
    try:
        fcntl.flock(lock, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.close()
        return None
    return lock


__all__ = ["campaign_lock", "hold_shared", "lock_path"]
