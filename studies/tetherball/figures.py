"""Tetherball reproductions (reps-tetherball paper): Figs. 3-7 and Table I.

``zenrl figures tetherball fig3|fig4|fig5|fig6 [--seeds 3] [--episodes 2500]``
    contextual REPS learning curves, in process, one curve per setting, averaged over
    ``--seeds`` runs: Fig. 3 bases per joint (3, 4, 5), Fig. 4 demonstrations (1, 5, 10, 20),
    Fig. 5 rollouts per iteration (10, 25, 50), Fig. 6 value features (linear, squared,
    kernel). Every other setting is the experiment's (``experiments/tetherball/reps.toml``).
    The curve is the mean return (and hit rate) of the exploring rollouts per block of
    ``--block`` episodes. ``<tag>_<fig>.csv`` / ``.png`` / ``.json``.
``zenrl figures tetherball fig7 [--episodes 2500] [--eval-every 10] [--eval-episodes 20]``
    single-player hit rate of the learned player (greedy, on fixed throws) every
    ``--eval-every`` iterations against the analytical player's on the same throws; also
    writes the final policy (``<tag>_policy.msgpack``) and the first, before any REPS update
    (``<tag>_start_policy.msgpack``: eq. 9's fit to the demonstrations). ``--own-match-turns
    N`` also plays the greedy player N turns of its own matches at each evaluation, and the
    analytical player N turns of its own. ``--start-policy PATH`` starts REPS from a policy
    file instead of the experiment's demonstrations (its Sigma still scaled by the
    experiment's ``initial_sd_scale``): the same start under other REPS settings.
``zenrl figures tetherball table1 --policy PATH [--matches 25] [--max-turns N]``
    Table I: full matches of the learned player against the analytical one
    (``zenrl match --task tetherball`` under the hood; ``--max-turns`` overrides the rules'
    turn limit of 40); ``<tag>_table1.json`` / ``.md``.
``zenrl figures tetherball select --policies PATH... [--matches 25] [--seed 1000000]``
    model selection: each policy (``fig7 --keep-evaluated`` writes one per evaluation) plays
    its own matches on select seeds (shared/seeds.py; report seeds are refused), and the one
    with the most wins net of losses is chosen; ``<tag>_select.json`` / ``.md``.
``zenrl figures tetherball rally --policy PATH [--frames 16] [--stride 3]``
    a sequence of frames (side and top views) of one match's first turns; ``<tag>_rally.png``.
``zenrl figures tetherball openloop [--turns 60] [--demos 20] [--commit-s 0.5,0.75]``
    what an open-loop stroke can know when a turn starts (:mod:`.openloop`).

Every command takes ``--seed``, ``--experiment``, ``--tag``, ``--out`` (default
``docs/results/tetherball``) and ``--workers`` (parallel runs).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from typing import Any

from shared.seeds import SeedRole, first_seed
from studies.tetherball.defaults import EXPERIMENT, OUT
from studies.tetherball.fig7 import fig7
from studies.tetherball.matches import select, table1
from studies.tetherball.openloop import openloop
from studies.tetherball.rally import rally
from studies.tetherball.sweeps import SWEEPS, sweep

FIGURES: dict[str, Callable[[argparse.Namespace], Any]] = {
    **{name: sweep for name in SWEEPS},
    "fig7": fig7,
    "table1": table1,
    "select": select,
    "rally": rally,
    "openloop": openloop,
}


def _fig7_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", type=int, default=2500)
    p.add_argument("--eval-every", type=int, default=10)
    p.add_argument("--eval-episodes", type=int, default=30)
    p.add_argument(
        "--own-match-turns",
        type=int,
        default=0,
        help="also play the greedy player this many turns of its own matches at every evaluation",
    )
    p.add_argument(
        "--start-policy",
        default=None,
        help="start REPS from this policy file (a <tag>_start_policy.msgpack, say) instead of "
        "the experiment's demonstrations",
    )
    p.add_argument(
        "--keep-evaluated",
        action="store_true",
        help="also write each evaluated policy, <tag>_policy_iterNNN.msgpack",
    )


def _arguments(name: str, p: argparse.ArgumentParser) -> None:
    """The options of figure ``name`` beyond those every figure takes."""
    if name in SWEEPS:
        p.add_argument("--seeds", type=int, default=3)
        p.add_argument("--episodes", type=int, default=2500)
        p.add_argument("--block", type=int, default=100)
        p.add_argument("--workers", type=int, default=2)
    elif name == "fig7":
        _fig7_arguments(p)
    elif name == "select":
        p.set_defaults(seed=first_seed(SeedRole.SELECT))
        p.add_argument("--policies", nargs="+", required=True)
        p.add_argument("--matches", type=int, default=25)
        p.add_argument("--max-turns", type=int, default=None)
        p.add_argument("--workers", type=int, default=2)
    elif name == "table1":
        p.add_argument("--policy", required=True)
        p.add_argument("--matches", type=int, default=25)
        p.add_argument(
            "--max-turns",
            type=int,
            default=None,
            help="end a match after this many turns (MatchRules: 40)",
        )
    elif name == "openloop":
        p.add_argument("--turns", type=int, default=60)
        p.add_argument("--demos", type=int, default=20)
        p.add_argument(
            "--commit-s",
            default="0.5,0.75",
            help="comma-separated commitment horizons for the analytical player",
        )
    else:  # rally
        p.add_argument("--policy", required=True)
        p.add_argument("--frames", type=int, default=16)
        p.add_argument("--fps", type=float, default=30.0)
        p.add_argument("--stride", type=int, default=3)


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="zenrl figures tetherball")
    sub = parser.add_subparsers(dest="figure", required=True)
    for name in FIGURES:
        p = sub.add_parser(name)
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--experiment", default=EXPERIMENT)
        p.add_argument("--tag", default=name)
        p.add_argument("--out", default=OUT)
        _arguments(name, p)
    args = parser.parse_args(list(argv))
    FIGURES[args.figure](args)
    return 0
