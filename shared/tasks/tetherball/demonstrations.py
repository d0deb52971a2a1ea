"""Demonstrations for the learned player: the analytical player's strokes, imitated by DMPs.

The paper initialises pi(theta | s) from M trajectory-context pairs by eqs. 8-9, recorded in
varied contexts and "allowing low quality demonstrations in which the robot misses the ball".
Here each demonstration is one referee throw played by the analytical player: its desired
trajectory over the DMP's stroke (including every replan, and the return to rest) is imitated
by eq. 8, and paired with the turn's context. Eq. 9 itself is the REPS learner's
(:func:`services.learner.algorithms.reps.from_demonstrations`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from shared.tasks.tetherball.dmp import imitate, stroke_steps
from shared.tasks.tetherball.players import AnalyticalPlayer, BallEstimate, TurnPlayer

DEMONSTRATION_SEEDS = 1_000_000  # demonstrations' throws are seeded apart from learning's


class RecordingPlayer:
    """Passes a player's strokes through and keeps what it asked for at each step."""

    def __init__(self, inner: TurnPlayer, dt: float) -> None:
        self.inner, self.dt = inner, dt
        self.asked: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def desired(self, t: float, estimate: BallEstimate | None) -> tuple[np.ndarray, np.ndarray]:
        q, qd = self.inner.desired(t, estimate)
        self.asked[int(round(t / self.dt))] = (np.array(q), np.array(qd))
        return q, qd

    def trajectory(self, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
        """(q, qd) [n_steps, n_joints]: as played during the turn, then the stroke's remainder."""
        rows = [self.asked.get(k) or self.inner.desired(k * self.dt, None) for k in range(n_steps)]
        return np.array([r[0] for r in rows]), np.array([r[1] for r in rows])


@dataclasses.dataclass(frozen=True)
class Demonstration:
    context: np.ndarray  # [8]
    theta: np.ndarray  # [n_joints * n_basis]
    outcome: str


def demonstrate(env: Any, seed: int) -> Demonstration:
    """One throw of ``env`` (a :class:`~.env.TetherballEnv`, unwrapped) played by the
    analytical player, its stroke imitated by the env's DMP."""
    context, _ = env.reset(seed=seed)
    return demonstrate_turn(env, context)


def demonstrate_turn(env: Any, context: np.ndarray) -> Demonstration:
    """:func:`demonstrate` on a turn ``env`` was just reset to, whose context is ``context``."""
    world, analytical = env.world, AnalyticalPlayer(env.world, 0)
    recorder = RecordingPlayer(analytical, world.time_step)
    result = env.play_turn(recorder)
    # With a learned tempo the stroke is imitated time-scaled, its last planned hit put at the
    # canonical reference time; the scale becomes theta's last entry.
    params = env.stroke.demonstrated_params(analytical.hit_time)
    q, qd = recorder.trajectory(stroke_steps(params, world.time_step))
    qdd = np.gradient(qd, world.time_step, axis=0)
    weights = imitate(params, q, qd, qdd, world.time_step, np.asarray(world.rest_posture))
    theta = env.stroke.action(weights, params)
    return Demonstration(np.asarray(context, np.float64), theta, result.outcome)


def record_demonstrations(
    count: int, seed: int, task_args: Mapping[str, Any]
) -> tuple[np.ndarray, np.ndarray]:
    """The task's ``demonstrations`` hook: ``count`` (context, theta) pairs, [M, 8] and
    [M, dtheta], from throws seeded by ``seed``."""
    from shared.tasks.tetherball.env import TetherballEnv

    env = TetherballEnv(**dict(task_args))
    try:
        shown = [demonstrate(env, DEMONSTRATION_SEEDS + 1000 * seed + i) for i in range(count)]
    finally:
        env.close()
    return np.stack([d.context for d in shown]), np.stack([d.theta for d in shown])
