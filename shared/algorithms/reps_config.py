"""Contextual REPS's settings: the ``[algorithm.config]`` table of the ``reps`` learner
(:mod:`shared.algorithms.reps`)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import ConfigDict, Field
from pydantic.dataclasses import dataclass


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
