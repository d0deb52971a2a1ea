"""Modular RL on the foraging Khepera: Fig. 2, Table 3 and the 300-trial study; see `.figures`."""
