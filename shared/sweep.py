"""Parameter sweeps: a grid of experiment variants × seeds, and the tables that summarise it.

A sweep file names a base experiment, the axes (each value a label plus the dotted experiment
paths it sets), the seeds, and criteria on the final evaluation's mean return of the learned
policy. Each table groups all runs by one axis and gives, per label, the fraction of runs that
meet each criterion — the layout of Tables III–VI of the emitter paper.
"""

from __future__ import annotations

import copy
import itertools
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class AxisValue(_Strict):
    label: str = Field(min_length=1)
    set: dict[str, Any] = Field(description="dotted experiment path -> value")


class Axis(_Strict):
    name: str = Field(min_length=1)
    values: list[AxisValue] = Field(min_length=1)


class Criterion(_Strict):
    name: str
    above: float = Field(description="a run meets it when its final mean return is above this")


class Sweep(_Strict):
    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    experiment: str = Field(description="base experiment TOML, relative to the sweep file")
    seeds: list[int] = Field(min_length=1)
    overrides: dict[str, Any] = Field(default_factory=dict, description="set in every run")
    axes: list[Axis] = Field(min_length=1)
    criteria: list[Criterion] = Field(min_length=1)


@dataclass(frozen=True)
class SweepRun:
    run_id: str  # stable across invocations: resuming skips finished runs by it
    labels: dict[str, str]  # axis name -> value label
    seed: int
    experiment: dict[str, Any]


def set_path(table: dict[str, Any], dotted: str, value: Any) -> None:
    """Set ``table["a"]["b"] = value`` for ``"a.b"``, creating intermediate tables."""
    *parents, last = dotted.split(".")
    for part in parents:
        child = table.setdefault(part, {})
        if not isinstance(child, dict):
            raise ValueError(f"{dotted}: {part} is not a table")
        table = child
    table[last] = copy.deepcopy(value)


def parse_set_items(items: list[str]) -> dict[str, Any]:
    """``path=value`` pairs, the value in TOML syntax (``budget.env_steps=40000``)."""
    values = {}
    for item in items:
        path, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r} is not PATH=VALUE")
        try:
            values[path.strip()] = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            values[path.strip()] = raw  # a bare string
    return values


def load_sweep(path: str | Path) -> tuple[Sweep, dict[str, Any]]:
    """The sweep and its base experiment (as a raw table, validated per run later)."""
    path = Path(path)
    with open(path, "rb") as handle:
        sweep = Sweep.model_validate(tomllib.load(handle))
    with open(path.parent / sweep.experiment, "rb") as handle:
        base = tomllib.load(handle)
    return sweep, base


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-." else "_" for c in text)


def expand(sweep: Sweep, base: dict[str, Any]) -> list[SweepRun]:
    runs = []
    for combo in itertools.product(*(axis.values for axis in sweep.axes)):
        for seed in sweep.seeds:
            experiment = copy.deepcopy(base)
            for dotted, value in sweep.overrides.items():
                set_path(experiment, dotted, value)
            for value in combo:
                for dotted, setting in value.set.items():
                    set_path(experiment, dotted, setting)
            experiment["seed"] = seed
            labels = {axis.name: value.label for axis, value in zip(sweep.axes, combo, strict=True)}
            run_id = "__".join(_slug(v.label) for v in combo) + f"__s{seed}"
            runs.append(SweepRun(run_id, labels, seed, experiment))
    return runs


def tables(sweep: Sweep, results: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Per axis: one row per label with the run count and the fraction meeting each criterion.

    ``results`` rows carry ``labels`` and ``value`` (the final mean return; None for a failed
    run, which meets no criterion).
    """
    out: dict[str, list[dict[str, Any]]] = {}
    for axis in sweep.axes:
        rows = []
        for value in axis.values:
            group = [r for r in results if r["labels"].get(axis.name) == value.label]
            row: dict[str, Any] = {axis.name: value.label, "runs": len(group)}
            for criterion in sweep.criteria:
                met = [r["value"] is not None and r["value"] > criterion.above for r in group]
                row[criterion.name] = sum(met) / len(met) if met else float("nan")
            rows.append(row)
        out[axis.name] = rows
    return out


def markdown(sweep: Sweep, grouped: dict[str, list[dict[str, Any]]]) -> str:
    parts = []
    for axis_name, rows in grouped.items():
        header = [axis_name, "runs", *(c.name for c in sweep.criteria)]
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for row in rows:
            cells = [str(row[axis_name]), str(row["runs"])]
            cells += [f"{row[c.name]:.3f}" for c in sweep.criteria]
            lines.append("| " + " | ".join(cells) + " |")
        parts.append(f"### By {axis_name}\n\n" + "\n".join(lines))
    return "\n\n".join(parts) + "\n"
