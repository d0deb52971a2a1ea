"""Measures of one running job shared by the Ray benchmarks (:mod:`bench.ray_stack`,
:mod:`bench.ray_netns`): start-up to its first env steps, then its env steps per second."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

ACTORS = 2  # the benchmarks' jobs: one actor per node on two nodes, or both on one


def measure_job(
    steps: Callable[[], int],
    stop: Callable[[], None],
    started: float,
    warm_s: float,
    window_s: float,
    poll_s: float = 0.1,
) -> dict[str, Any]:
    """Start-up (from ``started`` to the job's first env steps) and env steps/s over
    ``window_s`` after ``warm_s``; then ``stop()`` the job. ``steps()``: its env steps so far."""
    while steps() == 0:
        if time.monotonic() - started > 300:
            raise RuntimeError("the job took no env step in 300 s")
        time.sleep(poll_s)
    startup_s = time.monotonic() - started
    time.sleep(warm_s)
    t0, s0 = time.monotonic(), steps()
    time.sleep(window_s)
    t1, s1 = time.monotonic(), steps()
    stop()
    return {"startup_s": startup_s, "env_steps_per_s": (s1 - s0) / (t1 - t0)}


def compared(results: dict[str, Any], warm_s: float, window_s: float) -> dict[str, Any]:
    """The ``plain`` and ``ray`` measures side by side, with Ray's ratios to plain."""
    return {
        "actors": ACTORS,
        "warm_s": warm_s,
        "window_s": window_s,
        **results,
        "startup_ratio": results["ray"]["startup_s"] / results["plain"]["startup_s"],
        "steps_ratio": results["ray"]["env_steps_per_s"] / results["plain"]["env_steps_per_s"],
    }
