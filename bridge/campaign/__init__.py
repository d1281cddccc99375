"""Headless campaigns: a TOML matrix of scenarios x event lists x seeds, run on a
local process pool (default) or on Ray, into one dataset, resumable.

``risknet campaign FILE.toml [--workers N] [--engine local|ray] [--out DIR]
[--address RAY_ADDRESS] [--force] [--dry-run]``.

- The file is checked completely before anything runs: an unknown key, a bad
  type, an unknown scenario, parameter or event is one line naming the file,
  the line and the key (:class:`CampaignError`, exit code 2).
- Every run gets a deterministic id, ``<scenario>-s<seed>-<hash8>``, from the
  campaign name, the scenario, its resolved parameters, the resolved events,
  the seed, the duration, the step length, the engine parameters and the
  extra SUMO options. Running the same campaign again into the same root
  skips the runs whose row in ``runs.parquet`` says ``completed`` and redoes
  the others (``--force`` redoes all), after removing whatever a previous
  attempt left of them (their partitions in every table and ``_inputs/R``).
- ``local``: one fresh ``spawn``-ed process per run (libsumo holds one
  simulation per process), at most ``--workers`` at once. The parent watches
  each process: a run that raises, or whose process dies (segfault,
  SIGKILL), is marked ``failed`` with the reason and the campaign goes on.
- ``ray``: each run is a Ray task with ``max_calls=1`` (a fresh worker process
  per run) and ``max_retries=0``; ``--address`` points it at a cluster, whose
  nodes must see the dataset root at the same path (shared storage).
- Zenoh publishing is off in campaign runs unless the file asks for it
  (``zenoh = true`` or ``zenoh = { connect = ["tcp/HOST:PORT"] }``).
"""
