"""netconvert runner and the content-hash network cache."""

from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
import subprocess
import tempfile
from collections.abc import Mapping
from pathlib import Path

from ._types import NetSource

#: bump when the generated XML or the cache layout changes meaning
SCHEMA_VERSION = 1
NET_NAME = "net.net.xml"

#: number of netconvert invocations in this process (tests use it to check the cache)
NETCONVERT_RUNS = 0

COMMON_ARGS = ("--offset.disable-normalization", "true")


def netconvert_binary() -> str:
    import sumo  # eclipse-sumo wheel; imported lazily

    return os.path.join(sumo.SUMO_HOME, "bin", "netconvert")


@functools.lru_cache(maxsize=1)
def sumo_version() -> str:
    """Version string of the SUMO tools used (the eclipse-sumo wheel)."""
    try:
        from importlib.metadata import version

        return "eclipse-sumo " + version("eclipse-sumo")
    except Exception:  # pragma: no cover - fallback without package metadata
        out = subprocess.run([netconvert_binary(), "--version"], capture_output=True, text=True)
        return out.stdout.splitlines()[0].strip() if out.stdout else "unknown"


def net_hash(family: str, net_params: Mapping[str, object], src: NetSource) -> str:
    payload = {
        "schema": SCHEMA_VERSION,
        "family": family,
        "params": {k: net_params[k] for k in sorted(net_params)},
        "files": [[name, content] for name, content in src.files],
        "args": list(COMMON_ARGS) + list(src.netconvert_args),
        "sumo": sumo_version(),
    }
    blob = json.dumps(payload, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()


def run_netconvert(src: NetSource, workdir: Path) -> None:
    global NETCONVERT_RUNS
    for name, content in src.files:
        (workdir / name).write_text(content, encoding="utf-8")
    cmd = [netconvert_binary(), *COMMON_ARGS, *src.netconvert_args, "--output-file", NET_NAME]
    NETCONVERT_RUNS += 1
    proc = subprocess.run(cmd, cwd=workdir, capture_output=True, text=True)
    (workdir / "netconvert.log").write_text(
        "$ " + " ".join(cmd) + "\n" + proc.stdout + proc.stderr, encoding="utf-8"
    )
    if proc.returncode != 0 or not (workdir / NET_NAME).is_file():
        raise RuntimeError(
            f"netconvert failed (exit {proc.returncode}) in {workdir}:\n{proc.stderr.strip()}"
        )


def ensure_net(
    family: str, net_params: Mapping[str, object], src: NetSource, cache_dir: Path
) -> tuple[Path, str, bool]:
    """Return (net file, hash, built_now); build into a temp dir and rename atomically."""
    h = net_hash(family, net_params, src)
    nets = Path(cache_dir) / "nets"
    final = nets / f"{family}-{h[:12]}"
    net = final / NET_NAME
    if net.is_file():
        return net, h, False
    nets.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{family}-", dir=nets))
    try:
        run_netconvert(src, tmp)
        meta = {
            "family": family,
            "params": dict(net_params),
            "hash": h,
            "sumo": sumo_version(),
            "schema": SCHEMA_VERSION,
        }
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
        try:
            os.rename(tmp, final)
        except OSError:
            # another process won the race (final exists and is complete): use theirs
            if not net.is_file():
                raise
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return net, h, True
