"""The Parquet dataset: where files live and how they are written (``layout``), the
tables' schemas and columns (``tables``), the run's Parquet sink (``sinks``),
encounters and PET (``encounters``) and ``runs.parquet`` (``runs``)."""

from bridge.store.pyarrow_setup import defer_pandas

# before any module here converts an array: pyarrow then does not load pandas
# (bridge/store/pyarrow_setup.py)
defer_pandas()
