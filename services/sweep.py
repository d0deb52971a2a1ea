"""``zenrl sweep``: run every variant of a sweep as a job on the stack, resumably.

Each finished run is appended to ``<var>/sweeps/<name>/results.jsonl`` as soon as it ends, so an
interrupted sweep (Ctrl-C, a killed machine) resumes where it stopped: runs already recorded are
skipped. A record counts only for the experiment it was run on (its SHA-256 is kept with it): a
run whose experiment has changed since (the sweep file, its base experiment, ``--set``) runs
again, and the tables hold only records of the experiments as they are now. The tables are
rewritten after every run.
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

from services.common.api_client import ApiClient
from shared.sweep import Sweep, SweepRun, expand, load_sweep, markdown, set_path, tables

log = logging.getLogger(__name__)


def experiment_digest(experiment: dict[str, Any]) -> str:
    """SHA-256 of a run's experiment table (canonical JSON; a TOML date as its text)."""
    text = json.dumps(experiment, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def read_results(path: Path) -> dict[str, dict[str, Any]]:
    """The last record of each run id in ``path`` (none for a missing file)."""
    done: dict[str, dict[str, Any]] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    log.warning("skipping a torn line in %s", path)  # a kill mid-write
                    continue
                done[record["run_id"]] = record
    return done


def final_value(job: dict[str, Any]) -> float | None:
    rows = (job.get("final_evaluation") or {}).get("rows") or []
    learned = [r for r in rows if r["policy"] == "learned"]
    return float(learned[0]["mean_return"]) if job["state"] == "done" and learned else None


def run_one(client: ApiClient, run: SweepRun, timeout: float) -> dict[str, Any]:
    started = time.monotonic()
    job = client.submit(run.experiment)
    try:
        job = client.wait(job["id"], timeout)
    except BaseException:
        client.stop(job["id"])  # leave the stack free for the resumed sweep
        raise
    rows = (job.get("final_evaluation") or {}).get("rows") or []
    return {
        "run_id": run.run_id,
        "experiment_sha256": experiment_digest(run.experiment),
        "labels": run.labels,
        "seed": run.seed,
        "job_id": job["id"],
        "state": job["state"],
        "env_steps": job["env_steps"],
        "value": final_value(job),
        "final_rows": rows,
        "wall_s": round(time.monotonic() - started, 1),
    }


def write_outputs(sweep: Sweep, results: list[dict[str, Any]], out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    grouped = tables(sweep, results)
    md = out_dir / f"{sweep.name}_tables.md"
    md.write_text(markdown(sweep, grouped))
    with open(out_dir / f"{sweep.name}_tables.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["axis", "label", "runs", *(c.name for c in sweep.criteria)])
        for axis_name, rows in grouped.items():
            for row in rows:
                writer.writerow(
                    [axis_name, row[axis_name], row["runs"], *(row[c.name] for c in sweep.criteria)]
                )
    with open(out_dir / f"{sweep.name}_runs.csv", "w", newline="") as handle:
        axes = [axis.name for axis in sweep.axes]
        writer = csv.writer(handle)
        writer.writerow(["run_id", *axes, "seed", "state", "env_steps", "final_mean_return"])
        for r in results:
            labels = [r["labels"][a] for a in axes]
            writer.writerow(
                [r["run_id"], *labels, r["seed"], r["state"], r["env_steps"], r["value"]]
            )
    return md


def run_sweep(
    sweep_path: str,
    client: ApiClient,
    state_dir: Path,
    out_dir: Path,
    seeds: list[int] | None = None,
    set_values: dict[str, Any] | None = None,
    timeout_per_run: float = 7200.0,
) -> list[dict[str, Any]]:
    sweep, base = load_sweep(sweep_path)
    if seeds or set_values:
        # A variant of the sweep (e.g. the reduced grid) keeps its own results and tables, so
        # that resuming the full sweep never mistakes a reduced run for a finished one.
        tag = json.dumps({"seeds": seeds, "set": set_values}, sort_keys=True)
        digest = hashlib.sha256(tag.encode()).hexdigest()[:8]
        sweep = sweep.model_copy(
            update={"name": f"{sweep.name}-{digest}", "seeds": seeds or sweep.seeds}
        )
    for dotted, value in (set_values or {}).items():
        set_path(base, dotted, value)
    runs = expand(sweep, base)
    results_path = state_dir / sweep.name / "results.jsonl"
    results_path.parent.mkdir(parents=True, exist_ok=True)
    recorded = read_results(results_path)
    done = {
        run.run_id: recorded[run.run_id]
        for run in runs
        if run.run_id in recorded
        and recorded[run.run_id].get("experiment_sha256") == experiment_digest(run.experiment)
    }
    changed = sum(1 for run in runs if run.run_id in recorded and run.run_id not in done)
    todo = [run for run in runs if run.run_id not in done]
    print(
        f"sweep {sweep.name}: {len(runs)} runs, {len(runs) - len(todo)} already done",
        file=sys.stderr,
    )
    if changed:
        print(
            f"    {changed} recorded run(s) were made from an experiment that has changed since "
            "(or before records named theirs): they run again",
            file=sys.stderr,
        )
    for i, run in enumerate(todo, 1):
        print(f"[{i}/{len(todo)}] {run.run_id}", file=sys.stderr, flush=True)
        record = run_one(client, run, timeout_per_run)
        with open(results_path, "a") as handle:
            handle.write(json.dumps(record) + "\n")
        done[run.run_id] = record
        print(f"    {record['state']}: final mean return {record['value']}", file=sys.stderr)
        write_outputs(sweep, [done[r.run_id] for r in runs if r.run_id in done], out_dir)
    results = [done[r.run_id] for r in runs if r.run_id in done]
    write_outputs(sweep, results, out_dir)
    return results
