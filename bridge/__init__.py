"""Co-simulation side: the libsumo stepper, sinks, runs and the risknet command."""
