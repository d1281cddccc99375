"""Live risk over Zenoh: the session (``bus``), alert rules (``alerts``), Arrow
tables on the wire (``codec``), the run's publisher (``sink``) and the public
subscriber API (``subscriber``). Names and defaults, light enough for the command
line's parser, are in ``options``.
"""
