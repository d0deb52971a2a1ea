"""Learning algorithms, pure: no bus, no files, no clock. The learner service hosts them; studies,
bench and tests drive them in-process through :mod:`shared.algorithms.loop`."""
