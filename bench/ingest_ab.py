"""``python -m bench.ingest_ab REF [--rounds N] [--bus]``: ``JobLearner.ingest``'s cost per
1,000-row batch at git revision ``REF`` against this checkout, in the same run.

Each round runs :func:`bench.ingest_job.ingest_cpu_cost` once in each tree, each in a fresh
process, alternating, so that the machine's drift reaches both alike; prints the medians and
the minimums, and their ratios (this checkout over ``REF``). With ``--bus``, each round instead
runs :func:`bench.ingest.run_once` over the bus (the receiver on its own core, shared memory): raw
zenoh, then the learner's path in ``REF``'s tree, then in this one; prints each median and its
ratio over raw's. ``REF``'s tree is a temporary git worktree, removed afterwards.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PROBE = (
    "import json, sys; sys.path.insert(0, '.'); "
    "from bench.ingest_job import ingest_cpu_cost; "
    "print(json.dumps(ingest_cpu_cost(1000, 3000)))"
)


@contextlib.contextmanager
def _worktree(ref: str) -> Iterator[Path]:
    """``ref``'s tree as a temporary git worktree."""
    with tempfile.TemporaryDirectory(prefix="zenrl-ingest-ab-") as scratch:
        other = Path(scratch) / "tree"
        subprocess.run(
            ["git", "worktree", "add", "--detach", "-q", str(other), ref], cwd=ROOT, check=True
        )
        try:
            yield other
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(other)], cwd=ROOT)


BUS_PROBE = (
    "import json, sys; sys.path.insert(0, '.'); "
    "from bench.ingest import run_once; "
    "print(json.dumps(run_once(sys.argv[1], own_core=True, shm=True)))"
)


def _probe(tree: Path, code: str, *args: str) -> dict[str, Any]:
    """The JSON line ``code`` prints, run in a fresh process in ``tree``."""
    done = subprocess.run(
        [sys.executable, "-c", code, *args], cwd=tree, capture_output=True, text=True, timeout=300
    )
    if done.returncode != 0:
        raise RuntimeError(f"the probe failed in {tree}: {done.stderr[-2000:]}")
    line = [text for text in done.stdout.splitlines() if text.startswith("{")][-1]
    return dict(json.loads(line))


def cost_in(tree: Path) -> float:
    """Microseconds per batch, measured in a fresh process in ``tree``."""
    return float(_probe(tree, PROBE)["ingest_us_per_batch"])


def bus_rate_in(tree: Path, mode: str) -> float:
    """Rows per second over the bus (``mode`` ``learner`` or ``raw``), measured in ``tree``."""
    return float(_probe(tree, BUS_PROBE, mode)["rows_per_s"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.ingest_ab", description=__doc__)
    parser.add_argument("ref", help="the git revision to compare against")
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--bus", action="store_true", help="over the bus, against raw zenoh")
    args = parser.parse_args(argv)
    if args.bus:
        return _bus_main(args.ref, args.rounds)
    with _worktree(args.ref) as other:
        costs: dict[str, list[float]] = {args.ref: [], "this checkout": []}
        for _ in range(args.rounds):
            costs[args.ref].append(cost_in(other))
            costs["this checkout"].append(cost_in(ROOT))
    medians = {name: statistics.median(values) for name, values in costs.items()}
    for name, values in costs.items():
        shown = ", ".join(f"{v:.1f}" for v in values)
        print(f"{name}: median {medians[name]:.1f}, min {min(values):.1f} us per batch ({shown})")
    # The min as well: on a machine whose neighbours take its cores by turns, the fastest
    # round is the one least disturbed.
    mine, theirs = costs["this checkout"], costs[args.ref]
    print(
        f"ratio this checkout / {args.ref}: {medians['this checkout'] / medians[args.ref]:.3f} "
        f"(medians), {min(mine) / min(theirs):.3f} (mins)"
    )
    return 0


def _bus_main(ref: str, rounds: int) -> int:
    with _worktree(ref) as other:
        rates: dict[str, list[float]] = {"raw": [], ref: [], "this checkout": []}
        for _ in range(rounds):
            rates["raw"].append(bus_rate_in(ROOT, "raw"))
            rates[ref].append(bus_rate_in(other, "learner"))
            rates["this checkout"].append(bus_rate_in(ROOT, "learner"))
    raw = statistics.median(rates["raw"])
    print("receiver on its own core, shared memory, 2 publishers, 1000-row batches")
    for name, values in rates.items():
        shown = ", ".join(f"{v / 1e6:.1f}" for v in values)
        median = statistics.median(values)
        print(f"{name}: median {median / 1e6:.2f}M rows/s ({shown}), {median / raw:.2f} of raw")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
