"""Two-arm robot tetherball (reps-tetherball paper): world, DMPs, REPS players."""
