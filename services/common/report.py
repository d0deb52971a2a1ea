"""Evaluation tables for people (fixed-width text) and programs (JSON rows)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from shared.bus.messages import EvaluationRow


def row_json(task: str, row: EvaluationRow) -> dict[str, Any]:
    return {"task": task, **row.to_map()}


def format_table(rows: Iterable[Mapping[str, Any]]) -> str:
    """Rows with policy, episodes, mean_return, ci95_return, mean_length, success_rate, outcomes."""
    header = (
        f"{'policy':<24} {'episodes':>8} {'mean return':>18} {'length':>8} {'success':>8}  outcomes"
    )
    lines = [header, "-" * len(header)]
    for row in rows:
        outcomes = ", ".join(f"{k}={v}" for k, v in sorted(row["outcomes"].items()))
        lines.append(
            f"{row['policy']:<24} {row['episodes']:>8d} "
            f"{row['mean_return']:>10.1f} ± {row['ci95_return']:<6.1f}"
            f"{row['mean_length']:>8.1f} {100 * row['success_rate']:>7.0f}%  {outcomes}"
        )
    return "\n".join(lines)


def format_match_table(rows: Iterable[Mapping[str, Any]]) -> str:
    """Two-player match rows: policy (and opponent, if named), matches, matches_won, score,
    hit_rate and turns."""
    header = f"{'policy':<40} {'matches':>7} {'won':>5} {'score':>6} {'hit rate':>9} {'turns':>6}"
    lines = [header, "-" * len(header)]
    for row in rows:
        label = f"{row['policy']} vs {row['opponent']}" if "opponent" in row else row["policy"]
        lines.append(
            f"{label:<40} {row['matches']:>7d} {row['matches_won']:>5d} "
            f"{row['score']:>6d} {100 * row['hit_rate']:>8.0f}% {row['turns']:>6d}"
        )
    return "\n".join(lines)
