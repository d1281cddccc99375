"""The Parquet dataset: where files live and how they are written (``layout``), the
tables' schemas and columns (``tables``), the run's Parquet sink (``sinks``),
encounters and PET (``encounters``) and ``runs.parquet`` (``runs``)."""
