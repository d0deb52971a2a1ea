"""Active-sensing reproductions on ``zenrl/ActiveSensing-v0`` (Kwok and Fox, IROS 2004).

``zenrl figures active_sensing fig3 [--experiment experiments/active_sensing/lspi.toml]
[--episodes 1500] [--baselines POLICY,...] [--baseline-episodes 300] [--eval-episodes 300]``
    Fig. 3(a)(b): LSPI learning online, one policy evaluation per batch of episodes (the
    experiment's ``batch_episodes``), epsilon-greedy as the actors explore; average reward and
    success ratio per batch, with the hand-tuned baselines' levels over the same kind of
    episodes drawn as lines. Then the learned policy, frozen and greedy, on ``--eval-episodes``
    episodes, and its policy file. Writes ``<tag>_fig3.csv``, ``.png``, ``.json`` and
    ``<tag>_policy.msgpack`` under ``--out`` (default ``docs/results/active_sensing``).

``zenrl figures active_sensing table1 [--policies P,...] [--episodes 45] [--hard]``
    Table 1's columns for each policy on the same seeded episodes: goals, misses, average miss
    distance with its sd, kick failures (failed grabs) and lost balls; ``--hard`` plays them in
    ``zenrl/ActiveSensingHard-v0``, the stand-in for the real robots. ``<tag>_table1.md/.json``.
``zenrl figures active_sensing opponent [--policy FILE] [--episodes 1000]``
    Fig. 3(c): with a randomly placed opponent that walks to the ball and kicks it, the fraction
    of episodes with the ball lost per batch: the no-opponent policy ``--policy`` (a level),
    LSPI warm-started from its A and b (embedded into the ``eq6_opponent`` features) and LSPI
    from scratch. ``<tag>_opponent.csv`` / ``.png`` / ``.json``, and each run's final policy,
    ``<tag>_warm_start_policy.msgpack`` / ``<tag>_from_scratch_policy.msgpack``.
``zenrl figures active_sensing ceiling [--episodes 300] [--error-deg 2.5] [--task-arg K=V ...]``
    how well *any* sensing strategy could do: an oracle that knows its true pose error looks at
    the landmark nearest ahead (alternating with the second) whenever the heading error exceeds
    ``--error-deg`` or the position error 15 cm, and at the ball otherwise and below 30 cm - the
    pointing rule with a perfect trigger. ``<tag>_ceiling.json``.
``zenrl figures active_sensing looks [--policy P] [--episodes 200]``
    what a policy looks at as a function of the ball's estimated distance (the paper's analysis:
    landmarks at 25-30 cm before docking): ``<tag>_looks.csv`` / ``.png``.

The learner is the one the learner service hosts, fed the same transition batches an actor
sends (:mod:`studies.common.trials`); the bus is left out so the run is one process.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from typing import Any

from studies.active_sensing.learning import fig3, opponent
from studies.active_sensing.playing import ceiling, looks, table1

OUT = "docs/results/active_sensing"
EXPERIMENT = "experiments/active_sensing/lspi.toml"
DEFAULT_BASELINES = (
    "checkpoint:policies/active_sensing/pointing_tuned.msgpack,"
    "checkpoint:policies/active_sensing/panning_tuned.msgpack,ball"
)
DEFAULT_POLICIES = (
    "checkpoint:policies/active_sensing/active_sensing_lspi_seed0.msgpack,"
    "checkpoint:policies/active_sensing/pointing_tuned.msgpack,"
    "checkpoint:policies/active_sensing/panning_tuned.msgpack"
)
LEARNED = DEFAULT_POLICIES.split(",")[0]

FIGURES: dict[str, Callable[[argparse.Namespace], Any]] = {
    "fig3": fig3,
    "table1": table1,
    "opponent": opponent,
    "ceiling": ceiling,
    "looks": looks,
}


def _output_arguments(parser: argparse.ArgumentParser, tag: str) -> None:
    """Every figure's ``--tag`` (file name prefix) and ``--out`` (folder)."""
    parser.add_argument("--tag", default=tag)
    parser.add_argument("--out", default=OUT)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="zenrl figures active_sensing",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="figure", required=True)
    p = sub.add_parser("fig3", help="Fig. 3(a)(b): LSPI learning curves against tuned baselines")
    p.add_argument("--experiment", default=EXPERIMENT)
    p.add_argument("--episodes", type=int, default=1500)
    p.add_argument("--seed", type=int, default=None, help="default: the experiment's")
    p.add_argument("--baselines", default=DEFAULT_BASELINES)
    p.add_argument("--baseline-episodes", type=int, default=300)
    p.add_argument("--eval-episodes", type=int, default=300)
    _output_arguments(p, "fig3")
    p = sub.add_parser("table1", help="Table 1's columns (goals, misses, ...) per policy")
    p.add_argument("--policies", default=DEFAULT_POLICIES)
    p.add_argument("--episodes", type=int, default=45)
    p.add_argument("--seed", type=int, default=20_000)
    p.add_argument("--hard", action="store_true", help="zenrl/ActiveSensingHard-v0")
    _output_arguments(p, "table1")
    p = sub.add_parser("opponent", help="Fig. 3(c): ball lost with an opponent")
    p.add_argument("--experiment", default=EXPERIMENT)
    p.add_argument("--policy", default=LEARNED)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--level-episodes", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    _output_arguments(p, "fig3c")
    p = sub.add_parser("ceiling", help="an oracle-triggered pointing rule: the attainable rate")
    p.add_argument("--episodes", type=int, default=300)
    p.add_argument("--seed", type=int, default=10_000)
    p.add_argument("--error-deg", type=float, default=2.5)
    p.add_argument(
        "--task-arg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an env argument, TOML value (world={kick_direction_noise_deg=1.5})",
    )
    _output_arguments(p, "oracle")
    p = sub.add_parser("looks", help="what a policy looks at against the ball distance")
    p.add_argument("--policy", default=LEARNED)
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=30_000)
    _output_arguments(p, "learned")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    FIGURES[args.figure](args)
    return 0
