"""Tetherball's real-time factor: simulated seconds per wall second on one core.

Three figures (``python -m bench.run --only tetherball_sim``):

- ``physics``: the pybullet court alone (ball, wound rope, both arms holding rest);
- ``court``: the same with the 30 Hz camera and its pivot UKF, as every turn runs;
- ``analytical_turns``: referee throws played by the analytical player, which integrates its
  mechanical model to replan several times a turn; with the turns' outcomes.

The issue's target is >= 20x, so that 2,500 learning episodes take minutes.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from shared.tasks.tetherball.court import Court
from shared.tasks.tetherball.params import TetherballParams
from shared.tasks.tetherball.players import AnalyticalPlayer


def _free_running(court: Court, seconds: float, camera: bool) -> float:
    """Simulated seconds per wall second over about ``seconds`` of wall time."""
    rng = np.random.default_rng(0)
    simulated, started = 0.0, time.perf_counter()
    while time.perf_counter() - started < seconds:
        court.throw(rng, toward=0, settle_s=0.0)
        for _ in range(int(1.0 / court.world.time_step)):
            if camera:
                court.step()
            else:
                court.sim.step([None, None])
        simulated += 1.0
    return simulated / (time.perf_counter() - started)


def run(seconds: float = 10.0) -> dict[str, Any]:
    world = TetherballParams()
    court = Court(world)
    try:
        physics = _free_running(court, seconds / 3, camera=False)
        with_camera = _free_running(court, seconds / 3, camera=True)
        rng = np.random.default_rng(1)
        outcomes: dict[str, int] = {}
        simulated, started = 0.0, time.perf_counter()
        while time.perf_counter() - started < seconds / 3 or not outcomes:
            court.throw(rng, toward=0)
            result = court.play_turn(0, AnalyticalPlayer(world, 0))
            outcomes[result.outcome] = outcomes.get(result.outcome, 0) + 1
            simulated += result.duration_s + 0.2  # the throw's settling counts too
        turns_rtf = simulated / (time.perf_counter() - started)
    finally:
        court.close()
    turns = sum(outcomes.values())
    return {
        "physics_rtf": physics,
        "court_rtf": with_camera,
        "analytical_turns_rtf": turns_rtf,
        "turns": turns,
        "outcomes": dict(sorted(outcomes.items())),
        "analytical_hit_rate": outcomes.get("hit", 0) / turns,
        "target_rtf": 20.0,
    }
