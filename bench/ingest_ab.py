"""``python -m bench.ingest_ab REF [--rounds N]``: ``JobLearner.ingest``'s cost per 1,000-row
batch at git revision ``REF`` against this checkout, in the same run.

Each round runs :func:`bench.ingest_job.ingest_cpu_cost` once in each tree, each in a fresh
process, alternating, so that the machine's drift reaches both alike; prints the medians and
their ratio (this checkout over ``REF``). ``REF``'s tree is a temporary git worktree, removed
afterwards.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROBE = (
    "import json, sys; sys.path.insert(0, '.'); "
    "from bench.ingest_job import ingest_cpu_cost; "
    "print(json.dumps(ingest_cpu_cost(1000, 3000)))"
)


def cost_in(tree: Path) -> float:
    """Microseconds per batch, measured in a fresh process in ``tree``."""
    done = subprocess.run(
        [sys.executable, "-c", PROBE], cwd=tree, capture_output=True, text=True, timeout=300
    )
    if done.returncode != 0:
        raise RuntimeError(f"the probe failed in {tree}: {done.stderr[-2000:]}")
    line = [text for text in done.stdout.splitlines() if text.startswith("{")][-1]
    return float(json.loads(line)["ingest_us_per_batch"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.ingest_ab", description=__doc__)
    parser.add_argument("ref", help="the git revision to compare against")
    parser.add_argument("--rounds", type=int, default=6)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="zenrl-ingest-ab-") as scratch:
        other = Path(scratch) / "tree"
        subprocess.run(
            ["git", "worktree", "add", "--detach", "-q", str(other), args.ref],
            cwd=ROOT,
            check=True,
        )
        try:
            costs: dict[str, list[float]] = {args.ref: [], "this checkout": []}
            for _ in range(args.rounds):
                costs[args.ref].append(cost_in(other))
                costs["this checkout"].append(cost_in(ROOT))
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(other)], cwd=ROOT)
    medians = {name: statistics.median(values) for name, values in costs.items()}
    for name, values in costs.items():
        shown = ", ".join(f"{v:.1f}" for v in values)
        print(f"{name}: median {medians[name]:.1f} us per batch ({shown})")
    print(f"ratio this checkout / {args.ref}: {medians['this checkout'] / medians[args.ref]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
