"""Defaults of external control (light: the command line reads them to build --help)."""

#: [s] default wait for a lock-step controller's reply
DEFAULT_CONTROLLER_TIMEOUT_S = 5.0
#: free-running messages kept between two steps (the oldest go first)
FREE_RUNNING_DEPTH = 64


def check_controller_key(text: str) -> str:
    """``text`` if it names one controller's queryable, else ValueError: a Zenoh key
    expression without wildcards (several matching queryables would race for the first
    reply, and ``risknet/**`` would reach the run's own queryables)."""
    import zenoh

    try:
        zenoh.KeyExpr(text)
    except Exception:  # zenoh's own error type
        raise ValueError(f"{text!r} is not a Zenoh key expression") from None
    if "*" in text:
        raise ValueError(f"{text!r} has a wildcard (*, ** or $*); give the controller's exact key")
    return text
