"""Contextual REPS's maths (the tetherball paper, Section IV-C, eqs. 9-13): the
value features, the dual and its minimisation, the sample weights, the weighted
maximum-likelihood policy and the start from demonstrations. :mod:`shared.algorithms.reps` is
the learner that strings them together; its docstring says which choices are ours.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.spatial.distance

from shared.algorithms.reps_config import REPSConfig

ETA_MIN = 1e-4  # lower bound on eta over standardised returns: the dual's optimum may be eta -> 0
BANDWIDTH_ROWS = 1000  # the median pairwise distance is taken over at most this many contexts
LLOYD_STEPS = 10
TRUST_REGION_BISECTIONS = 40  # on log10(pull) over [-6, 8]: the pull to within 0.02%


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
        return cls(
            *(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(cls))
        )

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
        reps_dual,
        x0,
        args=(R, Phi, epsilon),
        jac=True,
        method="L-BFGS-B",
        bounds=bounds,
        options={"maxiter": 1000, "ftol": 1e-12, "gtol": 1e-9},
    )
    return float(result.x[0]), result.x[1:].copy(), result


def reps_weights(R: np.ndarray, Phi: np.ndarray, eta: float, gamma: np.ndarray) -> np.ndarray:
    """p_i propto exp((R_i - gamma^T phi_i) / eta), normalised to sum 1 (eq. 12-13)."""
    return _tilt(np.concatenate([[eta], gamma]), R, Phi)[1]


def weights_kl(p: np.ndarray) -> float:
    """KL(p || uniform) = sum p_i log(N p_i): how far the update moves from the samples."""
    nz = p[p > 0]
    return float(np.sum(nz * np.log(len(p) * nz)))


def weighted_ml(
    contexts: np.ndarray,
    thetas: np.ndarray,
    p: np.ndarray,
    ridge: float,
    min_variance: float,
    prior: LinearGaussian | None = None,
    anchor: LinearGaussian | None = None,
    pull: float = 0.0,
) -> LinearGaussian:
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
        target = target + penalty @ np.vstack([np.zeros((1, thetas.shape[1])), (prior.A * sd).T])
    pulled = anchor is not None and pull > 0
    if pulled:
        assert anchor is not None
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
        assert anchor is not None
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


def bounded_kl(
    old: LinearGaussian, new: LinearGaussian, contexts: np.ndarray, kinds: int = 1
) -> float:
    """What ``policy_kl_bound`` bounds: :func:`policy_kl` over the contexts, or with
    ``kinds`` > 1 its largest value over the contexts of one kind (:func:`kinds_of`)."""
    if kinds == 1:
        return policy_kl(old, new, contexts)
    labels = kinds_of(contexts, kinds)
    return max(policy_kl(old, new, contexts[labels == k]) for k in np.unique(labels))


def trust_region_ml(
    contexts: np.ndarray,
    thetas: np.ndarray,
    p: np.ndarray,
    ridge: float,
    min_variance: float,
    prior: LinearGaussian | None,
    current: LinearGaussian,
    bound: float,
    kinds: int = 1,
) -> tuple[LinearGaussian, float]:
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
    contexts: np.ndarray,
    thetas: np.ndarray,
    init_sd: float,
    ridge: float,
    min_variance: float,
    sigma: str = "cov",
) -> LinearGaussian:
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
    samples: Rollouts,
    config: REPSConfig,
    rng: np.random.Generator,
    current: LinearGaussian | None = None,
) -> REPSStep:
    """Weigh ``samples`` by the dual's solution and fit the new policy to them (the ridge
    toward ``current``'s slopes where ``config.ridge_toward`` says so; within
    ``config.policy_kl_bound`` of ``current`` where that is set)."""
    z, _, _ = standardise(samples.contexts)
    centres, bandwidth = None, 1.0
    if config.value_features == "kernel":
        centres, bandwidth = kernel_basis(z, config.kernel_centres, rng)
    Phi = value_features(z, config.value_features, centres, bandwidth)
    R_column, r_means, r_sds = standardise(samples.returns[:, None])
    R, r_mean, r_sd = R_column[:, 0], float(r_means[0]), float(r_sds[0])
    eta, gamma, result = solve_dual(R, Phi, config.epsilon)
    p = reps_weights(R, Phi, eta, gamma)
    prior = current if config.ridge_toward == "policy" else None
    pull = 0.0
    if config.policy_kl_bound is not None and current is not None:
        policy, pull = trust_region_ml(
            samples.contexts,
            samples.thetas,
            p,
            config.ridge,
            config.min_variance,
            prior,
            current,
            config.policy_kl_bound,
            config.policy_kl_kinds,
        )
    else:
        policy = weighted_ml(
            samples.contexts, samples.thetas, p, config.ridge, config.min_variance, prior
        )
    moved = (
        bounded_kl(current, policy, samples.contexts, config.policy_kl_kinds)
        if current is not None
        else float("nan")
    )
    # g scales with the returns (the constant feature absorbs their shift): back to their units.
    return REPSStep(
        policy,
        p,
        eta * r_sd,
        gamma,
        float(result.fun) * r_sd + r_mean,
        weights_kl(p),
        bool(result.success),
        moved,
        pull,
    )
