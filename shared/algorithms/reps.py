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
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import gymnasium
import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.spatial.distance
from pydantic import ConfigDict, Field
from pydantic.dataclasses import dataclass

from shared.policies.linear_gaussian import LinearGaussianPolicy
from shared.policies.loading import decode_policy_file

STATE_FORMAT = "zenrl.reps/1"
ETA_MIN = 1e-4  # lower bound on eta over standardised returns: the dual's optimum may be eta -> 0
BANDWIDTH_ROWS = 1000  # the median pairwise distance is taken over at most this many contexts
LLOYD_STEPS = 10
TRUST_REGION_BISECTIONS = 40  # on log10(pull) over [-6, 8]: the pull to within 0.02%


@dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class REPSConfig:
    """Contextual REPS settings; the ``[algorithm.config]`` TOML table."""

    epsilon: Annotated[float, Field(gt=0)] = 0.9
    """The KL bound of eq. 11 (the paper's 0.9)."""
    rollouts_per_iteration: Annotated[int, Field(gt=0)] = 25
    """New one-step episodes per update (and so per published policy version)."""
    reuse_iterations: Annotated[int, Field(gt=0)] = 20
    """Each update weighs the samples of this many latest policies, the newest included."""
    value_features: Literal["linear", "squared", "kernel"] = "kernel"
    """phi(s) of V(s): [1, s], [1, s, s_i s_j (i <= j)], or [1, RBFs] (module doc)."""
    kernel_centres: Annotated[int, Field(gt=0)] = 3
    """RBF centres of the kernel features (the paper's three)."""
    init_sd: Annotated[float, Field(gt=0)] = 1.0
    """Isotropic sd of the first policy without demonstrations or ``init_policy``."""
    min_variance: Annotated[float, Field(gt=0)] = 1e-6
    """Added to Sigma's diagonal after every fit: keeps it positive definite."""
    ridge: Annotated[float, Field(ge=0)] = 1e-6
    """On the slopes (not the offset) of the weighted least squares, in standardised contexts."""
    ridge_toward: Literal["zero", "policy"] = "zero"
    """What the ridge pulls an update's slopes toward: zero, or the current policy's slopes.
    The weights p sum to one, so a ridge of 0.1 toward zero shrinks the slopes by about a tenth
    at every update that the returns do not push back: over a hundred updates the policy loses
    most of its dependence on the context. Toward the policy, the ridge only damps each step."""
    policy_kl_bound: Annotated[float, Field(gt=0)] | None = None
    """Ours, beyond the paper: a trust region on the fitted policy itself. REPS bounds the KL
    of the sample weights, not of the weighted-ML fit, which with few effective samples per
    context dimension can jump far from the current policy. With a bound, the fit maximises
    the weighted likelihood subject to mean_s KL(pi_current(.|s) || pi_new(.|s)) <= bound over
    the samples' contexts (as MPO's M-step does); None (the paper) fits without it."""
    policy_kl_kinds: Annotated[int, Field(ge=1)] = 1
    """Ours: with ``policy_kl_bound``, the context is this many equal blocks, one per kind of
    turn and zero outside its own (tetherball's ``context_features = "by_kind*"``), and the
    bound holds for the mean KL over each kind's contexts, not only over all of them. Under
    the mean over all, a rare kind's turns may move further in one update than the bound
    says, on the fewest effective samples (:func:`kinds_of`)."""
    demonstrations: Annotated[int, Field(ge=0)] = 0
    """M > 0: start from M (context, theta) pairs of the task's player by eq. 9."""
    demonstration_sigma: Literal["cov", "residual"] = "cov"
    """The first Sigma from M > 1 demonstrations: eq. 9's Cov(Theta), or the covariance of the
    fit's residuals (ours): exploration around the fitted mean by what the context does not
    explain. Cov(Theta) also holds the spread the context does explain."""
    demonstration_rounds: Annotated[int, Field(ge=0)] = 0
    """Ours (DAgger): this many more rounds of M demonstrations, each recorded by the task in
    the episodes that the eq. 9 fit to all the earlier ones plays (its mean); the first policy
    is the eq. 9 fit to all (M (rounds + 1) pairs)."""
    init_policy: str | None = None
    """A policy file (encoded Weights, family linear_gaussian) to start from."""
    initial_sd_scale: Annotated[float, Field(gt=0)] = 1.0
    """Ours: the first policy's Sigma, however it was made, times this squared (its sd times
    this). Eq. 9's Cov(Theta) of many demonstrations holds their whole spread over the
    contexts, and exploring by all of it can miss most turns."""
    seed: int = 0
    """Seeds the choice of kernel centres (with the update number); the rest is deterministic."""


# -- the maths ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class LinearGaussian:
    """pi(theta | s) = N(a + A s, Sigma)."""

    a: np.ndarray  # float64 [d_theta]
    A: np.ndarray  # float64 [d_theta, d_s]
    Sigma: np.ndarray  # float64 [d_theta, d_theta]

    def entropy(self) -> float:
        """0.5 log det(2 pi e Sigma)."""
        d = len(self.a)
        return float(0.5 * (d * np.log(2 * np.pi * np.e) + np.linalg.slogdet(self.Sigma)[1]))


@dataclasses.dataclass(frozen=True)
class Rollouts:
    """One-step episodes, columnar: the context, the drawn theta, the return, and the number of
    the update that was current when the episode arrived (which policy played it)."""

    contexts: np.ndarray  # float64 [n, d_s]
    thetas: np.ndarray  # float64 [n, d_theta]
    returns: np.ndarray  # float64 [n]
    iteration: np.ndarray  # int64 [n]

    def __len__(self) -> int:
        return int(self.returns.shape[0])

    @classmethod
    def empty(cls, d_s: int, d_theta: int) -> Rollouts:
        return cls(np.zeros((0, d_s)), np.zeros((0, d_theta)), np.zeros(0), np.zeros(0, np.int64))

    @classmethod
    def concat(cls, parts: Sequence[Rollouts], d_s: int, d_theta: int) -> Rollouts:
        if not parts:
            return cls.empty(d_s, d_theta)
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts])
                     for f in dataclasses.fields(cls)))  # fmt: skip

    def since(self, iteration: int) -> Rollouts:
        keep = self.iteration >= iteration
        return Rollouts(*(getattr(self, f.name)[keep] for f in dataclasses.fields(self)))

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name).copy() for f in dataclasses.fields(self)}


def standardise(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x - mean) / sd per column, with (mean, sd); a constant column keeps sd 1."""
    mean = x.mean(axis=0)
    sd = x.std(axis=0)
    sd = np.where(sd > 1e-12 * np.maximum(1.0, np.abs(mean)), sd, 1.0)
    return (x - mean) / sd, mean, sd


def kernel_basis(
    z: np.ndarray, n_centres: int, rng: np.random.Generator
) -> tuple[np.ndarray, float]:
    """RBF centres and bandwidth for standardised contexts z [n, d_s]: k-means++ seeding, then
    Lloyd steps (fewer centres where there are fewer distinct contexts); the bandwidth is the
    median pairwise distance (over at most BANDWIDTH_ROWS contexts drawn with ``rng``)."""
    n = len(z)
    first = int(rng.integers(n))
    centres = [z[first]]
    d2 = np.sum((z - z[first]) ** 2, axis=1)
    while len(centres) < n_centres and d2.sum() > 0:
        pick = int(rng.choice(n, p=d2 / d2.sum()))
        centres.append(z[pick])
        d2 = np.minimum(d2, np.sum((z - z[pick]) ** 2, axis=1))
    c = np.array(centres)
    for _ in range(LLOYD_STEPS):
        nearest = np.argmin(np.sum((z[:, None] - c[None]) ** 2, axis=2), axis=1)
        for k in range(len(c)):
            members = z[nearest == k]
            if len(members):
                c[k] = members.mean(axis=0)
    rows = z if n <= BANDWIDTH_ROWS else z[rng.choice(n, BANDWIDTH_ROWS, replace=False)]
    gaps = scipy.spatial.distance.pdist(rows)
    bandwidth = float(np.median(gaps)) if gaps.size else 1.0
    return c, bandwidth if bandwidth > 1e-12 else 1.0


def value_features(
    z: np.ndarray, kind: str, centres: np.ndarray | None = None, bandwidth: float = 1.0
) -> np.ndarray:
    """phi(s) [n, K] of standardised contexts z [n, d_s], the constant first:
    "linear" [1, s]; "squared" [1, s, s_i s_j for i <= j]; "kernel" [1, exp(-|s - c_k|^2 /
    (2 bandwidth^2)) for each centre c_k]."""
    ones = np.ones((len(z), 1))
    if kind == "linear":
        return np.hstack([ones, z])
    if kind == "squared":
        i, j = np.triu_indices(z.shape[1])
        return np.hstack([ones, z, z[:, i] * z[:, j]])
    if kind == "kernel":
        if centres is None:
            raise ValueError("kernel features need centres")
        d2 = np.sum((z[:, None] - centres[None]) ** 2, axis=2)
        return np.hstack([ones, np.exp(-d2 / (2 * bandwidth**2))])
    raise ValueError(f"unknown value features {kind!r}")


def _tilt(params: np.ndarray, R: np.ndarray, Phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """z_i = (R_i - gamma^T phi_i) / eta and the normalised weights softmax(z)."""
    eta, gamma = params[0], params[1:]
    z = (R - Phi @ gamma) / eta
    w = np.exp(z - z.max())
    return z, w / w.sum()


def reps_dual(
    params: np.ndarray, R: np.ndarray, Phi: np.ndarray, epsilon: float
) -> tuple[float, np.ndarray]:
    """The dual of eq. 11 and its gradient at params = (eta, gamma...):

        g = eta epsilon + gamma^T phi_hat + eta LME,   LME = log mean_i exp(z_i),
        dg/deta = epsilon + LME - sum_i p_i z_i,   dg/dgamma = phi_hat - sum_i p_i phi_i,

    with z_i = (R_i - gamma^T phi_i) / eta and p = softmax(z); LME shifted by max z."""
    eta = params[0]
    z, p = _tilt(params, R, Phi)
    top = z.max()
    lme = top + np.log(np.mean(np.exp(z - top)))
    phi_hat = Phi.mean(axis=0)
    g = eta * epsilon + params[1:] @ phi_hat + eta * lme
    grad = np.concatenate([[epsilon + lme - p @ z], phi_hat - p @ Phi])
    return float(g), grad


def solve_dual(
    R: np.ndarray, Phi: np.ndarray, epsilon: float, eta_min: float = ETA_MIN
) -> tuple[float, np.ndarray, scipy.optimize.OptimizeResult]:
    """(eta, gamma) minimising :func:`reps_dual` by L-BFGS-B with eta >= eta_min (at the bound
    the KL constraint is slack: epsilon >= log N, say), and the optimiser's result."""
    x0 = np.concatenate([[1.0], np.zeros(Phi.shape[1])])
    bounds = [(eta_min, None)] + [(None, None)] * Phi.shape[1]
    result = scipy.optimize.minimize(
        reps_dual, x0, args=(R, Phi, epsilon), jac=True, method="L-BFGS-B", bounds=bounds,
        options={"maxiter": 1000, "ftol": 1e-12, "gtol": 1e-9},
    )  # fmt: skip
    return float(result.x[0]), result.x[1:].copy(), result


def reps_weights(R: np.ndarray, Phi: np.ndarray, eta: float, gamma: np.ndarray) -> np.ndarray:
    """p_i propto exp((R_i - gamma^T phi_i) / eta), normalised to sum 1 (eq. 12-13)."""
    return _tilt(np.concatenate([[eta], gamma]), R, Phi)[1]


def weights_kl(p: np.ndarray) -> float:
    """KL(p || uniform) = sum p_i log(N p_i): how far the update moves from the samples."""
    nz = p[p > 0]
    return float(np.sum(nz * np.log(len(p) * nz)))


def weighted_ml(
    contexts: np.ndarray, thetas: np.ndarray, p: np.ndarray, ridge: float, min_variance: float,
    prior: LinearGaussian | None = None, anchor: LinearGaussian | None = None, pull: float = 0.0,
) -> LinearGaussian:  # fmt: skip
    """The weighted maximum-likelihood linear Gaussian (eq. 13's update): [a, A] by weighted least
    squares of theta on [1, z] (z the standardised contexts; ``ridge`` on the slopes only, toward
    ``prior``'s slopes if given, else toward zero), then mapped back to raw contexts;
    Sigma = sum p_i r_i r_i^T / (1 - sum p_i^2) + min_variance I over the residuals r_i (the
    unbiased weighted covariance; plain sum where one sample holds nearly all the weight).

    ``pull`` > 0 with an ``anchor`` maximises the weighted log likelihood minus ``pull`` times
    mean_s KL(anchor(.|s) || new(.|s)) over the contexts instead (:func:`trust_region_ml`). The
    KL's mean term and the likelihood share Sigma's metric, so the mean is the least squares fit
    with the anchor's means at every context as extra rows of total weight ``pull``, and Sigma
    = (the Sigma above + pull (anchor Sigma + mean_s d d^T)) / (1 + pull), d the new mean less
    the anchor's. (The floor goes in before the blend: after it, a dimension that the anchor
    explores only at the floor would double its variance, and cost KL, however hard the
    pull.)"""
    z, mean, sd = standardise(contexts)
    X = np.hstack([np.ones((len(z), 1)), z])
    penalty = ridge * np.diag(np.r_[0.0, np.ones(z.shape[1])])
    gram, target = X.T @ (p[:, None] * X) + penalty, X.T @ (p[:, None] * thetas)
    if prior is not None:  # prior's slopes in standardised contexts: A_prior sd, as rows of beta
        target = target + penalty @ np.vstack([np.zeros((1, thetas.shape[1])),
                                               (prior.A * sd).T])  # fmt: skip
    pulled = anchor is not None and pull > 0
    if pulled:
        anchor_means = anchor.a + contexts @ anchor.A.T
        gram = gram + (pull / len(X)) * X.T @ X
        target = target + (pull / len(X)) * X.T @ anchor_means
    beta = np.linalg.lstsq(gram, target, rcond=None)[0]
    residuals = thetas - X @ beta
    A = beta[1:].T / sd  # theta = b0 + B (s - mean) / sd = (b0 - A mean) + A s
    a = beta[0] - A @ mean
    correction = 1.0 - float(p @ p)
    Sigma = (residuals.T * p) @ residuals / (correction if correction > 1e-8 else 1.0)
    Sigma = 0.5 * (Sigma + Sigma.T) + min_variance * np.eye(thetas.shape[1])
    if pulled:  # the floor before the blend: a full pull gives the anchor's Sigma itself
        d = X @ beta - anchor_means
        Sigma = (Sigma + pull * (anchor.Sigma + d.T @ d / len(d))) / (1.0 + pull)
    return LinearGaussian(a, A, Sigma)


def policy_kl(old: LinearGaussian, new: LinearGaussian, contexts: np.ndarray) -> float:
    """mean over the contexts of KL(old(.|s) || new(.|s)) between the two linear Gaussians;
    inf where new's Sigma is not numerically positive definite (no Cholesky factor)."""
    try:
        chol = np.linalg.cholesky(new.Sigma)
    except np.linalg.LinAlgError:
        return float("inf")
    d = (old.a - new.a) + contexts @ (old.A - new.A).T  # [n, d_theta]
    mahalanobis = np.sum(scipy.linalg.solve_triangular(chol, d.T, lower=True) ** 2) / len(d)
    trace = np.trace(scipy.linalg.cho_solve((chol, True), old.Sigma))
    logdets = 2 * np.sum(np.log(np.diag(chol))) - np.linalg.slogdet(old.Sigma)[1]
    return float(0.5 * (trace + mahalanobis - len(old.a) + logdets))


def kinds_of(contexts: np.ndarray, kinds: int) -> np.ndarray:
    """Each context's kind when the context is ``kinds`` equal blocks, one per kind and zero
    outside its own: the block that holds the most (by absolute sum). ``ValueError`` if the
    context does not split into that many blocks."""
    n, d_s = contexts.shape
    if d_s % kinds:
        raise ValueError(f"reps: policy_kl_kinds = {kinds} does not split a context of {d_s}")
    return np.argmax(np.abs(contexts.reshape(n, kinds, d_s // kinds)).sum(axis=2), axis=1)


def bounded_kl(old: LinearGaussian, new: LinearGaussian, contexts: np.ndarray,
               kinds: int = 1) -> float:  # fmt: skip
    """What ``policy_kl_bound`` bounds: :func:`policy_kl` over the contexts, or with
    ``kinds`` > 1 its largest value over the contexts of one kind (:func:`kinds_of`)."""
    if kinds == 1:
        return policy_kl(old, new, contexts)
    labels = kinds_of(contexts, kinds)
    return max(policy_kl(old, new, contexts[labels == k]) for k in np.unique(labels))


def trust_region_ml(
    contexts: np.ndarray, thetas: np.ndarray, p: np.ndarray, ridge: float, min_variance: float,
    prior: LinearGaussian | None, current: LinearGaussian, bound: float, kinds: int = 1,
) -> tuple[LinearGaussian, float]:  # fmt: skip
    """The weighted-ML fit (``prior`` for the ridge) within mean_s KL(current || new) <= bound over
    the contexts (with ``kinds`` > 1: over each kind's, :func:`bounded_kl`), and the pull that
    kept it there: 0 where the plain fit is inside; else the smallest pull of
    :func:`weighted_ml` toward ``current`` that meets the bound, by bisection on log(pull) (the
    KL falls as the pull grows; the fit is current's as the pull -> inf)."""

    def fit(pull: float) -> LinearGaussian:
        return weighted_ml(contexts, thetas, p, ridge, min_variance, prior, current, pull)

    def outside(candidate: LinearGaussian) -> bool:
        return bounded_kl(current, candidate, contexts, kinds) > bound

    plain = fit(0.0)
    if not outside(plain):
        return plain, 0.0
    low, high = -6.0, 8.0  # log10 of the pull
    inside = fit(10.0**high)  # the fit at ``high``, which always meets the bound from here on
    if outside(inside):  # below what rounding reaches
        return inside, 10.0**high
    for _ in range(TRUST_REGION_BISECTIONS):
        middle = 0.5 * (low + high)
        candidate = fit(10.0**middle)
        if outside(candidate):
            low = middle
        else:
            high, inside = middle, candidate
    return inside, 10.0**high


def from_demonstrations(
    contexts: np.ndarray, thetas: np.ndarray, init_sd: float, ridge: float, min_variance: float,
    sigma: str = "cov",
) -> LinearGaussian:  # fmt: skip
    """Eq. 9: [A, a] by least squares of theta on [s, 1] (``ridge`` on the slopes, so M < d_s + 1
    demonstrations still fit), Sigma = Cov(Theta) + min_variance I (``sigma="residual"``: the
    residuals' covariance instead); one demonstration gives Sigma = init_sd^2 I (the paper sets
    it by hand then)."""
    M = len(thetas)
    fit = weighted_ml(contexts, thetas, np.full(M, 1.0 / M), ridge, min_variance)
    if M == 1:
        Sigma = init_sd**2 * np.eye(thetas.shape[1])
    elif sigma == "residual":
        Sigma = fit.Sigma
    else:
        Sigma = np.cov(thetas, rowvar=False).reshape(thetas.shape[1], -1)
        Sigma = Sigma + min_variance * np.eye(thetas.shape[1])
    return LinearGaussian(fit.a, fit.A, Sigma)


@dataclasses.dataclass(frozen=True)
class REPSStep:
    """One update's outcome: the new policy and what the update did."""

    policy: LinearGaussian
    weights: np.ndarray  # p [n]
    eta: float  # in return units
    gamma: np.ndarray  # over standardised returns
    dual: float  # in return units
    kl: float  # of the weights p to the samples (eq. 11's bound)
    dual_converged: bool
    policy_kl: float  # mean_s KL(current || new) over the samples' contexts (the largest kind's
    # with policy_kl_kinds > 1); NaN without current
    pull: float  # toward current that the policy_kl_bound took (0: none)


def reps_update(
    samples: Rollouts, config: REPSConfig, rng: np.random.Generator,
    current: LinearGaussian | None = None,
) -> REPSStep:  # fmt: skip
    """Weigh ``samples`` by the dual's solution and fit the new policy to them (the ridge
    toward ``current``'s slopes where ``config.ridge_toward`` says so; within
    ``config.policy_kl_bound`` of ``current`` where that is set)."""
    z, _, _ = standardise(samples.contexts)
    centres, bandwidth = None, 1.0
    if config.value_features == "kernel":
        centres, bandwidth = kernel_basis(z, config.kernel_centres, rng)
    Phi = value_features(z, config.value_features, centres, bandwidth)
    R, r_mean, r_sd = standardise(samples.returns[:, None])
    R, r_mean, r_sd = R[:, 0], float(r_mean[0]), float(r_sd[0])
    eta, gamma, result = solve_dual(R, Phi, config.epsilon)
    p = reps_weights(R, Phi, eta, gamma)
    prior = current if config.ridge_toward == "policy" else None
    pull = 0.0
    if config.policy_kl_bound is not None and current is not None:
        policy, pull = trust_region_ml(samples.contexts, samples.thetas, p, config.ridge,
                                       config.min_variance, prior, current,
                                       config.policy_kl_bound, config.policy_kl_kinds)  # fmt: skip
    else:
        policy = weighted_ml(samples.contexts, samples.thetas, p, config.ridge,
                             config.min_variance, prior)  # fmt: skip
    moved = (bounded_kl(current, policy, samples.contexts, config.policy_kl_kinds)
             if current is not None else float("nan"))  # fmt: skip
    # g scales with the returns (the constant feature absorbs their shift): back to their units.
    return REPSStep(policy, p, eta * r_sd, gamma, float(result.fun) * r_sd + r_mean,
                    weights_kl(p), bool(result.success), moved, pull)  # fmt: skip


# -- the learner-facing shell ------------------------------------------------------------------


class REPSLearner:
    """Gathers one-step episodes (context, theta, return) and updates the linear-Gaussian
    policy once per ``rollouts_per_iteration`` of them."""

    name = "reps"
    data_kind = "transitions"
    on_policy = True  # the service drops rows of other versions: each batch is one policy's

    def __init__(
        self, config: REPSConfig, obs_shape: Sequence[int], theta_dim: int, task_name: str,
        initial: LinearGaussian, action_bounds: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:  # fmt: skip
        self.config, self.task_name, self.action_bounds = config, task_name, action_bounds
        self.obs_shape = tuple(int(d) for d in obs_shape)
        self.d_s, self.d_theta = int(np.prod(self.obs_shape)), int(theta_dim)
        if initial.a.shape != (self.d_theta,) or initial.A.shape != (self.d_theta, self.d_s):
            raise ValueError(f"reps: the initial policy has a {initial.a.shape}, A "
                             f"{initial.A.shape}; the spaces need ({self.d_theta},) and "
                             f"({self.d_theta}, {self.d_s})")  # fmt: skip
        self.policy = initial
        self.samples = Rollouts.empty(self.d_s, self.d_theta)  # the reused iterations
        self._pending: list[Rollouts] = []
        self.pending_rollouts = self.episodes = self.updates = 0

    # -- ingesting --------------------------------------------------------------------------
    def observe(self, batch: Any) -> int:
        """Queue one batch of one-step episodes; ``ValueError`` (nothing kept) if malformed."""
        reward = np.asarray(batch.reward)
        n = reward.shape[0] if reward.ndim == 1 else -1
        action = np.asarray(batch.action)
        if n < 0 or action.shape != (n, self.d_theta) or action.dtype.kind != "f":
            raise ValueError(f"reps batch needs float actions [n, {self.d_theta}] and "
                             f"rewards [n], got {action.dtype}{action.shape} and "
                             f"{reward.shape}")  # fmt: skip
        if reward.dtype.kind not in "fiu":
            raise ValueError(f"reps batch reward must be numbers, got {reward.dtype}")
        arrays = {"reward": reward.astype(np.float64), "action": action.astype(np.float64)}
        for name in ("obs", "next_obs"):
            arr = np.asarray(getattr(batch, name))
            if arr.shape != (n, *self.obs_shape) or arr.dtype.kind not in "fiu":
                raise ValueError(f"reps batch {name} is {arr.dtype}{arr.shape}, expected numbers "
                                 f"{(n, *self.obs_shape)}")  # fmt: skip
            arrays[name] = arr.astype(np.float64)
        for name, arr in arrays.items():
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"reps batch {name} has NaN or inf")
        terminated = np.asarray(batch.terminated, bool)
        truncated = np.asarray(batch.truncated, bool)
        if terminated.shape != (n,) or truncated.shape != (n,):
            raise ValueError("reps batch terminated/truncated must be bool [n]")
        multi_step = ~(terminated | truncated)
        if getattr(batch, "step_index", None) is not None:  # a bus batch has it; 0 = first step
            step_index = np.asarray(batch.step_index)
            if step_index.shape != (n,):
                raise ValueError(f"reps batch step_index has shape {step_index.shape}, not ({n},)")
            multi_step |= step_index != 0
        if np.any(multi_step):
            raise ValueError(f"reps episodes are one step (context, theta, return): "
                             f"{int(np.count_nonzero(multi_step))} of {n} rows do not end their "
                             "episode at its first step")  # fmt: skip
        if n == 0:
            return 0
        played_by = np.full(n, self.updates, np.int64)  # the current policy's update number
        self._pending.append(Rollouts(arrays["obs"].reshape(n, self.d_s), arrays["action"],
                                      arrays["reward"], played_by))  # fmt: skip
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
    def get_variables(self) -> tuple[dict[str, np.ndarray], dict]:
        params = {
            # float64: a float32 Sigma of a few demonstrations can lose positive definiteness.
            "a": self.policy.a.astype(np.float64),
            "A": self.policy.A.astype(np.float64),
            "Sigma": self.policy.Sigma.astype(np.float64),
        }
        meta: dict[str, Any] = {
            "family": "linear_gaussian", "algorithm": self.name, "task": self.task_name,
            "context_dim": self.d_s, "theta_dim": self.d_theta, "updates": self.updates,
            "episodes": self.episodes,
            # Actors play each batch with one version, then wait for the next
            # (services/sim_actor/actor.py): every iteration's rollouts come from one policy.
            "episodes_per_version": self.config.rollouts_per_iteration,
        }  # fmt: skip
        if self.action_bounds is not None:
            meta["action_low"] = [float(x) for x in self.action_bounds[0]]
            meta["action_high"] = [float(x) for x in self.action_bounds[1]]
        return params, meta

    # -- checkpointing ----------------------------------------------------------------------
    def save(self) -> dict:
        return {
            "format": STATE_FORMAT, "config": dataclasses.asdict(self.config),
            "a": self.policy.a.copy(), "A": self.policy.A.copy(), "Sigma": self.policy.Sigma.copy(),
            "samples": self.samples.arrays(),
            "pending": Rollouts.concat(self._pending, self.d_s, self.d_theta).arrays(),
            "pending_rollouts": self.pending_rollouts, "episodes": self.episodes,
            "updates": self.updates,
        }  # fmt: skip

    def restore(self, state: dict) -> None:
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"not a REPS state: format {state.get('format')!r}")
        if np.shape(state["A"]) != (self.d_theta, self.d_s):
            raise ValueError(f"REPS state has A {np.shape(state['A'])}, this learner needs "
                             f"({self.d_theta}, {self.d_s})")  # fmt: skip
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
        raise ValueError(f"reps: init_policy {path!r} maps {policy.context_dim} context entries "
                         f"to {policy.theta_dim} parameters; the spaces need {d_s} to "
                         f"{d_theta}")  # fmt: skip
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
        raise ValueError(f"reps: policy_kl_kinds = {config.policy_kl_kinds} does not split "
                         f"the {d_s} context entries into equal blocks")  # fmt: skip
    if config.init_policy is not None and config.demonstrations > 0:
        raise ValueError("reps: set init_policy or demonstrations, not both")
    if config.init_policy is not None:
        initial = _policy_file(config.init_policy, d_s, d_theta)
    elif config.demonstrations > 0:
        if task.demonstrations is None:
            raise ValueError(f"reps: demonstrations = {config.demonstrations}, but task "
                             f"{task.name!r} records none (TaskSpec.demonstrations)")  # fmt: skip
        rounds: dict[str, Any] = {}
        if config.demonstration_rounds:  # a hook without rounds takes three arguments

            def imitate_policy(C: np.ndarray, T: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
                fit = from_demonstrations(C, T, config.init_sd, config.ridge, config.min_variance)
                return lambda s: fit.a + fit.A @ np.asarray(s, np.float64).reshape(-1)

            rounds = {"rounds": config.demonstration_rounds, "imitate_policy": imitate_policy}
        contexts, thetas = task.demonstrations(config.demonstrations, context.seed,
                                               context.task_args, **rounds)  # fmt: skip
        contexts = np.asarray(contexts, np.float64)
        if contexts.ndim > 2:  # [M, *obs_shape]: contexts are flattened observations
            contexts = contexts.reshape(contexts.shape[0], -1)
        thetas = np.asarray(thetas, np.float64)
        shapes_fit = contexts.shape[1:] == (d_s,) and thetas.shape == (len(contexts), d_theta)
        if not (shapes_fit and len(thetas) and np.all(np.isfinite(contexts))
                and np.all(np.isfinite(thetas))):  # fmt: skip
            raise ValueError(f"reps: task {task.name!r} demonstrations are contexts "
                             f"{contexts.shape} and thetas {thetas.shape}; expected finite "
                             f"[M, {d_s}] and [M, {d_theta}] with M > 0")  # fmt: skip
        initial = from_demonstrations(contexts, thetas, config.init_sd, config.ridge,
                                      config.min_variance, config.demonstration_sigma)  # fmt: skip
    else:
        initial = LinearGaussian(_box_centre(action_space), np.zeros((d_theta, d_s)),
                                 config.init_sd**2 * np.eye(d_theta))  # fmt: skip
    if config.initial_sd_scale != 1.0:
        initial = dataclasses.replace(initial, Sigma=config.initial_sd_scale**2 * initial.Sigma)
    low, high = np.asarray(action_space.low), np.asarray(action_space.high)
    bounds = (low, high) if np.all(np.isfinite(low)) and np.all(np.isfinite(high)) else None
    return REPSLearner(config, obs_shape, d_theta, task.name, initial, bounds)
