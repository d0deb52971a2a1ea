"""Table I and model selection: full matches of learned players against the analytical one."""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from services.evaluator.contenders import CHECKPOINT_PREFIX, PolicyNotFound, resolve_policy
from shared.experiment import load_experiment
from shared.seeds import check_choice_seeds
from shared.tasks import get_task
from studies.tetherball.defaults import TASK


def _checkpoint(path: str) -> str:
    """A policy file's name for :func:`resolve_policy`, with or without its prefix."""
    return CHECKPOINT_PREFIX + path.removeprefix(CHECKPOINT_PREFIX)


def _require_files(policies: Sequence[str]) -> None:
    """Fail before any match is played, naming every policy that :func:`resolve_policy` cannot
    read (a missing file, or one that is not a policy file) and why."""
    task = get_task(TASK)
    missing = []
    for path in policies:
        try:
            resolve_policy(task, _checkpoint(path))
        except PolicyNotFound as exc:
            missing.append(f"{path} ({exc})")
    if missing:
        raise SystemExit(f"zenrl: no policy file at {', '.join(missing)}")


def _rules(args: argparse.Namespace) -> dict[str, int]:
    if args.max_turns is not None and args.max_turns < 1:
        raise SystemExit(f"zenrl: --max-turns must be at least 1, got {args.max_turns}")
    return {} if args.max_turns is None else {"max_turns": args.max_turns}


def _against_analytical(job: tuple[str, int, int, dict, dict]) -> list[dict]:
    """The rows of ``matches`` matches from ``seed`` between the policy file and the
    analytical player (``job``: path, matches, seed, task_args, rules)."""
    path, matches, seed, task_args, rules = job
    task = get_task(TASK)
    assert task.two_player_matches is not None
    contenders = {
        "analytical": resolve_policy(task, "analytical"),
        "learned": resolve_policy(task, _checkpoint(path)),
    }
    return task.two_player_matches(contenders, matches, seed, task_args, rules)


def _by_table(rows: list[dict], key: str, label: str) -> list[str]:
    """A hit-rate table per kind of ball (``by_speed``, ``by_incoming``)."""
    columns = list(rows[0][key]) if rows else []
    lines = [
        "",
        "| player | " + " | ".join("hit rate, " + label.format(c) for c in columns) + " |",
        "|---|" + "---:|" * len(columns),
    ]
    for r in rows:
        cells = [f"{h / n:.0%} ({h} of {n})" if n else "-" for h, n in r[key].values()]
        lines.append("| " + r["policy"] + " | " + " | ".join(cells) + " |")
    return lines


def _how_matches_ended(rows: list[dict]) -> str:
    ended = rows[0]["ended_by"]
    stopped = ", ".join(f"after a hit of {r['policy']} {r['stopped_after_own_hit']}" for r in rows)
    speeds = ", ".join(f"{r['hit_speed_median']:.2f} m/s ({r['policy']})" for r in rows)
    untouched = ", ".join(f"{r['along_passed_untouched']} ({r['policy']})" for r in rows)
    return (
        f"{rows[0]['matches_drawn']} of {rows[0]['matches']} matches drawn. "
        f"Ended: wound up {ended['wound_up']}, ball stopped {ended['stopped']} ({stopped}), "
        f"at the turn limit {ended['max_turns']}. The ball left the hits at {speeds} (median). "
        "Balls coming along a player's way that went past it untouched (scoring for nobody): "
        f"{untouched}."
    )


def table1_markdown(rows: list[dict]) -> str:
    lines = ["| player | hit rate | matches won | total score |", "|---|---:|---:|---:|"]
    lines += [
        f"| {r['policy']} | {r['hit_rate']:.0%} | {r['matches_won']}/{r['matches']} | "
        f"{r['score']} |"
        for r in rows
    ]
    lines += _by_table(rows, "by_speed", "ball at {}")
    lines += _by_table(rows, "by_incoming", "ball coming {}")
    if rows:
        lines += ["", _how_matches_ended(rows)]
    return "\n".join(lines)


def table1(args: argparse.Namespace) -> list[dict]:
    experiment = load_experiment(args.experiment)
    rules = _rules(args)
    _require_files([args.policy])
    job = (args.policy, args.matches, args.seed, dict(experiment.task_args), rules)
    rows = _against_analytical(job)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = table1_markdown(rows)
    (out / f"{args.tag}_table1.md").write_text(table + "\n")
    summary = {
        "matches": args.matches,
        "seed": args.seed,
        "policy": args.policy,
        "rules": rules,
        "rows": rows,
    }
    (out / f"{args.tag}_table1.json").write_text(json.dumps(summary, indent=2))
    print(table)
    return rows


def best_candidate(candidates: Sequence[Mapping[str, Any]]) -> int:
    """The candidate that wins the most matches net of those it loses; ties go to the larger
    hit-rate lead over the analytical player, then to the later candidate (more updates)."""
    if not candidates:
        raise ValueError("select: no candidate policies")

    def merit(k: int) -> tuple[int, float, int]:
        c = candidates[k]
        return c["won"] - c["lost"], c["hit_rate"] - c["analytical_hit_rate"], k

    return max(range(len(candidates)), key=merit)


def select(args: argparse.Namespace) -> dict[str, Any]:
    """Model selection on matches of their own: each of ``--policies`` plays ``--matches``
    matches from ``--seed`` (by default the first select seed; report seeds are refused) and
    :func:`best_candidate` is chosen. Table I and ``zenrl report`` then play the chosen one on
    matches it was not chosen on."""
    try:
        seed_role = check_choice_seeds(args.seed, args.matches, "zenrl figures tetherball select")
    except ValueError as exc:
        raise SystemExit(str(exc)) from None
    experiment = load_experiment(args.experiment)
    rules = _rules(args)
    _require_files(args.policies)
    task_args = dict(experiment.task_args)
    jobs = [(path, args.matches, args.seed, task_args, rules) for path in args.policies]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        tables = list(pool.map(_against_analytical, jobs))
    candidates = []
    for path, table in zip(args.policies, tables, strict=True):
        rows = {r["policy"]: r for r in table}
        learned, analytical = rows["learned"], rows["analytical"]
        candidates.append(
            {
                "policy": path,
                "won": learned["matches_won"],
                "lost": analytical["matches_won"],
                "drawn": learned["matches_drawn"],
                "hit_rate": learned["hit_rate"],
                "analytical_hit_rate": analytical["hit_rate"],
            }
        )
    best = best_candidate(candidates)
    lines = ["| policy | hit rate, learned / analytical | won / lost / drawn |", "|---|---|---|"]
    for k, c in enumerate(candidates):
        name = f"**{Path(c['policy']).name}**" if k == best else Path(c["policy"]).name
        lines.append(
            f"| {name} | {c['hit_rate']:.0%} / {c['analytical_hit_rate']:.0%} "
            f"| {c['won']} / {c['lost']} / {c['drawn']} |"
        )
    summary = {
        "matches": args.matches,
        "seed": args.seed,
        "seed_role": seed_role.value,
        "experiment": args.experiment,
        "rules": rules,
        "candidates": candidates,
        "chosen": candidates[best]["policy"],
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.tag}_select.md").write_text("\n".join(lines) + "\n")
    (out / f"{args.tag}_select.json").write_text(json.dumps(summary, indent=2))
    print("\n".join(lines) + f"\nchosen: {summary['chosen']}")
    return summary
