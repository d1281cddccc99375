"""The scoring service: the engine behind a Zenoh queryable, for clients without SUMO.

``frames`` turns a query's Arrow IPC stream into Frames within documented bounds;
``service`` declares ``risknet/score`` and answers each query with the pairs table
(docs/zenoh.md, "Scoring service").
"""
