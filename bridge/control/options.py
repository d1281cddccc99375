"""Defaults of external control (light: the command line reads them to build --help)."""

#: [s] default wait for a lock-step controller's reply
DEFAULT_CONTROLLER_TIMEOUT_S = 5.0
#: free-running messages kept between two steps (the oldest go first)
FREE_RUNNING_DEPTH = 64
