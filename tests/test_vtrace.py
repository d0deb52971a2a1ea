"""V-trace (shared/algorithms/vtrace.py) against a direct implementation of the paper's sum,
and its on-policy limits: n-step lambda = 1 returns, and GAE's TD(lambda) targets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.algorithms.ppo_math import compute_gae
from shared.algorithms.vtrace import vtrace


def random_rows(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "log_rho": rng.normal(0.0, 0.7, n),
        "rewards": rng.normal(0.0, 1.0, n),
        "values": rng.normal(0.0, 1.0, n),
        "next_values": rng.normal(0.0, 1.0, n),
        "terminated": rng.random(n) < 0.1,
        "chain_cut": rng.random(n) < 0.1,
    }


def direct_vtrace(rows, gamma, lam, rho_bar, c_bar):
    """Espeholt et al. eq. (1) summed term by term, each chain on its own: O(n^2)."""
    ratio = np.exp(rows["log_rho"])
    rho, c = np.minimum(rho_bar, ratio), lam * np.minimum(c_bar, ratio)
    v, r = rows["values"], rows["rewards"]
    done, cut = rows["terminated"], rows["chain_cut"]
    n = len(v)
    ends = [t for t in range(n) if done[t] or cut[t] or t == n - 1]  # last row of each chain

    def value_after(t):  # V(s_{t+1}) as the chain sees it
        return 0.0 if done[t] else rows["next_values"][t]

    targets = np.zeros(n)
    for s in range(n):
        end = next(e for e in ends if e >= s)
        total, weight = v[s], 1.0
        for t in range(s, end + 1):
            delta = rho[t] * (r[t] + gamma * value_after(t) - v[t])
            total += gamma ** (t - s) * weight * delta
            weight *= c[t]
        targets[s] = total
    advantages = np.zeros(n)
    for s in range(n):
        inside = not (done[s] or cut[s]) and s + 1 < n
        nxt = targets[s + 1] if inside else value_after(s)
        advantages[s] = rho[s] * (r[s] + gamma * nxt - v[s])
    return targets, advantages


@pytest.mark.parametrize("rho_bar, c_bar", [(1.0, 1.0), (2.0, 0.5), (math.inf, math.inf)])
@pytest.mark.parametrize("lam", [1.0, 0.9])
def test_vtrace_matches_the_direct_sum_on_random_data(rho_bar, c_bar, lam) -> None:
    rows = random_rows(200, seed=3)
    got = vtrace(**rows, gamma=0.97, lam=lam, rho_bar=rho_bar, c_bar=c_bar)
    targets, advantages = direct_vtrace(rows, 0.97, lam, rho_bar, c_bar)
    np.testing.assert_allclose(got.value_targets, targets, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(got.advantages, advantages, rtol=1e-10, atol=1e-10)
    assert np.all(got.rho <= rho_bar)


def n_step_returns(rows, gamma):
    """Monte Carlo returns to the next cut, bootstrapped there from V(s') (0 if terminated)."""
    n = len(rows["rewards"])
    out = np.zeros(n)
    following = 0.0
    for t in range(n - 1, -1, -1):
        done, cut = rows["terminated"][t], rows["chain_cut"][t] or t == n - 1
        if done:
            following = 0.0
        elif cut:
            following = rows["next_values"][t]
        following = rows["rewards"][t] + gamma * following
        out[t] = following
    return out


def consistent(rows):
    """Real rows: inside a chain, row t's next state is row t + 1's state."""
    inside = ~(rows["terminated"][:-1] | rows["chain_cut"][:-1])
    next_values = rows["next_values"].copy()
    next_values[:-1][inside] = rows["values"][1:][inside]
    return dict(rows, next_values=next_values)


def test_on_policy_and_unclipped_it_is_the_n_step_lambda_1_return() -> None:
    rows = consistent(dict(random_rows(300, seed=5), log_rho=np.zeros(300)))
    got = vtrace(**rows, gamma=0.95, lam=1.0, rho_bar=math.inf, c_bar=math.inf)
    np.testing.assert_allclose(got.value_targets, n_step_returns(rows, 0.95), atol=1e-10)


def test_on_policy_with_lambda_it_is_gae_s_td_lambda_target() -> None:
    rows = dict(random_rows(300, seed=8), log_rho=np.zeros(300))
    got = vtrace(**rows, gamma=0.98, lam=0.8, rho_bar=1.0, c_bar=1.0)
    advantages, returns = compute_gae(
        rows["rewards"], rows["values"], rows["next_values"], rows["terminated"],
        rows["chain_cut"], 0.98, 0.8,
    )  # fmt: skip
    np.testing.assert_allclose(got.value_targets, returns, atol=1e-10)
    # and the policy-gradient advantage is the one-step TD error on the V-trace target
    assert np.all(np.isfinite(got.advantages)) and not np.allclose(got.advantages, advantages)


def test_truncation_bounds_the_weights_of_an_off_policy_row() -> None:
    rows = dict(random_rows(50, seed=1), log_rho=np.full(50, 5.0))  # pi >> mu everywhere
    clipped = vtrace(**rows, gamma=0.9, rho_bar=1.0, c_bar=1.0)
    on_policy = vtrace(**dict(rows, log_rho=np.zeros(50)), gamma=0.9)
    np.testing.assert_allclose(clipped.value_targets, on_policy.value_targets)  # clipped to 1
    assert np.allclose(clipped.rho, 1.0)
