"""Robot tetherball (the REPS paper): Figs. 3-7, Table I, rallies, diagnostics; see `.figures`."""
