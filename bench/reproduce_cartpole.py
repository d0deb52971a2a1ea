"""``python -m bench.reproduce_cartpole --seeds 0 1 2``: the platform's proof job, per seed.

For each seed: start the embedded stack (:class:`services.launcher.Stack`, 2 actors, a fresh var
dir under ``build/reproduce/``), submit ``experiments/cartpole/ppo.toml`` with that seed through
the API, wait until the job ends, and record the env steps at stop, whether a periodic
evaluation of the learned policy reached the stop target (mean return >= 450) within the
300,000-step budget, wall-clock seconds and the final match rows. Writes
``bench/reproduce_cartpole.json``, prints a table, and exits non-zero unless every seed reached
the target.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import httpx

from services.common.api_client import ApiClient
from services.launcher import Stack

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENT = ROOT / "experiments" / "cartpole" / "ppo.toml"
OUT = Path(__file__).resolve().parent / "reproduce_cartpole.json"
VAR_ROOT = ROOT / "build" / "reproduce"


def _final_rows(job: dict[str, Any]) -> list[dict[str, Any]]:
    """The closing match's rows: the API gives a list (or a map with ``rows``)."""
    final = job.get("final_evaluation")
    if isinstance(final, dict):
        final = final.get("rows")
    return list(final or [])


def _learned(rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    return next((r for r in rows if r.get("policy") == "learned"), None)


def first_target_evaluation(
    evaluations: list[dict[str, Any]], target: float, budget: int
) -> dict[str, Any] | None:
    """The first periodic evaluation of the learned policy at or above ``target`` in budget."""
    for point in sorted(evaluations, key=lambda p: p.get("env_steps", 0)):
        if point.get("phase") != "periodic" or point.get("policy") != "learned":
            continue
        if point.get("mean_return", 0.0) >= target and point.get("env_steps", 0) <= budget:
            return point
    return None


def run_seed(
    seed: int, experiment: dict[str, Any], actors: int, timeout_s: float, run_tag: str
) -> dict[str, Any]:
    target = float(experiment["stop"]["eval_mean_return"])
    budget = int(experiment["budget"]["env_steps"])
    var_dir = VAR_ROOT / f"{run_tag}-seed{seed}"
    result: dict[str, Any] = {
        "seed": seed,
        "var_dir": str(var_dir),
        "target": target,
        "budget_env_steps": budget,
    }
    periodic: list[dict[str, Any]] = []  # last_evaluation as seen while polling

    def on_update(job: dict[str, Any]) -> None:
        last = job.get("last_evaluation")
        if last and (not periodic or periodic[-1] != last):
            periodic.append(last)

    stack = Stack(var_dir=var_dir, actors=actors, log_level="WARNING")
    stack_started = time.monotonic()
    try:
        stack.start()
        result["stack_start_s"] = time.monotonic() - stack_started
        client = ApiClient(stack.api_url, stack.token)
        try:
            submitted = time.monotonic()
            job = client.submit(experiment, seed=seed, actors=actors)
            job = client.wait(job["id"], timeout_s, on_update)
            result["wall_s"] = time.monotonic() - submitted
            curve = httpx.get(f"{stack.api_url}/jobs/{job['id']}/curve", timeout=10.0)
            evaluations = curve.json().get("evaluations", []) if curve.status_code == 200 else []
        finally:
            client.close()
    except Exception as exc:  # one seed failing must not hide the others' results
        result.update(
            state="error",
            error=f"{type(exc).__name__}: {exc}",
            reached=False,
            logs=str(stack.log_dir),
        )
        return result
    finally:
        stack.stop()

    # The curve has every evaluation; the polled last_evaluation values are a fallback.
    points = evaluations or [
        {"phase": e.get("phase"), "env_steps": e.get("env_steps", 0), **row}
        for e in periodic
        for row in e.get("rows", [])
    ]
    hit = first_target_evaluation(points, target, budget)
    last = job.get("last_evaluation") or {}
    learned_last = _learned(last.get("rows") or [])
    result.update(
        job_id=job["id"],
        state=job["state"],
        message=job.get("message", ""),
        env_steps=job["env_steps"],
        updates=job.get("updates"),
        weights_version=job.get("weights_version"),
        dropped=job.get("dropped", {}),
        reached=hit is not None,
        target_env_steps=hit.get("env_steps") if hit else None,
        target_mean_return=hit.get("mean_return") if hit else None,
        periodic_evaluations=len([p for p in points if p.get("phase") == "periodic"]),
        last_evaluation_mean_return=learned_last.get("mean_return") if learned_last else None,
        final_rows=_final_rows(job),
        logs=str(stack.log_dir),
    )
    return result


def format_table(results: list[dict[str, Any]]) -> str:
    header = (
        "seed",
        "state",
        "reached",
        "at steps",
        "env steps",
        "wall s",
        "final learned",
        "final pole_angle",
        "final random",
    )
    lines = [header]
    for r in results:
        final = {row.get("policy"): row.get("mean_return") for row in r.get("final_rows", [])}

        def num(value: Any, spec: str = ".1f") -> str:
            return "-" if value is None else format(value, spec)

        lines.append(
            (
                str(r["seed"]),
                r.get("state", "?"),
                "yes" if r.get("reached") else "no",
                num(r.get("target_env_steps"), "d"),
                num(r.get("env_steps"), "d"),
                num(r.get("wall_s"), ".0f"),
                num(final.get("learned")),
                num(final.get("pole_angle")),
                num(final.get("random")),
            )
        )
    widths = [max(len(row[i]) for row in lines) for i in range(len(header))]
    out = ["  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in lines]
    out.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.reproduce_cartpole", description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--actors", type=int, default=2)
    parser.add_argument("--experiment", type=Path, default=EXPERIMENT)
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument(
        "--timeout", type=float, default=None, help="seconds per seed (default: wall_seconds + 600)"
    )
    args = parser.parse_args(argv)

    with open(args.experiment, "rb") as handle:
        experiment = tomllib.load(handle)
    wall = float(experiment.get("budget", {}).get("wall_seconds", 3600.0))
    timeout = args.timeout or wall + 600.0
    run_tag = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%S")
    started = time.monotonic()
    results = []
    for seed in args.seeds:
        print(f"[reproduce] seed {seed} ...", file=sys.stderr, flush=True)
        result = run_seed(seed, experiment, args.actors, timeout, run_tag)
        print(
            f"[reproduce] seed {seed}: {result.get('state')} reached={result.get('reached')} "
            f"env_steps={result.get('env_steps')} wall={result.get('wall_s', 0):.0f} s"
            + (f" error={result['error']}" if "error" in result else ""),
            file=sys.stderr,
            flush=True,
        )
        results.append(result)
    reached = sum(1 for r in results if r.get("reached"))
    report = {
        "command": " ".join(getattr(sys, "orig_argv", sys.argv)),
        "experiment": str(args.experiment),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "duration_s": time.monotonic() - started,
        "seeds": args.seeds,
        "reached": reached,
        "results": results,
    }
    args.out.write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    print(format_table(results))
    print(
        f"\n{reached}/{len(results)} seeds reached mean evaluation return >= "
        f"{experiment['stop']['eval_mean_return']} within {experiment['budget']['env_steps']} "
        f"env steps; wrote {args.out}"
    )
    return 0 if reached == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
