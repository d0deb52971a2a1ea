"""``python -m bench.scale_model [RESULTS] [--sections]``: the scale model of
docs/performance.md, computed from one ``make bench`` run's measurements (default
``bench/results.json``), beside the job rates measured at 1, 2, 4 and 8 actors in the same run.
``--sections``: also every table docs/performance.md quotes (the run's printed rows, grouped).
The 4- and 8-actor jobs run again with their actors on namespace hosts (2 per host,
:func:`bench.netns_bus.appo_actor_counts`), and every learner family's ``a`` and ``b`` come
from its shipped experiment in process (:mod:`bench.learner_costs`), where the run has them.

Per task, from the run:

- ``a``: an actor's seconds per env step on its own core (:mod:`bench.actor_speed`, K = 1 and
  K = 16 envs per process);
- ``b``: the learner's seconds per trained row, its update time over the rows it took
  (:mod:`bench.product_path`'s APPO jobs; on the shared machine, so an upper bound);
- the model: a job's env steps/s with N actors is ``min(N / a, 1 / b, cores / (a + b))``: the
  actors' production, the learner's consumption, or the machine's cores shared by both;
  one learner can feed ``a / b`` actors before they wait.

Printed as markdown tables; nothing here measures anything itself.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

DEFAULT = Path(__file__).resolve().parent / "results.json"


def per_row_costs(bench: dict[str, Any]) -> dict[str, dict[str, float]]:
    """``a`` (actor, K = 1 and 16) and ``b`` (learner) per task, in seconds per row."""
    speed = bench["actor_speed"]["tasks"]
    counts = bench["product_path"]["actor_counts"]
    out = {}
    for task, by_n in counts.items():
        one = by_n["1"]  # one actor: the learner's own rate, least disturbed by actors
        b = one["learner_seconds"]["update"] / max(1, one["env_steps"])
        out[task] = {
            "a": 1.0 / speed[task]["steps_per_s"]["1"],
            "a_k16": 1.0 / speed[task]["steps_per_s"]["16"],
            "b": b,
        }
    return out


def predicted(costs: dict[str, float], actors: int, cores: int, a_key: str = "a") -> float:
    a, b = costs[a_key], costs["b"]
    return min(actors / a, 1.0 / b, cores / (a + b))


def _table(header: str, rows: list[str]) -> list[str]:
    """A markdown table (``header`` a ``| a | b |`` row) after a blank line."""
    return ["", header, "|" + "---|" * header.count(" | ") + "---|", *rows]


def tables(results: dict[str, Any]) -> str:
    bench = results["benchmarks"]
    cores = int(results["machine"]["cores"])
    costs = per_row_costs(bench)
    lines = [
        f"Machine: {results['machine']['cpu_model']}, {cores} cores; run: `{results['command']}`.",
        *_table(
            "| task (APPO) | a: actor µs/step, K = 1 / 16 | b: learner µs/row | actors one "
            "learner feeds (a / b), K = 1 / 16 |",
            [
                f"| {task} | {1e6 * c['a']:.1f} / {1e6 * c['a_k16']:.1f} | {1e6 * c['b']:.1f} "
                f"| {c['a'] / c['b']:.2f} / {c['a_k16'] / c['b']:.2f} |"
                for task, c in costs.items()
            ],
        ),
        *_table(
            "| task (APPO) | actors | measured env steps/s | model | measured actor wait |",
            [
                f"| {task} | {n} | {row['env_steps_per_s']:,.0f} "
                f"| {predicted(costs[task], int(n), cores):,.0f} "
                f"| {100 * row['actor_wait_share']:.0f}% |"
                for task, by_n in bench["product_path"]["actor_counts"].items()
                for n, row in by_n.items()
            ],
        ),
    ]
    families = bench.get("learner_costs", {}).get("experiments")
    if families:
        lines += _table(
            "| experiment (in process, no bus) | a: actor µs/step | b: learner µs/row "
            "| actors one learner feeds (a / b) | updates in the run |",
            [
                f"| {name} (`{c['experiment']}`) | {1e6 * c['actor_s_per_step']:,.1f} "
                f"| {1e6 * c['learner_s_per_row']:,.1f} | {c['actors_one_learner_feeds']:.2f} "
                f"| {c['updates']} |"
                for name, c in families.items()
            ],
        )
    counts = bench.get("netns_bus", {}).get("appo_actor_counts")
    if counts:
        lines += _table(
            "| task (APPO) | actors | hosts | env steps/s, loopback / namespace hosts | model "
            "| actor wait, loopback / namespace hosts |",
            [
                f"| {task} | {n} | {int(n) // 2} | {w['loopback']['steps_per_s_in_job']:,.0f} / "
                f"{w['netns']['steps_per_s_in_job']:,.0f} "
                f"| {predicted(costs[task], int(n), cores):,.0f} "
                f"| {100 * w['loopback']['actor_shares']['wait']:.0f}% / "
                f"{100 * w['netns']['actor_shares']['wait']:.0f}% |"
                for task, by_n in counts.items()
                for n, w in by_n.items()
            ],
        )
    return "\n".join(lines)


SECTIONS = {
    "product path": ("zenrl train", "emitter job", "PPO in process"),
    "actors": ("one cartpole actor", "one emitter actor"),
    "envs": ("CartPole-v1", "zenrl/", "tetherball court"),
    "bus": ("ingest", "weights", "raw zenoh"),
}


def sections(results: dict[str, Any]) -> str:
    """The run's printed rows (:func:`bench.run.table_rows`) as one markdown table per section."""
    from bench.run import table_rows

    rows = table_rows(results)
    out = []
    for title, prefixes in SECTIONS.items():
        chosen = [r for r in rows if r[0].startswith(prefixes)]
        out += [f"### {title}", "", "| benchmark | measure | figure |", "|---|---|---|"]
        out += [f"| {name} | {measure} | {value} |" for name, measure, value in chosen]
        out.append("")
    return "\n".join(out)


def main(argv: list[str]) -> int:
    files = [a for a in argv if not a.startswith("--")]
    results = json.loads((Path(files[0]) if files else DEFAULT).read_text())
    if "--sections" in argv:
        print(sections(results))
    print(tables(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
