"""``make chaos``: every chaos scenario ``--rounds`` times on one embedded stack, then
docs/reliability.md with each figure and the command that made it.

    python -m tests.chaos.run --rounds 3 --out docs/reliability.md

A scenario whose assertion fails is recorded as a failure with its message and the run goes on;
the exit status is 1 if any failed.
"""

from __future__ import annotations

import argparse
import json
import platform
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from services.launcher import Stack
from tests.chaos import scenarios

COMMAND = "make chaos"  # = python -m tests.chaos.run --rounds $(CHAOS_ROUNDS)


def _scenarios(per_key: int) -> list[tuple[str, Callable[..., dict[str, Any]]]]:
    kills = [
        (f"SIGKILL {role}", lambda st, cl, role=role: scenarios.kill_role(st, cl, role))
        for role in ("evaluator", "learner", "actor-1", "api", "router")
    ]
    return [
        ("bus fuzz", lambda st, cl: scenarios.bus_fuzz(st, cl, per_key=per_key)),
        ("hostile messages", scenarios.hostile_messages),
        *kills,
        ("stop a frozen learner's job", scenarios.stop_a_hung_job),
        ("poisoned requests", scenarios.poisoned_requests),
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--per-key", type=int, default=150, help="fuzz payloads per key")
    parser.add_argument("--out", default="docs/reliability.md")
    args = parser.parse_args(argv)
    # SIGTERM (a timeout, a supervisor) unwinds through the stack's exit, which stops its
    # processes: they run in sessions of their own and would be left behind otherwise.
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    results: list[dict[str, Any]] = []
    started = time.monotonic()
    with tempfile.TemporaryDirectory() as var, Stack(var_dir=Path(var), actors=2) as stack:
        client = scenarios.Client(stack)
        try:
            for round_index in range(args.rounds):
                for name, scenario in _scenarios(args.per_key):
                    t0 = time.monotonic()
                    try:
                        figures, error = scenario(stack, client), ""
                    except Exception as exc:  # recorded, and the next scenario runs
                        figures, error = {}, f"{type(exc).__name__}: {exc}"
                        traceback.print_exc()
                    row = {
                        "round": round_index,
                        "scenario": name,
                        "ok": not error,
                        "error": error[:500],
                        "seconds": round(time.monotonic() - t0, 1),
                        **figures,
                    }
                    print(json.dumps(row), flush=True)
                    results.append(row)
        finally:
            client.close()
            restarts = dict(stack.restarts)
    fuzzer = api_fuzzer()
    results.append(fuzzer)
    Path(args.out).write_text(report(results, restarts, args, time.monotonic() - started))
    return 0 if all(r["ok"] for r in results) else 1


API_FUZZER_TEST = (
    "tests/test_openapi.py::test_schemathesis_finds_nothing_that_the_document_does_not_say"
)


def api_fuzzer() -> dict[str, Any]:
    """schemathesis over /openapi.json with every check, as ``make test`` runs it."""
    t0 = time.monotonic()
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", API_FUZZER_TEST]
    done = subprocess.run(command, capture_output=True, text=True, timeout=900)
    tail = done.stdout.strip().splitlines()[-1:] or [""]
    row = {
        "round": 0,
        "scenario": "API fuzzer (schemathesis, every check)",
        "ok": done.returncode == 0,
        "error": "" if done.returncode == 0 else done.stdout[-500:],
        "seconds": round(time.monotonic() - t0, 1),
        "pytest": tail[0],
    }
    print(json.dumps(row), flush=True)
    return row


def report(
    results: list[dict[str, Any]],
    restarts: dict[str, int],
    args: argparse.Namespace,
    seconds: float,
) -> str:
    ok = [r for r in results if r["ok"]]
    by = lambda name: [r for r in ok if r["scenario"] == name]  # noqa: E731
    fuzz = by("bus fuzz")
    stops = by("stop a frozen learner's job")
    evaluator = by("SIGKILL evaluator")
    failed = [r for r in results if not r["ok"]]
    lines = [
        "# Reliability: the chaos suite's figures",
        "",
        f"Made by `{COMMAND}` (`python -m tests.chaos.run --rounds {args.rounds} --per-key "
        f"{args.per_key}`), on {platform.node() or 'this machine'}, in {seconds / 60:.1f} min: "
        "one embedded stack (router, API, learner, evaluator, 2 actors as processes over zenoh "
        "on loopback, as `zenrl up` starts them), CartPole PPO jobs of 6,000 to 400,000 env "
        "steps (the stop scenario's job, of 5 million, is stopped long before). "
        "`make test` runs each scenario once (`tests/chaos/test_chaos.py`); "
        "`tests/chaos/scenarios.py` says what each asserts.",
        "",
        "## Summary",
        "",
        "| figure | value |",
        "|---|---|",
        f"| scenario runs | {len(results)} ({len(failed)} failed) |",
        f"| stalled jobs (a job not finished within its bound) | "
        f"{sum('not finished' in r['error'] or 'within' in r['error'] for r in failed)} |",
        f"| fuzz: malformed messages sent / counted in the jobs' drop counters | "
        f"{sum(r['sent'] for r in fuzz)} / {sum(r['counted'] for r in fuzz)} |",
        f"| episodes missing from the curve, over every scenario with a curve check | "
        f"{sum(r.get('curve_missing', 0) for r in ok)} |",
        f"| ... of which after an API restart | "
        f"{sum(r.get('curve_missing', 0) for r in by('SIGKILL api'))} "
        f"({len(by('SIGKILL api'))} runs) |",
        f"| `POST /stop` honoured (learner frozen by SIGSTOP), worst | "
        f"{max((r['honoured_s'] for r in stops), default=float('nan')):.1f} s |",
        f"| killed evaluator's job taken over, worst | "
        f"{max((r['taken_over_s'] for r in evaluator), default=float('nan')):.1f} s |",
        f"| child restarts by the supervisor | {json.dumps(restarts, sort_keys=True)} |",
        f"| API fuzzer (schemathesis over /openapi.json, every check) failures | "
        f"{sum(not r['ok'] for r in results if r['scenario'].startswith('API fuzzer'))} |",
        "",
        "## Every run",
        "",
        "| round | scenario | ok | seconds | figures |",
        "|---|---|---|---|---|",
    ]
    for r in results:
        figures = {
            k: v for k, v in r.items() if k not in ("round", "scenario", "ok", "seconds", "error")
        }
        detail = r["error"] or json.dumps(figures, sort_keys=True)
        lines.append(
            f"| {r['round']} | {r['scenario']} | {'yes' if r['ok'] else 'NO'} | "
            f"{r['seconds']} | {detail.replace('|', '/')} |"
        )
    lines += [
        "",
        f"The API fuzzer is `{API_FUZZER_TEST}` (also in `make test`): schemathesis against the "
        "app in process, with its bus bridge on an in-memory bus.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
