"""Learning algorithms: pure update maths behind a small interface (observe, ready, update)."""
