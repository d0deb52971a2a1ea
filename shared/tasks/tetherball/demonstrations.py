"""Demonstrations for the learned player: the analytical player's strokes, imitated by DMPs.

The paper initialises pi(theta | s) from M trajectory-context pairs by eqs. 8-9, recorded in
varied contexts and "allowing low quality demonstrations in which the robot misses the ball".
Here each demonstration is one referee throw played by the analytical player: its desired
trajectory over the DMP's stroke (including every replan, and the return to rest) is imitated
by eq. 8, and paired with the turn's context. Eq. 9 itself is the REPS learner's
(:func:`shared.algorithms.reps.from_demonstrations`).

Ours, beyond the paper: further rounds of demonstrations in the turns of the learned player's
own matches (DAgger, Ross, Gordon and Bagnell 2011). A policy imitated from the first
demonstrations meets, in a match, balls that the analytical player returned from the imitated
strokes, not from its own; each round records what the analytical player would have done in
exactly those turns.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from shared.tasks.tetherball.dmp import imitate, stroke_steps
from shared.tasks.tetherball.players import AnalyticalPlayer, BallEstimate, TurnPlayer

DEMONSTRATION_SEEDS = 1_000_000  # demonstrations' throws are seeded apart from learning's
# The later rounds' matches start from these seeds (apart from the first round's). The figures'
# learning runs reset from the same base (LEARN_SEEDS), so a run's first match may open with
# the same throw as round 0's; the turns after it differ with the strokes.
ROUND_SEEDS = 2_000_000

# (contexts [M, d_s], thetas [M, d_theta]) -> the stroke a policy fitted to them plays in a context
Imitation = Callable[[np.ndarray, np.ndarray], Callable[[np.ndarray], np.ndarray]]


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
    context: np.ndarray  # the env's observation of the turn: [8], or [27] by kind of turn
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
    count: int,
    seed: int,
    task_args: Mapping[str, Any],
    rounds: int = 0,
    imitate_policy: Imitation | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The task's ``demonstrations`` hook: ``count`` (context, theta) pairs, [M, d_s] and
    [M, dtheta], from throws seeded by ``seed``; then ``rounds`` more rounds of ``count``
    each (:func:`own_match_round`), each with the policy ``imitate_policy`` fits to all the
    pairs so far."""
    from shared.tasks.tetherball.env import TetherballEnv

    if rounds and imitate_policy is None:
        raise ValueError("demonstration rounds need a policy to imitate the demonstrations with")
    env = TetherballEnv(**dict(task_args))
    try:
        shown = [demonstrate(env, DEMONSTRATION_SEEDS + 1000 * seed + i) for i in range(count)]
    finally:
        env.close()
    if rounds:
        assert imitate_policy is not None
        rally = TetherballEnv(**{**dict(task_args), "opening": "rally"})
        try:
            for number in range(rounds):
                stroke = imitate_policy(
                    np.stack([d.context for d in shown]), np.stack([d.theta for d in shown])
                )
                shown += own_match_round(rally, stroke, count, ROUND_SEEDS + 1000 * seed + number)
        finally:
            rally.close()
    return np.stack([d.context for d in shown]), np.stack([d.theta for d in shown])


def own_match_round(
    rally: Any, stroke: Callable[[np.ndarray], np.ndarray], turns: int, seed: int
) -> list[Demonstration]:
    """``turns`` turns of the matches that ``stroke`` (context -> theta) plays against the
    analytical player on ``rally`` (an env with ``opening="rally"``, whose matches start from
    ``seed``): in each, the analytical player's stroke is recorded, the court rewound, and
    ``stroke``'s theta played, so the next turn is the one the imitating policy's own match
    gives."""
    context, _ = rally.reset(seed=seed)
    shown = []
    for _ in range(turns):
        with rally.rewinding():
            shown.append(demonstrate_turn(rally, context))
        rally.step(stroke(np.asarray(context, np.float64)))  # step clips it to the action box
        context, _ = rally.reset()
    return shown
