"""What every tetherball study shares: the task, the default experiment, and the seed ranges that
keep learning throws, evaluation throws and own matches apart (from each other and from the
demonstrations' :data:`shared.tasks.tetherball.demonstrations.DEMONSTRATION_SEEDS`)."""

from __future__ import annotations

TASK = "tetherball"
EXPERIMENT = "experiments/tetherball/reps.toml"
OUT = "docs/results/tetherball"
LEARN_SEEDS = 2_000_000
EVAL_SEEDS = 3_000_000
OWN_MATCH_SEED = 4_000_000  # fig7 --own-match-turns: the greedy player's own matches start here
