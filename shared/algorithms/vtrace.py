"""V-trace off-policy targets (Espeholt et al. 2018, IMPALA, arXiv:1802.01561, Section 4.1).

The asynchronous PPO learner (:mod:`shared.algorithms.appo`) trains on rows that older policy
versions played. V-trace corrects the value targets and the policy-gradient advantages for
that lag with truncated importance weights of the learner's policy ``pi`` against the
behaviour policy ``mu`` that acted:

- ``rho_t = min(rho_bar, pi(a_t|s_t) / mu(a_t|s_t))`` weighs each TD error;
- ``c_t = lam * min(c_bar, pi(a_t|s_t) / mu(a_t|s_t))`` carries it back along the trajectory;
- ``v_s = V(s) + sum_{t>=s} gamma^{t-s} (prod_{s<=i<t} c_i) rho_t delta_t``, with
  ``delta_t = r_t + gamma V(s_{t+1}) - V(s_t)``;
- the policy-gradient advantage is ``rho_s (r_s + gamma v_{s+1} - V(s))``.

Rows come in stream order with the cuts of :func:`shared.algorithms.ppo_math.stream_order`, as
for GAE: a terminated step does not bootstrap, a cut one (time limit, end of the rows) bootstraps
from ``V(next_obs)``. With ``pi = mu`` and no clipping, ``v_s`` is the n-step return with
lambda = 1 to the next cut.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VTrace:
    value_targets: np.ndarray  # v_s, float64 [n]
    advantages: np.ndarray  # rho_s (r_s + gamma v_{s+1} - V(s)), float64 [n]
    rho: np.ndarray  # the clipped importance weights rho_s, float64 [n]


def vtrace(
    log_rho: np.ndarray,
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    chain_cut: np.ndarray,
    gamma: float,
    lam: float = 1.0,
    rho_bar: float = 1.0,
    c_bar: float = 1.0,
) -> VTrace:
    """V-trace targets for rows in stream order.

    ``log_rho``: ``log pi(a|s) - log mu(a|s)`` per row; ``values``, ``next_values``: the
    learner's ``V(s)`` and ``V(s')``; ``chain_cut[t]``: row ``t + 1`` does not continue row
    ``t``. ``rho_bar`` and ``c_bar`` may be ``inf`` (no truncation).
    """
    ratio = np.exp(np.asarray(log_rho, dtype=np.float64))
    rho = np.minimum(rho_bar, ratio)
    c = lam * np.minimum(c_bar, ratio)
    r = np.asarray(rewards, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    done = np.asarray(terminated, dtype=bool)
    bootstrap = np.where(done, 0.0, np.asarray(next_values, dtype=np.float64))
    continues = ~(np.asarray(chain_cut, dtype=bool) | done)
    delta = rho * (r + gamma * bootstrap - v)
    n = len(r)
    # v_s - V(s) = delta_s + gamma c_s (v_{s+1} - V(s_{s+1})) where the chain continues.
    correction = np.zeros(n, dtype=np.float64)
    carried = 0.0
    for t in range(n - 1, -1, -1):
        carried = delta[t] + (gamma * c[t] * carried if continues[t] else 0.0)
        correction[t] = carried
    targets = v + correction
    # The next state's target: v_{s+1} inside a chain; at a cut, the plain bootstrap V(s').
    next_targets = bootstrap.copy()
    inside = np.flatnonzero(continues[:-1])
    next_targets[inside] = targets[inside + 1]
    advantages = rho * (r + gamma * next_targets - v)
    return VTrace(targets, advantages, rho)
