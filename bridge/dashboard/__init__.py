"""``risknet dashboard``: a browser map of live runs (over Zenoh) and of stored runs.

``server`` (aiohttp: the page, its API, the live websocket), ``live`` (the
Zenoh watcher), ``stored`` (a run from Parquet), ``frames`` (one step as the
page draws it) and ``static/`` (the page itself: HTML, CSS and plain-canvas
JavaScript, shipped in the package). See docs/dashboard.md.
"""
