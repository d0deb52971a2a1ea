"""Contextual relative entropy policy search (Kupcsik, Deisenroth, Peters et al.), as the
tetherball paper uses it (Section IV-C, eqs. 9-13), over a linear-Gaussian upper-level policy.

Read top to bottom: the config; the maths - value features of the contexts
(:func:`value_features`, :func:`kernel_basis`), the dual (:func:`reps_dual`) and its
minimisation (:func:`solve_dual`), the sample weights (:func:`reps_weights`), the weighted
maximum-likelihood policy (:func:`weighted_ml`), the start from demonstrations
(:func:`from_demonstrations`, eq. 9) and :func:`reps_update`, which strings them together; then
:class:`REPSLearner`, the learner-facing shell, and :func:`build_reps`, its factory.

An episode is one draw: observe the context s ~ mu(s), draw theta ~ pi(theta | s) =
N(a + A s, Sigma), play it, get the return R. Each update finds the sample distribution p(s,
theta) that maximises the mean return with KL(p || q) <= epsilon to the distribution q the
samples came from, while keeping the context features' mean phi_hat (eq. 11). Its solution
(eq. 12) weighs sample i by

    p_i  propto  exp((R_i - V(s_i)) / eta),      V(s) = gamma^T phi(s),

where (eta > 0, gamma) minimise the dual, over the N samples,

    g(eta, gamma) = eta epsilon + gamma^T phi_hat + eta log( 1/N sum_i exp((R_i - V(s_i)) / eta) ).

The new policy is the weighted maximum-likelihood fit of those samples (eq. 13): [a, A] by
weighted least squares of theta on [1, s], Sigma the weighted covariance of the residuals.

Choices the paper leaves open (documented on the functions):

- the samples of the last ``reuse_iterations`` policies are reused (the paper's 20), all as if
  drawn from q; the contexts are standardised by the sample set's mean and sd before features;
- the returns are standardised before the dual (REPS is invariant to that: eta and gamma scale
  with the returns) so the optimiser sees the same problem whatever the reward's units; eta and
  the dual are reported back in return units;
- kernel features: Gaussian RBFs on k-means centres (k-means++ seeding from an rng seeded by
  (seed, update), then Lloyd steps) with the median pairwise distance as bandwidth, plus a
  constant; every feature set has the constant, which V needs for the baseline;
- Sigma carries the unbiased weighted-covariance correction 1 / (1 - sum p_i^2) and a floor
  ``min_variance`` I, so it stays positive definite when the weights concentrate;
- an optional ridge on the slopes, toward zero or toward the current policy's
  (``ridge_toward``); the weights sum to one, so a ridge toward zero is felt at every update.

Beyond the paper: ``policy_kl_bound`` bounds the KL from the current policy to the fitted one
(:func:`trust_region_ml`); ``demonstration_rounds`` records the demonstrations in rounds
(DAgger), each in the episodes that the eq. 9 fit to the earlier ones plays, where the task's
hook can.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np

from shared.algorithms.base import LearnerSpec, Params
from shared.algorithms.reps_config import REPSConfig
from shared.algorithms.reps_math import (
    LinearGaussian,
    Rollouts,
    from_demonstrations,
    reps_update,
)
from shared.bus.messages import TransitionBatch
from shared.policies.linear_gaussian import LinearGaussianPolicy
from shared.policies.loading import decode_policy_file

STATE_FORMAT = "zenrl.reps/1"

# -- the learner-facing shell ------------------------------------------------------------------


class REPSLearner:
    """Gathers one-step episodes (context, theta, return) and updates the linear-Gaussian
    policy once per ``rollouts_per_iteration`` of them."""

    name = "reps"

    def __init__(
        self,
        config: REPSConfig,
        obs_shape: Sequence[int],
        theta_dim: int,
        task_name: str,
        initial: LinearGaussian,
        action_bounds: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.config, self.task_name, self.action_bounds = config, task_name, action_bounds
        self.obs_shape = tuple(int(d) for d in obs_shape)
        self.d_s, self.d_theta = int(np.prod(self.obs_shape)), int(theta_dim)
        if initial.a.shape != (self.d_theta,) or initial.A.shape != (self.d_theta, self.d_s):
            raise ValueError(
                f"reps: the initial policy has a {initial.a.shape}, A "
                f"{initial.A.shape}; the spaces need ({self.d_theta},) and "
                f"({self.d_theta}, {self.d_s})"
            )
        self.policy = initial
        self.samples = Rollouts.empty(self.d_s, self.d_theta)  # the reused iterations
        self._pending: list[Rollouts] = []
        self.pending_rollouts = self.episodes = self.updates = 0

    # -- ingesting --------------------------------------------------------------------------
    @property
    def spec(self) -> LearnerSpec:
        # On-policy and paced in episodes: every iteration's rollouts come from one policy.
        return LearnerSpec(
            name=self.name,
            on_policy=True,
            pacing="episodes",
            per_version=self.config.rollouts_per_iteration,
        )

    def observe(self, batch: TransitionBatch) -> int:
        """Queue one checked batch of one-step episodes; ``ValueError`` (nothing kept) if an
        episode is longer than one step."""
        n = len(batch)
        multi_step = ~(batch.terminated | batch.truncated) | (batch.step_index != 0)
        if np.any(multi_step):
            raise ValueError(
                f"reps episodes are one step (context, theta, return): "
                f"{int(np.count_nonzero(multi_step))} of {n} rows do not end their "
                "episode at its first step"
            )
        if n == 0:
            return 0
        played_by = np.full(n, self.updates, np.int64)  # the current policy's update number
        contexts = batch.obs.astype(np.float64).reshape(n, self.d_s)
        self._pending.append(
            Rollouts(
                contexts,
                batch.action.astype(np.float64),
                batch.reward.astype(np.float64),
                played_by,
            )
        )
        self.pending_rollouts += n
        return n

    def ready(self) -> bool:
        return self.pending_rollouts >= self.config.rollouts_per_iteration

    # -- updating ---------------------------------------------------------------------------
    def update(self) -> dict[str, float]:
        if not self._pending:
            raise ValueError("reps: update() with no rollouts pending")
        config = self.config
        newest = Rollouts.concat(self._pending, self.d_s, self.d_theta)  # all of self.updates
        self.samples = Rollouts.concat([self.samples, newest], self.d_s, self.d_theta).since(
            self.updates - config.reuse_iterations + 1
        )
        self._pending, self.episodes = [], self.episodes + self.pending_rollouts
        self.pending_rollouts = 0
        step = reps_update(
            self.samples, config, np.random.default_rng([config.seed, self.updates]), self.policy
        )
        self.policy, self.updates = step.policy, self.updates + 1
        p = step.weights
        return {
            "charts/mean_return": float(newest.returns.mean()),
            "charts/samples": float(len(self.samples)),
            "charts/episodes": float(self.episodes),
            "charts/eta": step.eta,
            "charts/kl": step.kl,
            "charts/policy_kl": step.policy_kl,
            "charts/policy_pull": step.pull,
            "charts/effective_samples": float(1.0 / (p @ p)),
            "charts/entropy": self.policy.entropy(),
            "charts/mean_sd": float(np.sqrt(np.mean(np.diag(self.policy.Sigma)))),
            "charts/dual_converged": float(step.dual_converged),
            "losses/dual": step.dual,
        }

    # -- serving ----------------------------------------------------------------------------
    def variables(self) -> tuple[Params, dict[str, Any]]:
        params = {
            # float64: a float32 Sigma of a few demonstrations can lose positive definiteness.
            "a": self.policy.a.astype(np.float64),
            "A": self.policy.A.astype(np.float64),
            "Sigma": self.policy.Sigma.astype(np.float64),
        }
        meta: dict[str, Any] = {
            "family": "linear_gaussian",
            "algorithm": self.name,
            "task": self.task_name,
            "context_dim": self.d_s,
            "theta_dim": self.d_theta,
            "updates": self.updates,
            "episodes": self.episodes,
        }
        if self.action_bounds is not None:
            meta["action_low"] = [float(x) for x in self.action_bounds[0]]
            meta["action_high"] = [float(x) for x in self.action_bounds[1]]
        return params, meta

    def delta(self) -> Params | None:
        return None  # a, A and Sigma go out whole

    # -- checkpointing ----------------------------------------------------------------------
    def save(self) -> dict[str, Any]:
        return {
            "format": STATE_FORMAT,
            "config": dataclasses.asdict(self.config),
            "a": self.policy.a.copy(),
            "A": self.policy.A.copy(),
            "Sigma": self.policy.Sigma.copy(),
            "samples": self.samples.arrays(),
            "pending": Rollouts.concat(self._pending, self.d_s, self.d_theta).arrays(),
            "pending_rollouts": self.pending_rollouts,
            "episodes": self.episodes,
            "updates": self.updates,
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"not a REPS state: format {state.get('format')!r}")
        if np.shape(state["A"]) != (self.d_theta, self.d_s):
            raise ValueError(
                f"REPS state has A {np.shape(state['A'])}, this learner needs "
                f"({self.d_theta}, {self.d_s})"
            )
        self.policy = LinearGaussian(*(np.array(state[k], np.float64) for k in ("a", "A", "Sigma")))
        self.samples = Rollouts(**{k: np.array(v) for k, v in state["samples"].items()})
        pending = Rollouts(**{k: np.array(v) for k, v in state["pending"].items()})
        self._pending = [pending] if len(pending) else []
        for key in ("pending_rollouts", "episodes", "updates"):
            setattr(self, key, int(state[key]))


def _box_centre(space: gymnasium.spaces.Box) -> np.ndarray:
    """The centre of each bounded dimension, 0 where a bound is infinite."""
    low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
    bounded = np.isfinite(low) & np.isfinite(high)
    return np.where(bounded, 0.5 * (np.where(bounded, low, 0) + np.where(bounded, high, 0)), 0.0)


def _policy_file(path: str, d_s: int, d_theta: int) -> LinearGaussian:
    """The linear-Gaussian policy in a policy file; ``ValueError`` naming the file otherwise."""
    try:
        weights = decode_policy_file(Path(path).read_bytes())
        if weights.meta.get("family") != "linear_gaussian":
            raise ValueError(f"family is {weights.meta.get('family')!r}, not 'linear_gaussian'")
        policy = LinearGaussianPolicy.from_weights(weights.params, weights.meta)
    except Exception as exc:  # unreadable, not a Weights message, or not this family
        raise ValueError(f"reps: init_policy {path!r}: {exc}") from None
    if (policy.theta_dim, policy.context_dim) != (d_theta, d_s):
        raise ValueError(
            f"reps: init_policy {path!r} maps {policy.context_dim} context entries "
            f"to {policy.theta_dim} parameters; the spaces need {d_s} to "
            f"{d_theta}"
        )
    return LinearGaussian(policy.a, policy.A, policy.Sigma)


def build_reps(
    config: REPSConfig, obs_space: gymnasium.Space, action_space: gymnasium.Space, context: Any
) -> REPSLearner:
    """The registry's factory: the first policy from ``init_policy`` (the one file this module
    reads, at build time), from the task's demonstrations (eq. 9), or centred and isotropic."""
    task = context.task
    if not isinstance(obs_space, gymnasium.spaces.Box):
        raise ValueError(f"reps: contexts (observations) must be a Box, got {obs_space}")
    if not isinstance(action_space, gymnasium.spaces.Box) or len(action_space.shape) != 1:
        raise ValueError(f"reps: theta (the action) must be a 1-D Box, got {action_space}")
    obs_shape, d_theta = obs_space.shape, int(action_space.shape[0])
    d_s = int(np.prod(obs_shape))
    if d_s % config.policy_kl_kinds:
        raise ValueError(
            f"reps: policy_kl_kinds = {config.policy_kl_kinds} does not split "
            f"the {d_s} context entries into equal blocks"
        )
    if config.init_policy is not None and config.demonstrations > 0:
        raise ValueError("reps: set init_policy or demonstrations, not both")
    if config.init_policy is not None:
        initial = _policy_file(config.init_policy, d_s, d_theta)
    elif config.demonstrations > 0:
        if task.demonstrations is None:
            raise ValueError(
                f"reps: demonstrations = {config.demonstrations}, but task "
                f"{task.name!r} records none (TaskSpec.demonstrations)"
            )
        rounds: dict[str, Any] = {}
        if config.demonstration_rounds:  # a hook without rounds takes three arguments

            def imitate_policy(C: np.ndarray, T: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
                fit = from_demonstrations(C, T, config.init_sd, config.ridge, config.min_variance)
                return lambda s: fit.a + fit.A @ np.asarray(s, np.float64).reshape(-1)

            rounds = {"rounds": config.demonstration_rounds, "imitate_policy": imitate_policy}
        contexts, thetas = task.demonstrations(
            config.demonstrations, context.seed, context.task_args, **rounds
        )
        contexts = np.asarray(contexts, np.float64)
        if contexts.ndim > 2:  # [M, *obs_shape]: contexts are flattened observations
            contexts = contexts.reshape(contexts.shape[0], -1)
        thetas = np.asarray(thetas, np.float64)
        shapes_fit = contexts.shape[1:] == (d_s,) and thetas.shape == (len(contexts), d_theta)
        if not (
            shapes_fit
            and len(thetas)
            and np.all(np.isfinite(contexts))
            and np.all(np.isfinite(thetas))
        ):
            raise ValueError(
                f"reps: task {task.name!r} demonstrations are contexts "
                f"{contexts.shape} and thetas {thetas.shape}; expected finite "
                f"[M, {d_s}] and [M, {d_theta}] with M > 0"
            )
        initial = from_demonstrations(
            contexts,
            thetas,
            config.init_sd,
            config.ridge,
            config.min_variance,
            config.demonstration_sigma,
        )
    else:
        initial = LinearGaussian(
            _box_centre(action_space), np.zeros((d_theta, d_s)), config.init_sd**2 * np.eye(d_theta)
        )
    if config.initial_sd_scale != 1.0:
        initial = dataclasses.replace(initial, Sigma=config.initial_sd_scale**2 * initial.Sigma)
    low, high = np.asarray(action_space.low), np.asarray(action_space.high)
    bounds = (low, high) if np.all(np.isfinite(low)) and np.all(np.isfinite(high)) else None
    return REPSLearner(config, obs_shape, d_theta, task.name, initial, bounds)
