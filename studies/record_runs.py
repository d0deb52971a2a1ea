"""``make record-runs``: train the report's recorded runs that are missing (``runs`` in
``docs/results/report.toml``), each with ``zenrl train EXPERIMENT --seed SEED`` on a fresh
embedded stack, and keep the job's final policy file where the report reads it. A run that
exists is kept: rerunning it would not give the same file (the actors are asynchronous), so
``--force`` says so out loud."""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Sequence
from pathlib import Path

from studies.report import ReportSpec

TRAIN_TIMEOUT_S = 3 * 3600  # the longest recorded run (the emitter's 400k steps) takes minutes


def record(file: Path, experiment: str, seed: int) -> float:
    """Train one run into ``file``; its wall time in seconds."""
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="zenrl-run-") as var:
        done = subprocess.run(
            [sys.executable, "-m", "services.cli", "train", experiment, "--seed", str(seed),
             "--json"],
            env={**_environment(), "ZENRL_VAR_DIR": var},
            capture_output=True, text=True, timeout=TRAIN_TIMEOUT_S, check=False,
        )  # fmt: skip
        if done.returncode != 0:
            raise SystemExit(f"record-runs: {experiment} --seed {seed}: {done.stderr[-2000:]}")
        job = json.loads(done.stdout.strip().splitlines()[-1])
        if job["state"] != "done":
            raise SystemExit(f"record-runs: {experiment} --seed {seed} ended {job['state']}")
        final = Path(var) / "checkpoints" / job["id"] / "policy-final.msgpack"
        file.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(final, file)
    return time.monotonic() - started


def _environment() -> dict[str, str]:
    import os

    # No API of another stack: each run starts its own embedded one.
    return {k: v for k, v in os.environ.items() if k not in ("ZENRL_API_URL", "ZENRL_API_TOKEN")}


def main(argv: Sequence[str]) -> int:
    parser = argparse.ArgumentParser(prog="python -m studies.record_runs")
    parser.add_argument("--spec", default="docs/results/report.toml")
    parser.add_argument("--force", action="store_true", help="train existing runs again")
    args = parser.parse_args(argv)
    spec = ReportSpec.model_validate(tomllib.loads(Path(args.spec).read_text()))
    for run in spec.runs:
        file = Path(run.file)
        if file.exists() and not args.force:
            print(f"kept {file}")
            continue
        seconds = record(file, run.experiment, run.seed)
        print(f"recorded {file}: zenrl train {run.experiment} --seed {run.seed} ({seconds:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
