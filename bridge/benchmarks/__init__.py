"""Performance measurements. Each function returns a plain dict (JSON-ready).

``bridge.benchmarks.zenoh``: live publishing (latency, messages/s, the cost
of a slow subscriber to a run).
``bridge.benchmarks.campaign``: speed-up of a 4-run campaign on 2 local
workers over 1 (``campaign_speedup()``).
``bridge.benchmarks.predict``: trajectory-predictor latency for a 200-agent
step on one core (``predict_latency()``).
"""
