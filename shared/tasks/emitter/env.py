"""``zenrl/Emitter-v0``: steer a bearing-only sensor until the emitter is localized (Section III).

The env is a thin stateful shell around pure parts: the movement model (:func:`move_platform`,
eq. 1-5), the sensor and localizer (:mod:`shared.tasks.emitter.localizer`, eq. 6-11), the input
features (:func:`relative_features`, eq. 13-16, Table II) and the curriculum schedule
(:func:`curriculum_threshold`, Fig. 3).

Hand-crafted planners need the localizer's state, not just the five features. They get it from
:meth:`EmitterEnv.planner_view`, a read-only snapshot of what the sensor system itself knows -
platform pose, estimate, Fisher information, covariance, bearing batch and the sensor and
movement model - and never the true emitter position, which only the env holds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from shared.tasks.emitter.localizer import (
    FloatArray,
    LocalizerParams,
    LocalizerState,
    measure_bearing,
    prior_state,
    update,
    wrap_scalar,
)

ENV_ID = "zenrl/Emitter-v0"
MAX_EPISODE_STEPS = 500  # Section III-D: "no localization after 500 steps"; set by registration

Pose = tuple[float, float, float]
"""Platform state (x^p, y^p, phi^p) of eq. 1: metres, metres, radians counter-clockwise from x."""

RewardKind = Literal["time", "gain"]


def heading_changes(lower_deg: float, upper_deg: float, n_actions: int) -> FloatArray:
    """The discrete controls a_i = L^u + i / (N^a - 1) (U^u - L^u) of eq. 5, in radians."""
    if n_actions < 2:
        raise ValueError("n_actions must be at least 2")
    values = np.radians(np.linspace(lower_deg, upper_deg, n_actions))
    values.setflags(write=False)
    return values


def move_platform(pose: Pose, heading_change: float, step_length: float) -> Pose:
    """Eq. 2-4: turn by ``heading_change``, then move ``step_length`` (= dt * s^p) along it."""
    heading = wrap_scalar(pose[2] + heading_change)
    return (
        pose[0] + step_length * math.cos(heading),
        pose[1] + step_length * math.sin(heading),
        heading,
    )


def relative_features(pose: Pose, state: LocalizerState) -> np.ndarray:
    """Table II: the estimate and its covariance in the platform frame (eq. 13-16), float32.

    ``(x^r, y^r, var(x^r), var(y^r), rho)``: the frame is centred on the platform with its x-axis
    along the heading (R_k rotates by -phi^p).
    """
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = state.x - pose[0], state.y - pose[1]
    pxx, pxy, pyy = state.covariance_entries
    var_x = c * c * pxx + 2.0 * c * s * pxy + s * s * pyy
    var_y = s * s * pxx - 2.0 * c * s * pxy + c * c * pyy
    cov = (c * c - s * s) * pxy + c * s * (pyy - pxx)
    rho = min(1.0, max(-1.0, cov / math.sqrt(var_x * var_y)))
    return np.array([c * dx + s * dy, c * dy - s * dx, var_x, var_y, rho], dtype=np.float32)


def curriculum_threshold(
    progress: float, start: float, end: float, end_fraction: float = 0.5
) -> float:
    """Fig. 3's threshold schedule: mu_T falls from ``start`` to ``end`` by ``end_fraction``.

    ``progress`` is the fraction of the training budget done. The paper shows the curve, not its
    formula; we fall geometrically (linearly in log mu_T), since each halving of the RMSE costs
    the platform a similar stretch of steps, and hold ``end`` from ``end_fraction`` on.
    """
    if end_fraction <= 0.0 or progress >= end_fraction:
        return end
    ratio = max(0.0, progress) / end_fraction
    return float(start * (end / start) ** ratio)


@dataclass(frozen=True)
class PlannerView:
    """What a model-based planner may know: the sensor system's own state, never the target.

    Arrays are read-only views; the view is a snapshot taken after the latest step.
    """

    platform: Pose
    """Platform pose (x^p, y^p, phi^p), metres and radians."""
    localizer: LocalizerState
    """Estimate x_k^e, Fisher information P_k^-1, covariance P_k^e and the bearing batch."""
    heading_changes: FloatArray
    """The platform's controls a_i (eq. 5), radians, indexed by action."""
    step_length: float
    """Distance per step, dt * s^p, metres."""
    bearing_std: float
    """sigma of the bearing sensor, radians."""
    threshold: float
    """The localization threshold mu_T of this episode, metres."""
    min_range_sq: float
    """The localizer's floor on the squared range, m^2."""


class EmitterEnv(gym.Env[np.ndarray, np.int64]):
    """Steer a platform with a bearing-only sensor until a stationary emitter is localized.

    ## Description
    Section III of "Sensor Path Planning Using Reinforcement Learning". A platform flies at a
    constant speed and changes its heading by one of ``n_actions`` discrete amounts per step
    (eq. 1-5). After each move its direction-finding sensor measures the bearing to the emitter
    with Gaussian noise (eq. 6). A batch maximum-likelihood localizer with a Gaussian prior,
    solved by Levenberg-Marquardt, estimates the emitter's position; the covariance is the
    inverse Fisher information at the estimate (eq. 7-10). The emitter is localized when the
    estimated RMSE sqrt(tr P) falls below the threshold mu_T (eq. 11).

    ## Action Space
    ``Discrete(n_actions)``: action i turns the platform by
    ``L^u + i / (N^a - 1) * (U^u - L^u)`` (eq. 5); by default 11 actions from -20 deg to +20 deg
    in 4 deg steps, action 5 flying straight on.

    ## Observation Space
    ``Box(5,)`` float32, the features of Table II in the platform frame (x-axis along the
    heading, eq. 13-16):

    | index | feature | unit |
    |---|---|---|
    | 0 | x^r, estimate ahead of the platform | m |
    | 1 | y^r, estimate to the platform's left | m |
    | 2 | var(x^r), at most P_0^e's largest eigenvalue | m^2 |
    | 3 | var(y^r), likewise | m^2 |
    | 4 | rho, correlation of x^r and y^r | - |

    The features are not scaled; the paper's "scaling" is the learner's running normaliser.

    ## Rewards
    ``reward="time"`` (the paper's, Section III-E): -1 per step, so the return is minus the time
    to localization. ``reward="gain"`` (eq. 19): the localization gain
    sqrt(tr P_k) - sqrt(tr P_{k+1}) of the step.

    ## Starting State
    The platform at ``platform_start`` (origin) heading ``platform_heading_deg`` (0 deg, along
    x). The emitter is drawn from the prior N(x_0^e, P_0^e) each episode with the env's seeded
    generator (or placed by ``reset(options={"target": (x, y)})``); the localizer starts at the
    prior, with no bearing yet.

    ## Episode End
    Terminated when sqrt(tr P_k^e) < mu_T (10 m). Truncated after 500 steps by the registration's
    time limit (``gym.make("zenrl/Emitter-v0")``); a bare ``EmitterEnv`` never truncates.

    ## Arguments
    Every parameter of Table I, with the paper's value as default: ``prior_mean`` (x_0^e, y_0^e)
    = (0, 2000) m, ``prior_covariance`` P_0^e = diag(100^2, 300^2) m^2, ``steering_upper_deg``
    U^u = 20, ``steering_lower_deg`` L^u = -20, ``bearing_std_deg`` sigma = 10, ``threshold``
    mu_T = 10 m, ``speed`` s^p = 50 m per step (with ``time_step`` dt = 1), ``n_actions`` N^a =
    11, ``platform_start`` (x_0^p, y_0^p) = (0, 0) m, ``platform_heading_deg`` phi_0^p = 0.

    ``reward``: ``"time"`` or ``"gain"``. ``curriculum``: when true, mu_T of each new episode
    follows :func:`curriculum_threshold` from ``curriculum_start_threshold`` down to
    ``threshold`` at ``curriculum_end_fraction`` of the training budget; the trainer reports its
    progress through :meth:`set_training_progress` (the sim actor does, with the learner's global
    step count). ``lm_step_tolerance`` (m), ``lm_relative_step_tolerance`` (fraction of the
    RMSE) and ``lm_max_iterations`` tune the localizer's solver (see ``LocalizerParams``).

    ## Version History
    * v0: initial version, Section III and Table I of the paper.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        reward: RewardKind = "time",
        prior_mean: Sequence[float] = (0.0, 2000.0),
        prior_covariance: Sequence[Sequence[float]] = ((100.0**2, 0.0), (0.0, 300.0**2)),
        steering_upper_deg: float = 20.0,
        steering_lower_deg: float = -20.0,
        bearing_std_deg: float = 10.0,
        threshold: float = 10.0,
        speed: float = 50.0,
        time_step: float = 1.0,
        n_actions: int = 11,
        platform_start: Sequence[float] = (0.0, 0.0),
        platform_heading_deg: float = 0.0,
        curriculum: bool = False,
        curriculum_start_threshold: float = 100.0,
        curriculum_end_fraction: float = 0.5,
        lm_step_tolerance: float = 1e-3,
        lm_relative_step_tolerance: float = 1e-3,
        lm_max_iterations: int = 50,
        render_mode: str | None = None,
    ) -> None:
        if reward not in ("time", "gain"):
            raise ValueError(f"reward must be 'time' or 'gain', not {reward!r}")
        if threshold <= 0.0 or speed <= 0.0 or time_step <= 0.0 or bearing_std_deg <= 0.0:
            raise ValueError("threshold, speed, time_step and bearing_std_deg must be positive")
        self.reward_kind: RewardKind = reward
        self.render_mode = render_mode
        self.params = LocalizerParams.from_prior(
            prior_mean,
            prior_covariance,
            math.radians(bearing_std_deg),
            step_tolerance=lm_step_tolerance,
            relative_step_tolerance=lm_relative_step_tolerance,
            max_iterations=lm_max_iterations,
        )
        self._prior_mean = np.array(self.params.prior_mean)
        self._prior_chol = np.linalg.cholesky(np.asarray(prior_covariance, dtype=np.float64))
        self.controls = heading_changes(steering_lower_deg, steering_upper_deg, n_actions)
        self.step_length = float(speed * time_step)
        self.start_pose: Pose = (
            float(platform_start[0]),
            float(platform_start[1]),
            wrap_scalar(math.radians(platform_heading_deg)),
        )
        self.final_threshold = float(threshold)
        self.curriculum = bool(curriculum)
        self.curriculum_start_threshold = float(curriculum_start_threshold)
        self.curriculum_end_fraction = float(curriculum_end_fraction)
        self._progress = 0.0

        self.action_space = spaces.Discrete(n_actions)
        # P_k^-1 = P0^-1 + (PSD terms), so P_k <= P0: no variance exceeds P0's largest eigenvalue.
        max_var = float(np.linalg.eigvalsh(np.asarray(prior_covariance, np.float64))[-1]) * 1.000001
        self.observation_space = spaces.Box(
            low=np.array([-np.inf, -np.inf, 0.0, 0.0, -1.0], dtype=np.float32),
            high=np.array([np.inf, np.inf, max_var, max_var, 1.0], dtype=np.float32),
            dtype=np.float32,
        )
        self._target = (0.0, 0.0)
        self._pose = self.start_pose
        self._state = prior_state(self.params)
        self._threshold = self.final_threshold

    # -- the gymnasium contract ------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        target = (options or {}).get("target")
        if target is None:
            drawn = self._prior_mean + self._prior_chol @ self.np_random.standard_normal(2)
            self._target = (float(drawn[0]), float(drawn[1]))
        else:
            self._target = (float(target[0]), float(target[1]))
        self._pose = self.start_pose
        self._state = prior_state(self.params)
        self._threshold = (
            curriculum_threshold(
                self._progress,
                self.curriculum_start_threshold,
                self.final_threshold,
                self.curriculum_end_fraction,
            )
            if self.curriculum
            else self.final_threshold
        )
        return relative_features(self._pose, self._state), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        index = int(action)
        if not 0 <= index < self.controls.shape[0]:
            raise ValueError(f"action {action!r} outside Discrete({self.controls.shape[0]})")
        rmse_before = self._state.rmse
        self._pose = move_platform(self._pose, float(self.controls[index]), self.step_length)
        x, y, _ = self._pose
        z = measure_bearing(self._target, x, y, self.params.bearing_std, self.np_random)
        self._state = update(self._state, (x, y, z), self.params)
        rmse = self._state.rmse
        reward = -1.0 if self.reward_kind == "time" else rmse_before - rmse  # eq. 19
        terminated = rmse < self._threshold
        return relative_features(self._pose, self._state), reward, terminated, False, self._info()

    def _info(self) -> dict[str, Any]:
        return {"rmse": self._state.rmse, "threshold": self._threshold}

    # -- for planners and trainers ---------------------------------------------------------------
    def planner_view(self) -> PlannerView:
        """The sensor system's own state for model-based planners (no true emitter position)."""
        return PlannerView(
            platform=self._pose,
            localizer=self._state,
            heading_changes=self.controls,
            step_length=self.step_length,
            bearing_std=self.params.bearing_std,
            threshold=self._threshold,
            min_range_sq=self.params.min_range_sq,
        )

    def set_training_progress(self, env_steps: int, budget_steps: int) -> None:
        """The trainer's progress, for the curriculum; takes effect at the next reset."""
        self._progress = env_steps / budget_steps if budget_steps > 0 else 0.0
