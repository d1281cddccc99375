"""Real recordings in, simulations out: the leveLXData drone formats (highD, inD,
rounD, exiD) read into Frames and replayed through the engine, and stored runs
written back as highD/inD recordings or FHWA SSAM ``.trj`` files
(docs/recordings.md)."""
