"""Model-based baselines for ``zenrl/Emitter-v0``: a myopic planner (eq. 20) and a rollout planner.

Both plan on the estimator's state only (:meth:`EmitterEnv.planner_view`): the information they
expect from a future bearing is eq. 10 evaluated at the *current estimate*, never at the true
emitter. The planning maths are pure functions over (pose, information, estimate, model);
the controllers are thin shells that read the view and call them.

- ``myopic``: the action maximising det(P_k^-1 + I_{k+1}) (eq. 20). With a believed steering
  limit U (Fig. 10) the planner scores the controls linspace(-U, U, N^a) while the platform
  executes the chosen *index* with its true controls (+-20 deg): the planner's model of what an
  action does is wrong, as in the paper's study of false maneuverability assumptions.
- ``rollout``: a non-myopic planner after the paper's reference [8]: every sequence of the first
  ``branch_depth`` actions is followed by the base policy (myopic by default) up to ``horizon``
  steps, with the Fisher information accumulated at the current estimate; the first action of the
  sequence that reaches the threshold soonest (ties: lowest final RMSE) is taken.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from shared.tasks.emitter.env import EmitterEnv, PlannerView, Pose, heading_changes
from shared.tasks.emitter.localizer import FloatArray, LocalizerState

IntArray = np.ndarray


@dataclass(frozen=True, eq=False)
class PlannerModel:
    """The planner's model of platform and sensor; its controls may differ from the platform's."""

    heading_changes: FloatArray
    """The believed control a_i of each action index, radians."""
    step_length: float
    """dt * s^p, metres."""
    bearing_std: float
    """sigma, radians."""
    min_range_sq: float = 1.0
    """Floor on the squared range in eq. 10, m^2."""

    @classmethod
    def from_view(cls, view: PlannerView, steering_limit_deg: float | None = None) -> PlannerModel:
        """The env's own model; with ``steering_limit_deg`` U the controls span -U..U instead."""
        controls = view.heading_changes
        if steering_limit_deg is not None:
            controls = heading_changes(-steering_limit_deg, steering_limit_deg, controls.shape[0])
        return cls(controls, view.step_length, view.bearing_std, view.min_range_sq)


@dataclass(frozen=True, eq=False)
class BeliefBatch:
    """M predicted futures: platform poses and the information P^-1 accumulated on each."""

    x: FloatArray
    y: FloatArray
    heading: FloatArray
    info_xx: FloatArray
    info_xy: FloatArray
    info_yy: FloatArray

    def rmse(self) -> FloatArray:
        det = self.info_xx * self.info_yy - self.info_xy * self.info_xy
        return np.asarray(np.sqrt((self.info_xx + self.info_yy) / det))


def _one(pose: Pose, state: LocalizerState) -> BeliefBatch:
    return BeliefBatch(
        np.array([pose[0]]),
        np.array([pose[1]]),
        np.array([pose[2]]),
        np.array([state.info_xx]),
        np.array([state.info_xy]),
        np.array([state.info_yy]),
    )


Candidates = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]
"""Per future and action: next x, y, heading and the next bearing's I_xx, I_xy, I_yy."""


def candidate_information(
    batch: BeliefBatch, estimate: tuple[float, float], model: PlannerModel
) -> Candidates:
    """For every future and every action: next pose and the next bearing's I_{k+1} (eq. 10).

    Returns ``(x, y, heading, i_xx, i_xy, i_yy)``, each of shape (M, N^a), at ``estimate``.
    """
    heading = batch.heading[:, None] + model.heading_changes[None, :]
    x = batch.x[:, None] + model.step_length * np.cos(heading)
    y = batch.y[:, None] + model.step_length * np.sin(heading)
    dx = estimate[0] - x
    dy = estimate[1] - y
    r2 = np.maximum(dx * dx + dy * dy, model.min_range_sq)
    scale = 1.0 / (model.bearing_std * model.bearing_std * r2 * r2)
    return x, y, heading, scale * dy * dy, -scale * dx * dy, scale * dx * dx


def myopic_scores(batch: BeliefBatch, cand: Candidates) -> FloatArray:
    """det(P_k^-1 + I_{k+1}(a)) for every future and action (eq. 20), shape (M, N^a)."""
    jxx = batch.info_xx[:, None] + cand[3]
    jxy = batch.info_xy[:, None] + cand[4]
    jyy = batch.info_yy[:, None] + cand[5]
    return np.asarray(jxx * jyy - jxy * jxy)


def myopic_action(pose: Pose, state: LocalizerState, model: PlannerModel) -> int:
    """Eq. 20: argmax_a det(P_k^-1 + I_{k+1}(a)) at the current estimate."""
    batch = _one(pose, state)
    scores = myopic_scores(batch, candidate_information(batch, (state.x, state.y), model))
    return int(np.argmax(scores[0]))


BasePolicy = Callable[[BeliefBatch, Candidates, tuple[float, float], PlannerModel], IntArray]
"""A rollout's base policy: one action index per future, given every action's candidate."""


def myopic_base(
    batch: BeliefBatch, cand: Candidates, estimate: tuple[float, float], model: PlannerModel
) -> IntArray:
    return np.argmax(myopic_scores(batch, cand), axis=1)


def pursuit_base(
    batch: BeliefBatch, cand: Candidates, estimate: tuple[float, float], model: PlannerModel
) -> IntArray:
    """Turn as far as allowed toward the estimate (the obvious hand rule, for comparison)."""
    to_estimate = np.arctan2(estimate[1] - batch.y, estimate[0] - batch.x)
    error = (to_estimate - batch.heading + math.pi) % (2.0 * math.pi) - math.pi
    return np.argmin(np.abs(error[:, None] - model.heading_changes[None, :]), axis=1)


BASE_POLICIES: dict[str, BasePolicy] = {"myopic": myopic_base, "pursuit": pursuit_base}


def _advance(batch: BeliefBatch, cand: Candidates, actions: IntArray) -> BeliefBatch:
    rows = np.arange(actions.shape[0])
    return BeliefBatch(
        cand[0][rows, actions],
        cand[1][rows, actions],
        cand[2][rows, actions],
        batch.info_xx + cand[3][rows, actions],
        batch.info_xy + cand[4][rows, actions],
        batch.info_yy + cand[5][rows, actions],
    )


def rollout_values(
    pose: Pose,
    state: LocalizerState,
    model: PlannerModel,
    threshold: float,
    horizon: int,
    branch_depth: int = 1,
    base: BasePolicy = myopic_base,
) -> tuple[FloatArray, FloatArray]:
    """Predicted (steps to localization, RMSE then) of every first-``branch_depth`` sequence.

    Sequences are numbered in base N^a, first action most significant. Steps are ``inf`` where
    the threshold is not reached within ``horizon``; the RMSE is the one at min(reach, horizon).
    """
    if not 1 <= branch_depth <= horizon:
        raise ValueError("need 1 <= branch_depth <= horizon")
    n = model.heading_changes.shape[0]
    estimate = (state.x, state.y)
    batch = _one(pose, state)
    steps = np.full(n**branch_depth, np.inf)
    final_rmse = np.full(n**branch_depth, np.inf)
    for t in range(1, horizon + 1):
        cand = candidate_information(batch, estimate, model)
        if t <= branch_depth:
            # Every future branches into every action: (M, N) -> M * N futures, row-major.
            batch = BeliefBatch(
                cand[0].ravel(),
                cand[1].ravel(),
                cand[2].ravel(),
                np.repeat(batch.info_xx, n) + cand[3].ravel(),
                np.repeat(batch.info_xy, n) + cand[4].ravel(),
                np.repeat(batch.info_yy, n) + cand[5].ravel(),
            )
        else:
            batch = _advance(batch, cand, base(batch, cand, estimate, model))
        rmse = batch.rmse()
        if t < branch_depth:
            rmse = np.repeat(rmse, n ** (branch_depth - t))
        fresh = np.isinf(steps) & (rmse < threshold)
        steps[fresh] = t
        open_ = np.isinf(steps)
        final_rmse = np.where(open_ | fresh, rmse, final_rmse)
        if not open_.any():
            break
    return steps, final_rmse


def rollout_action(
    pose: Pose,
    state: LocalizerState,
    model: PlannerModel,
    threshold: float,
    horizon: int,
    branch_depth: int = 1,
    base: BasePolicy = myopic_base,
) -> int:
    """The first action of the sequence that reaches the threshold soonest, then lowest RMSE."""
    steps, final_rmse = rollout_values(pose, state, model, threshold, horizon, branch_depth, base)
    best = int(np.lexsort((final_rmse, steps))[0])
    return best // model.heading_changes.shape[0] ** (branch_depth - 1)


# -- controllers ----------------------------------------------------------------------------------
def emitter_env(env: gym.Env) -> EmitterEnv:
    base = env.unwrapped
    if not isinstance(base, EmitterEnv):
        raise TypeError(f"emitter planners need zenrl/Emitter-v0, not {type(base).__name__}")
    return base


class MyopicController:
    """Eq. 20 on the estimator's state; ``steering_limit_deg`` is the planner's belief U (Fig. 10).

    The paper reports 60.845 +- 0.655 steps to localization over 1000 runs with the right model;
    ``zenrl eval --task emitter --policy myopic --episodes 1000 --seed 0`` gives 59.65 +- 0.50.
    """

    def __init__(self, env: gym.Env, steering_limit_deg: float | None = None) -> None:
        self._env = emitter_env(env)
        self._limit = steering_limit_deg
        self._model: PlannerModel | None = None

    def reset(self) -> None:
        pass

    def act(self, obs: Any, rng: np.random.Generator) -> int:
        view = self._env.planner_view()
        if self._model is None:
            self._model = PlannerModel.from_view(view, self._limit)
        return myopic_action(view.platform, view.localizer, self._model)


class RolloutController:
    """Rollout: try every ``branch_depth`` actions, then ``base`` up to ``horizon`` steps.

    With the defaults (one enumerated step, myopic base, 30 steps) it localizes in 43.4 +- 0.4
    steps over the 1000 episodes where the myopic planner takes 59.6, at about 1 ms a decision;
    a longer horizon or a second enumerated step buys nothing measurable.
    """

    def __init__(
        self,
        env: gym.Env,
        horizon: int = 30,
        branch_depth: int = 1,
        base: str = "myopic",
        steering_limit_deg: float | None = None,
    ) -> None:
        self._env = emitter_env(env)
        self.horizon, self.branch_depth = horizon, branch_depth
        self._base = BASE_POLICIES[base]
        self._limit = steering_limit_deg
        self._model: PlannerModel | None = None

    def reset(self) -> None:
        pass

    def act(self, obs: Any, rng: np.random.Generator) -> int:
        view = self._env.planner_view()
        if self._model is None:
            self._model = PlannerModel.from_view(view, self._limit)
        return rollout_action(
            view.platform,
            view.localizer,
            self._model,
            view.threshold,
            self.horizon,
            self.branch_depth,
            self._base,
        )
