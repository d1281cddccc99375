"""One simulation: the libsumo session (``session``), SUMO's step without the GIL
(``nogil_step``), the second thread that finishes steps (``finisher``), the run's
settings (``spec``) and its loop (``run``)."""
