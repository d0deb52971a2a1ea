"""Contextual REPS: the dual's gradient against finite differences, the KL bound of the update,
the learner end to end on a contextual quadratic through its interface and the linear_gaussian
policy (each value-feature kind), demonstrations (eq. 9), bad batches, save/restore and the
policy family."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import scipy.stats

from shared.algorithms.base import published_meta
from shared.algorithms.registry import ALGORITHMS, TaskContext, validate_algorithm
from shared.algorithms.reps import REPSConfig, REPSLearner, build_reps
from shared.algorithms.reps_math import (
    LinearGaussian,
    Rollouts,
    bounded_kl,
    kernel_basis,
    kinds_of,
    policy_kl,
    reps_dual,
    reps_update,
    solve_dual,
    trust_region_ml,
    value_features,
    weighted_ml,
    weights_kl,
)
from shared.bus.codec import DecodeError
from shared.bus.messages import TransitionBatch, Weights, encode_message
from shared.policies.linear_gaussian import LinearGaussianPolicy
from shared.policies.loading import policy_from_weights
from shared.tasks.base import TaskSpec
from tests.fakes import Fed, TransitionRows

# -- the contextual quadratic: s ~ U(-1, 1), R(theta, s) = -(theta - (K s + C))^2; the optimal
# policy is theta = C + K s with no noise.
K, C = 2.0, 0.5
CONTEXTS = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
THETAS = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
QUADRATIC = TaskSpec(name="contextual_quadratic", make_env=lambda: None)


def make_learner(task: TaskSpec = QUADRATIC, obs=CONTEXTS, act=THETAS, **changes) -> REPSLearner:
    return build_reps(REPSConfig(**changes), obs, act, TaskContext(task, {}, 7))


def feed(learner: REPSLearner, rows: TransitionRows, obs=CONTEXTS, act=THETAS) -> int:
    """Hand ``rows`` to ``learner`` as the learner service does: through the batch check."""
    return Fed(learner, obs, act)(rows)


def one_step_rows(s: np.ndarray, theta: np.ndarray, reward: np.ndarray) -> TransitionRows:
    n = len(reward)
    s = np.asarray(s, np.float32)
    return TransitionRows(
        obs=s,
        action=np.asarray(theta),
        reward=np.asarray(reward, np.float32),
        next_obs=s.copy(),
        terminated=np.ones(n, bool),
        truncated=np.zeros(n, bool),
        episode_id=np.arange(n),
        step_index=np.zeros(n, np.int64),
    )


def rollouts(learner: REPSLearner, n: int, rng: np.random.Generator) -> TransitionRows:
    """n episodes of the quadratic played by the learner's published policy."""
    policy = policy_from_weights(*learner.variables())
    s = rng.uniform(-1.0, 1.0, (n, 1))
    theta = np.array([policy.select_action(x, rng)[0] for x in s])
    return one_step_rows(s, theta, -((theta[:, 0] - (K * s[:, 0] + C)) ** 2))


def train(learner: REPSLearner, updates: int, seed: int = 0) -> list[dict[str, float]]:
    rng, stats = np.random.default_rng(seed), []
    for _ in range(updates):
        assert not learner.ready()
        feed(learner, rollouts(learner, learner.config.rollouts_per_iteration, rng))
        assert learner.ready()
        stats.append(learner.update())
    return stats


def random_problem(n: int, d_s: int, seed: int) -> Rollouts:
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, d_s))
    theta = rng.normal(size=(n, 2))
    R = -np.sum((theta - s[:, :1]) ** 2, axis=1) + 3.0 * s[:, -1] + 100.0
    return Rollouts(s, theta, R, np.zeros(n, np.int64))


# -- the maths ---------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["linear", "squared", "kernel"])
def test_the_dual_gradient_matches_central_finite_differences(kind):
    rng = np.random.default_rng(1)
    z = rng.normal(size=(40, 2))
    centres, bandwidth = kernel_basis(z, 3, rng)
    Phi = value_features(z, kind, centres, bandwidth)
    R = rng.normal(size=40) * 2.0
    for _ in range(5):
        x = np.concatenate([[rng.uniform(0.2, 3.0)], rng.normal(size=Phi.shape[1])])
        _, grad = reps_dual(x, R, Phi, 0.7)
        h = 1e-6
        numeric = [
            (reps_dual(x + h * e, R, Phi, 0.7)[0] - reps_dual(x - h * e, R, Phi, 0.7)[0]) / (2 * h)
            for e in np.eye(len(x))
        ]
        np.testing.assert_allclose(grad, numeric, rtol=1e-5, atol=1e-6)


def test_the_dual_is_stable_for_large_returns_and_small_eta():
    Phi = np.ones((3, 1))
    g, grad = reps_dual(np.array([1e-3, 0.0]), np.array([1000.0, 999.0, 0.0]), Phi, 0.5)
    # LME = 1e6 - log 3 (+ e^-1000, e^-1e6): g = eta (eps + LME) = 0.5e-3 + 1000 - 1e-3 log 3.
    assert np.isfinite(g) and np.all(np.isfinite(grad))
    assert g == pytest.approx(0.5e-3 + 1000.0 - 1e-3 * np.log(3), rel=1e-9)


def test_value_features_have_a_constant_and_the_documented_columns():
    z = np.array([[1.0, 2.0], [-1.0, 0.5]])
    np.testing.assert_allclose(value_features(z, "linear"), [[1, 1, 2], [1, -1, 0.5]])
    np.testing.assert_allclose(value_features(z, "squared")[0], [1, 1, 2, 1, 2, 4])
    kernel = value_features(z, "kernel", centres=np.array([[1.0, 2.0]]), bandwidth=2.0)
    np.testing.assert_allclose(kernel[:, 0], 1.0)
    np.testing.assert_allclose(kernel[:, 1], [1.0, np.exp(-(4 + 2.25) / 8)])


def test_kernel_centres_are_seeded_and_the_bandwidth_is_the_median_distance():
    z = np.array([[0.0], [1.0], [3.0], [10.0], [11.0]])
    centres, bandwidth = kernel_basis(z, 2, np.random.default_rng(0))
    again, _ = kernel_basis(z, 2, np.random.default_rng(0))
    np.testing.assert_array_equal(centres, again)
    np.testing.assert_allclose(np.sort(centres[:, 0]), [4 / 3, 10.5])  # the two clusters' means
    gaps = [abs(a - b) for i, a in enumerate(z[:, 0]) for b in z[i + 1 :, 0]]
    assert bandwidth == pytest.approx(np.median(gaps))
    few, _ = kernel_basis(np.zeros((4, 1)), 3, np.random.default_rng(0))
    assert len(few) == 1  # as many centres as distinct contexts


@pytest.mark.parametrize("epsilon", [0.1, 0.5, 0.9, 2.0])
@pytest.mark.parametrize("kind", ["linear", "squared", "kernel"])
def test_the_update_weights_meet_the_kl_bound(epsilon, kind):
    samples = random_problem(200, 2, seed=3)
    step = reps_update(
        samples, REPSConfig(epsilon=epsilon, value_features=kind), np.random.default_rng(0)
    )
    assert weights_kl(step.weights) == pytest.approx(step.kl)
    assert step.kl <= epsilon + 1e-4
    assert step.kl >= epsilon - 1e-3  # log 200 > epsilon: the bound is active at the optimum
    assert step.weights.sum() == pytest.approx(1.0)


def test_with_few_samples_the_kl_stays_below_a_bound_it_cannot_reach():
    R, Phi = np.array([0.0, 1.0]), np.ones((2, 1))  # KL(p || uniform) <= log 2 < 0.9
    eta, _, result = solve_dual(R, Phi, 0.9)
    assert result.success and eta == pytest.approx(1e-4)  # at the lower bound
    samples = Rollouts(np.zeros((2, 1)), np.array([[0.0], [1.0]]), R, np.zeros(2, np.int64))
    step = reps_update(samples, REPSConfig(value_features="linear"), np.random.default_rng(0))
    assert step.kl <= np.log(2) + 1e-9
    assert step.policy.a[0] == pytest.approx(1.0, abs=1e-6)  # all the weight on the better one
    assert np.all(np.linalg.eigvalsh(step.policy.Sigma) > 0)


def test_the_dual_value_is_reported_in_return_units():
    samples = random_problem(100, 1, seed=4)
    scaled = Rollouts(
        samples.contexts, samples.thetas, 10.0 * samples.returns - 7.0, samples.iteration
    )
    config = REPSConfig(value_features="squared")
    one = reps_update(samples, config, np.random.default_rng(0))
    ten = reps_update(scaled, config, np.random.default_rng(0))
    np.testing.assert_allclose(one.weights, ten.weights, atol=1e-9)  # REPS is affine-invariant
    assert ten.eta == pytest.approx(10.0 * one.eta)
    assert ten.dual == pytest.approx(10.0 * one.dual - 7.0)


# -- the learner end to end --------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["linear", "squared", "kernel"])
def test_reps_learns_the_optimal_linear_policy_of_a_contextual_quadratic(kind):
    learner = make_learner(value_features=kind)  # the paper's epsilon, 25 rollouts, 20 reused
    stats = train(learner, updates=25)
    policy = policy_from_weights(*learner.variables())
    assert policy.a[0] == pytest.approx(C, abs=0.02)
    assert policy.A[0, 0] == pytest.approx(K, abs=0.02)
    assert np.sqrt(policy.Sigma[0, 0]) < 0.02
    assert stats[-1]["charts/mean_return"] > -1e-3 > stats[0]["charts/mean_return"]
    assert stats[-1]["charts/entropy"] < stats[0]["charts/entropy"]
    assert all(s["charts/kl"] <= 0.9 + 1e-4 for s in stats)
    assert stats[-1]["charts/samples"] == 20 * 25  # the last 20 iterations' rollouts
    assert stats[-1]["charts/episodes"] == 25 * 25


def test_reps_within_a_policy_trust_region_still_learns_the_quadratic_and_keeps_its_bound():
    learner = make_learner(policy_kl_bound=0.5)
    stats = train(learner, updates=40)
    policy = policy_from_weights(*learner.variables())
    assert policy.a[0] == pytest.approx(C, abs=0.05)
    assert policy.A[0, 0] == pytest.approx(K, abs=0.05)
    assert all(s["charts/policy_kl"] <= 0.5 * (1 + 1e-3) for s in stats)
    assert any(s["charts/policy_pull"] > 0 for s in stats)  # the bound was felt


def test_the_learner_publishes_one_version_per_iteration_and_its_spaces():
    learner = make_learner(
        obs=gym.spaces.Box(-1, 1, (3,), np.float32),
        act=gym.spaces.Box(np.float32([0, -2]), np.float32([4, 2])),
        rollouts_per_iteration=10,
        init_sd=0.5,
    )
    params, meta = learner.variables()
    assert meta["family"] == "linear_gaussian" and "episodes_per_version" not in meta
    spec = learner.spec
    assert (spec.name, spec.on_policy, spec.data_kind) == ("reps", True, "transitions")
    assert spec.pacing_meta() == {"episodes_per_version": 10}  # one version per iteration
    assert published_meta(learner)["episodes_per_version"] == 10
    assert (meta["context_dim"], meta["theta_dim"]) == (3, 2)
    assert meta["action_low"] == [0.0, -2.0] and meta["action_high"] == [4.0, 2.0]
    np.testing.assert_array_equal(params["a"], [2.0, 0.0])  # the centre of the action box
    np.testing.assert_array_equal(params["A"], np.zeros((2, 3)))
    np.testing.assert_array_equal(params["Sigma"], 0.25 * np.eye(2))
    assert all(v.dtype == np.float64 for v in params.values())
    policy = policy_from_weights(params, meta)
    np.testing.assert_array_equal(policy.clip_action(np.array([5.0, -3.0])), [4.0, -2.0])


def test_ready_counts_new_rollouts_and_update_consumes_them():
    learner, rng = make_learner(rollouts_per_iteration=6, value_features="linear"), None
    rng = np.random.default_rng(0)
    assert feed(learner, rollouts(learner, 4, rng)) == 4
    assert not learner.ready()
    assert feed(learner, rollouts(learner, 3, rng)) == 3
    assert learner.ready()
    stats = learner.update()
    assert stats["charts/samples"] == 7 and not learner.ready()
    assert learner.variables()[1]["updates"] == 1


# -- demonstrations ----------------------------------------------------------------------------

A_TRUE = np.array([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]])
a_TRUE = np.array([0.1, -0.2, 0.3])


def linear_demonstrations(m: int, seed: int, task_args) -> tuple[np.ndarray, np.ndarray]:
    s = np.random.default_rng(seed).uniform(-1, 1, (m, 2))
    return s, a_TRUE + s @ A_TRUE.T


DEMO_TASK = TaskSpec(name="demo", make_env=lambda: None, demonstrations=linear_demonstrations)
DEMO_OBS = gym.spaces.Box(-1, 1, (2,), np.float32)
DEMO_ACT = gym.spaces.Box(-10, 10, (3,), np.float32)


def test_noiseless_demonstrations_give_the_linear_relation_and_cov_theta():
    learner = make_learner(DEMO_TASK, DEMO_OBS, DEMO_ACT, demonstrations=12)
    np.testing.assert_allclose(learner.policy.a, a_TRUE, atol=1e-4)
    np.testing.assert_allclose(learner.policy.A, A_TRUE, atol=1e-4)
    _, thetas = linear_demonstrations(12, 7, {})  # the job's seed reaches the task
    np.testing.assert_allclose(learner.policy.Sigma, np.cov(thetas.T) + 1e-6 * np.eye(3))


def test_the_ridge_pulls_toward_zero_or_toward_the_current_policy():
    """Samples that say nothing new about the slopes (their thetas follow the current policy):
    a ridge toward zero shrinks the slopes, a ridge toward the policy keeps them."""
    rng = np.random.default_rng(0)
    contexts = rng.normal(size=(50, 2)) * [1.0, 4.0] + [0.5, -2.0]
    current = LinearGaussian(a_TRUE, A_TRUE, np.eye(3))
    thetas = a_TRUE + contexts @ A_TRUE.T + 0.01 * rng.normal(size=(50, 3))
    p = np.full(50, 1.0 / 50)
    toward_zero = weighted_ml(contexts, thetas, p, ridge=1.0, min_variance=1e-6)
    toward_policy = weighted_ml(contexts, thetas, p, ridge=1.0, min_variance=1e-6, prior=current)
    assert np.linalg.norm(toward_zero.A) < 0.7 * np.linalg.norm(A_TRUE)
    np.testing.assert_allclose(toward_policy.A, A_TRUE, atol=0.01)
    np.testing.assert_allclose(toward_policy.a, a_TRUE, atol=0.02)
    # Unlike slopes the data contradict, which the data still move however hard the pull.
    flipped = a_TRUE + contexts @ (-A_TRUE).T
    moved = weighted_ml(contexts, flipped, p, ridge=0.1, min_variance=1e-6, prior=current)
    assert np.linalg.norm(moved.A + A_TRUE) < 0.2 * np.linalg.norm(A_TRUE)


def test_policy_kl_is_the_closed_form_gaussian_kl_averaged_over_contexts():
    old = LinearGaussian(np.array([0.5]), np.array([[2.0]]), np.array([[0.04]]))
    new = LinearGaussian(np.array([0.3]), np.array([[1.0]]), np.array([[0.09]]))
    contexts = np.array([[-1.0], [0.0], [2.0]])
    gaps = (0.5 + 2.0 * contexts[:, 0]) - (0.3 + 1.0 * contexts[:, 0])
    closed = np.log(0.3 / 0.2) + (0.04 + gaps**2) / (2 * 0.09) - 0.5  # KL of 1-D Gaussians
    assert policy_kl(old, new, contexts) == pytest.approx(closed.mean())
    assert policy_kl(old, old, contexts) == pytest.approx(0.0, abs=1e-12)
    singular = LinearGaussian(new.a, new.A, np.zeros((1, 1)))
    assert policy_kl(old, singular, contexts) == float("inf")


def test_the_trust_region_keeps_the_fit_within_its_kl_of_the_current_policy():
    """Samples whose thetas follow slopes opposite to the current policy's: the plain fit jumps
    there; within a bound it moves only that far, toward the samples; a loose bound changes
    nothing."""
    rng = np.random.default_rng(1)
    contexts = rng.normal(size=(200, 2))
    current = LinearGaussian(a_TRUE, A_TRUE, 0.25 * np.eye(3))
    thetas = a_TRUE + contexts @ (-A_TRUE).T + 0.1 * rng.normal(size=(200, 3))
    p = rng.dirichlet(np.ones(200))
    plain = weighted_ml(contexts, thetas, p, 1e-6, 1e-6)
    jump = policy_kl(current, plain, contexts)
    assert jump > 100
    bounded, pull = trust_region_ml(contexts, thetas, p, 1e-6, 1e-6, None, current, 0.5)
    assert pull > 0
    assert policy_kl(current, bounded, contexts) == pytest.approx(0.5, rel=1e-3)
    assert 0 < np.linalg.norm(bounded.A - A_TRUE) < np.linalg.norm(plain.A - A_TRUE)
    assert np.sum((bounded.A - plain.A) * (A_TRUE - plain.A)) > 0  # on the way back to current
    # Pulled all the way, the fit is the current policy, Sigma too (even with a floor that the
    # current Sigma already holds).
    held = weighted_ml(contexts, thetas, p, 1e-6, 0.1, None, current, 1e12)
    np.testing.assert_allclose(held.A, A_TRUE, atol=1e-6)
    np.testing.assert_allclose(held.Sigma, current.Sigma, atol=1e-6)
    loose, no_pull = trust_region_ml(contexts, thetas, p, 1e-6, 1e-6, None, current, 2 * jump)
    assert no_pull == 0.0
    np.testing.assert_array_equal(loose.A, plain.A)
    np.testing.assert_array_equal(loose.Sigma, plain.Sigma)


def test_a_trust_region_by_kind_holds_a_rare_kind_to_the_bound_too():
    """Contexts in two blocks, one per kind, 80% of the first kind: the samples of the rare
    kind ask for the opposite slopes. Under the mean over all contexts the rare kind moves past
    the bound; with policy_kl_kinds = 2 each kind stays within it."""
    rng = np.random.default_rng(3)
    n, rare = 250, rng.random(250) < 0.2
    block = np.hstack([rng.normal(size=(n, 2)), np.ones((n, 1))])
    contexts = np.zeros((n, 6))
    contexts[~rare, :3], contexts[rare, 3:] = block[~rare], block[rare]
    A = np.hstack([A_TRUE, np.zeros((3, 1)), -A_TRUE, np.zeros((3, 1))])
    current = LinearGaussian(a_TRUE, A, 0.25 * np.eye(3))
    flipped = A * np.r_[1, 1, 1, -1, -1, 1]  # the rare kind's slopes turned round
    thetas = np.where(rare[:, None], a_TRUE + contexts @ flipped.T, a_TRUE + contexts @ A.T)
    thetas = thetas + 0.5 * rng.normal(size=thetas.shape)  # Sigma's own: the means must move
    p = rng.dirichlet(np.ones(n))
    np.testing.assert_array_equal(kinds_of(contexts, 2), rare.astype(int))
    by_mean, _ = trust_region_ml(contexts, thetas, p, 1e-6, 1e-6, None, current, 0.2)
    by_kind, pull = trust_region_ml(contexts, thetas, p, 1e-6, 1e-6, None, current, 0.2, 2)
    assert policy_kl(current, by_mean, contexts) == pytest.approx(0.2, rel=1e-3)
    # the mean lets it go further (and the shared Sigma, blown up by the rare kind's jump,
    # spends much of the common kind's share too)
    assert policy_kl(current, by_mean, contexts[rare]) > 0.26
    assert policy_kl(current, by_kind, contexts[rare]) == pytest.approx(0.2, rel=1e-3)
    assert policy_kl(current, by_kind, contexts[~rare]) < 0.2
    assert bounded_kl(current, by_kind, contexts, 2) == pytest.approx(0.2, rel=1e-3) and pull > 0
    with pytest.raises(ValueError, match="policy_kl_kinds = 4 does not split a context of 6"):
        kinds_of(contexts, 4)


def test_demonstration_rounds_reach_the_task_with_an_eq9_imitation():
    calls = []

    def rounds_hook(count, seed, task_args, rounds=0, imitate_policy=None):
        contexts, thetas = linear_demonstrations(count * (rounds + 1), seed, task_args)
        stroke = imitate_policy(contexts[:count], thetas[:count])
        calls.append((count, rounds, stroke(contexts[count])))
        return contexts, thetas

    task = dataclasses.replace(DEMO_TASK, demonstrations=rounds_hook)
    learner = make_learner(task, DEMO_OBS, DEMO_ACT, demonstrations=6, demonstration_rounds=2)
    ((count, rounds, theta),) = calls
    assert (count, rounds) == (6, 2)
    contexts, _ = linear_demonstrations(18, 7, {})
    np.testing.assert_allclose(theta, a_TRUE + A_TRUE @ contexts[6], atol=1e-3)  # eq. 9's mean
    np.testing.assert_allclose(learner.policy.A, A_TRUE, atol=1e-4)  # fitted to all 18


def test_a_residual_sigma_explores_by_what_the_context_does_not_explain():
    def noisy(m, seed, task_args):
        s, theta = linear_demonstrations(m, seed, task_args)
        return s, theta + 0.1 * np.random.default_rng(seed + 1).standard_normal(theta.shape)

    task = dataclasses.replace(DEMO_TASK, demonstrations=noisy)
    cov = make_learner(task, DEMO_OBS, DEMO_ACT, demonstrations=400).policy
    residual = make_learner(
        task, DEMO_OBS, DEMO_ACT, demonstrations=400, demonstration_sigma="residual"
    ).policy
    np.testing.assert_allclose(residual.A, cov.A)  # the same mean
    np.testing.assert_allclose(np.diag(residual.Sigma), 0.01, rtol=0.2)  # the noise's variance
    assert np.all(np.diag(cov.Sigma) > 5 * np.diag(residual.Sigma))  # + what s explains


def test_initial_sd_scale_scales_the_first_sigma_however_it_was_made():
    for start in ({"demonstrations": 12}, {}):
        plain = make_learner(DEMO_TASK, DEMO_OBS, DEMO_ACT, **start).policy
        scaled = make_learner(DEMO_TASK, DEMO_OBS, DEMO_ACT, initial_sd_scale=0.5, **start).policy
        np.testing.assert_array_equal(scaled.a, plain.a)
        np.testing.assert_array_equal(scaled.A, plain.A)
        np.testing.assert_allclose(scaled.Sigma, 0.25 * plain.Sigma)


def test_one_demonstration_sets_the_mean_and_an_isotropic_sigma():
    learner = make_learner(DEMO_TASK, DEMO_OBS, DEMO_ACT, demonstrations=1, init_sd=3.0)
    s, theta = linear_demonstrations(1, 7, {})
    np.testing.assert_allclose(learner.policy.a + learner.policy.A @ s[0], theta[0], atol=1e-9)
    np.testing.assert_allclose(learner.policy.Sigma, 9.0 * np.eye(3))


def test_demonstrations_need_the_task_hook_and_the_right_shapes():
    with pytest.raises(ValueError, match="records none"):
        make_learner(QUADRATIC, demonstrations=5)
    with pytest.raises(ValueError, match="demonstrations are contexts"):
        make_learner(DEMO_TASK, gym.spaces.Box(-1, 1, (3,)), DEMO_ACT, demonstrations=5)


def test_build_needs_box_spaces():
    with pytest.raises(ValueError, match="theta"):
        make_learner(act=gym.spaces.Discrete(3))
    with pytest.raises(ValueError, match="contexts"):
        make_learner(obs=gym.spaces.Discrete(3))


# -- bad batches -------------------------------------------------------------------------------


def bad_batches() -> dict[str, tuple[TransitionRows, str, str]]:
    """name: (rows, the layer that refuses them, what it says): the learner (one-step
    episodes only), the batch check (the spaces), or the decoder (NaN, inf)."""
    s, theta, reward = np.zeros((3, 1)), np.zeros((3, 1), np.float32), np.zeros(3)
    one_step = "reps episodes are one step"
    batches = {}
    rows = one_step_rows(s, theta, reward)
    rows.terminated = np.array([True, False, True])
    batches["multi-step rows"] = (rows, "learner", one_step)
    rows = one_step_rows(s, theta, reward)
    rows.step_index = np.array([0, 1, 0])
    batches["a second step"] = (rows, "learner", one_step)
    rows = one_step_rows(s, theta, np.array([0.0, np.nan, 0.0]))
    batches["NaN reward"] = (rows, "decoder", "reward")
    rows = one_step_rows(s, theta, reward)
    rows.obs = np.array([[0.0], [np.inf], [0.0]], np.float32)
    batches["inf context"] = (rows, "decoder", "obs")
    rows = one_step_rows(s, np.array([[0.0], [np.nan], [0.0]], np.float32), reward)
    batches["NaN theta"] = (rows, "decoder", "action")
    rows = one_step_rows(s, np.zeros((3, 2), np.float32), reward)
    batches["wrong action shape"] = (rows, "check", "action")
    batches["flat actions"] = (one_step_rows(s, np.zeros(3, np.float32), reward), "check", "action")
    rows = one_step_rows(s, np.zeros((3, 1), np.int64), reward)
    batches["int actions"] = (rows, "check", "expected float")
    batches["wrong obs shape"] = (one_step_rows(np.zeros((3, 2)), theta, reward), "check", "obs")
    return batches


@pytest.mark.parametrize(
    "name", sorted(k for k, (_, layer, _) in bad_batches().items() if layer != "decoder")
)
def test_a_bad_batch_raises_and_leaves_the_learner_as_it_was(name):
    rows, layer, match = bad_batches()[name]
    learner = make_learner(rollouts_per_iteration=3, value_features="linear")
    feed(learner, rollouts(learner, 2, np.random.default_rng(0)))
    before = learner.save()
    with pytest.raises(ValueError, match=match) as refused:
        feed(learner, rows)
    assert ("reps" in str(refused.value)) == (layer == "learner")  # who refused it
    after = learner.save()
    assert learner.pending_rollouts == 2 and not learner.ready()
    assert after.keys() == before.keys()
    for key in ("a", "A", "Sigma"):
        np.testing.assert_array_equal(after[key], before[key])
    for field in before["pending"]:
        np.testing.assert_array_equal(after["pending"][field], before["pending"][field])


@pytest.mark.parametrize(
    "name", sorted(k for k, (_, layer, _) in bad_batches().items() if layer == "decoder")
)
def test_a_non_finite_batch_does_not_decode(name):
    rows, _, column = bad_batches()[name]
    with pytest.raises(DecodeError, match=column) as refused:
        TransitionBatch.from_map(rows.as_batch().to_map())
    assert refused.value.reason == "nonfinite"
    s, theta = np.zeros((3, 1)), np.zeros((3, 1), np.float32)
    TransitionBatch.from_map(one_step_rows(s, theta, np.zeros(3)).as_batch().to_map())


# -- save / restore ----------------------------------------------------------------------------


def test_save_restore_gives_an_identical_next_update():
    settings = {"rollouts_per_iteration": 10, "reuse_iterations": 3, "kernel_centres": 6}
    learner = make_learner(**settings)
    train(learner, updates=4)
    rng = np.random.default_rng(5)
    feed(learner, rollouts(learner, 4, rng))  # pending rows travel too
    state = learner.save()
    twin = make_learner(**settings)
    twin.restore(state)
    batch = rollouts(learner, 6, rng)
    feed(learner, batch)
    feed(twin, batch)
    assert learner.update() == twin.update()  # the kernel centres too: seeded by update number
    for (k, mine), theirs in zip(
        learner.variables()[0].items(), twin.variables()[0].values(), strict=True
    ):
        np.testing.assert_array_equal(mine, theirs, err_msg=k)
    assert learner.variables()[1] == twin.variables()[1]


def test_restore_rejects_other_states():
    learner = make_learner()
    with pytest.raises(ValueError, match="not a REPS state"):
        learner.restore({"format": "zenrl.lspi/1"})
    other = make_learner(obs=gym.spaces.Box(-1, 1, (2,)))
    with pytest.raises(ValueError, match="needs"):
        learner.restore(other.save())


# -- the policy family -------------------------------------------------------------------------


def test_the_policy_round_trips_and_samples_its_gaussian():
    learner = make_learner(DEMO_TASK, DEMO_OBS, DEMO_ACT, demonstrations=12)
    params, meta = learner.variables()
    policy = policy_from_weights(params, meta)
    assert isinstance(policy, LinearGaussianPolicy)
    s = np.array([0.3, -0.7], np.float32)
    mean = params["a"].astype(np.float64) + params["A"].astype(np.float64) @ s
    theta, logp = policy.select_action(s, np.random.default_rng(0), deterministic=True)
    assert theta.dtype == np.float32 and theta.shape == (3,)
    np.testing.assert_allclose(theta, mean, rtol=1e-6)
    rng = np.random.default_rng(1)
    draws = [policy.select_action(s, rng) for _ in range(4000)]
    thetas = np.array([d[0] for d in draws], np.float64)
    sigma = params["Sigma"].astype(np.float64)
    reference = scipy.stats.multivariate_normal(mean, sigma)
    np.testing.assert_allclose([d[1] for d in draws[:20]], reference.logpdf(thetas[:20]), rtol=1e-6)
    np.testing.assert_allclose(thetas.mean(axis=0), mean, atol=4 * np.sqrt(sigma.max() / 4000))
    np.testing.assert_allclose(np.cov(thetas.T), sigma, rtol=0.1, atol=0.05)


def test_the_policy_rejects_bad_params():
    params, meta = make_learner(DEMO_TASK, DEMO_OBS, DEMO_ACT, demonstrations=12).variables()
    cases = {
        "not positive definite": {"Sigma": np.diag([1.0, -1.0, 1.0]).astype(np.float32)},
        "not symmetric": {"Sigma": np.array([[1, 0.5, 0], [0, 1, 0], [0, 0, 1]], np.float32)},
        "NaN": {"a": np.array([0, np.nan, 0], np.float32)},
        "A has shape": {"A": np.zeros((2, 2), np.float32)},
        "context_dim": {"A": np.zeros((3, 5), np.float32)},
        "Sigma has shape": {"Sigma": np.eye(2, dtype=np.float32)},
    }
    for message, change in cases.items():
        with pytest.raises(ValueError, match=f"linear_gaussian .*{message}"):
            policy_from_weights({**params, **change}, meta)
    with pytest.raises(ValueError, match="missing"):
        policy_from_weights({"a": params["a"]}, meta)


def policy_file(tmp_path, params, meta) -> str:
    path = tmp_path / "policy.msgpack"
    path.write_bytes(encode_message(Weights("job", "learner", 0, 3, params, meta)))
    return str(path)


def test_a_run_can_start_from_a_policy_file(tmp_path):
    params, meta = make_learner(DEMO_TASK, DEMO_OBS, DEMO_ACT, demonstrations=12).variables()
    path = policy_file(tmp_path, params, meta)
    learner = make_learner(DEMO_TASK, DEMO_OBS, DEMO_ACT, init_policy=path)
    for key in ("a", "A", "Sigma"):
        np.testing.assert_array_equal(learner.variables()[0][key], params[key])
    with pytest.raises(ValueError, match="maps 2 context entries"):
        make_learner(DEMO_TASK, gym.spaces.Box(-1, 1, (4,)), DEMO_ACT, init_policy=path)
    with pytest.raises(ValueError, match="not 'linear_gaussian'"):
        path = policy_file(tmp_path, params, {**meta, "family": "mlp"})
        make_learner(DEMO_TASK, DEMO_OBS, DEMO_ACT, init_policy=path)
    with pytest.raises(ValueError, match="missing.msgpack"):
        make_learner(DEMO_TASK, DEMO_OBS, DEMO_ACT, init_policy=str(tmp_path / "missing.msgpack"))
    with pytest.raises(ValueError, match="not both"):
        make_learner(DEMO_TASK, DEMO_OBS, DEMO_ACT, init_policy=path, demonstrations=3)


def test_the_registry_knows_reps_and_rejects_unknown_settings():
    assert "reps" in ALGORITHMS
    config = validate_algorithm("reps", {"epsilon": 0.5, "value_features": "squared"}, seed=11)
    assert isinstance(config, REPSConfig) and config.seed == 11 and config.epsilon == 0.5
    with pytest.raises(ValueError, match="algorithm.config.bandwidth"):
        validate_algorithm("reps", {"bandwidth": 2.0})
    with pytest.raises(ValueError, match="algorithm.config.value_features"):
        validate_algorithm("reps", {"value_features": "cubic"})
