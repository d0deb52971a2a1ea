"""Sonar navigation (the thesis): Tables 3-4 and Figs. 16-18; see `.figures`."""
