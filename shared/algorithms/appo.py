"""Asynchronous PPO (APPO): PPO's clipped surrogate on rows that older policy versions played,
with V-trace targets (Espeholt et al. 2018, arXiv:1802.01561), as RLlib's APPO and Sample
Factory do.

The synchronous :class:`~shared.algorithms.ppo.PPO` makes its actors wait after each version's
``n_steps`` rows, so that every row it trains on was played by the version it updates. APPO's
actors do not wait for the next version: they play on with the weights they hold, and the rows
reach the learner a few versions late. They stop only when they are ``window_rows`` ahead of
the learner's latest version, rows it would drop as too old (the weights' ``rows_per_version``
carries the window). Its learner

- trains on whatever arrived once ``n_steps`` rows are buffered: by default with as many
  gradient steps per update as PPO takes on ``n_steps`` rows (more rows make bigger
  minibatches), so that it keeps pace with actors faster than its updates (``keep_pace``);
- computes V-trace value targets and advantages with the current networks, the truncated
  importance weights ``pi / mu`` coming from each row's behaviour log-probability (``logp``);
- uses PPO's clipped surrogate, its ratio taken against the policy the update starts from
  (the behaviour policy's lag is V-trace's to correct);
- leaves rows more than ``max_policy_lag`` versions behind to the host, which drops and counts
  them (``lagged``) and keeps the lag histogram (:class:`~shared.algorithms.base.LearnerSpec`).
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
import torch
from pydantic import ConfigDict, Field
from pydantic.dataclasses import dataclass

from shared.algorithms.base import LearnerSpec
from shared.algorithms.ppo import PPO, PPOConfig
from shared.algorithms.vtrace import vtrace


@dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class APPOConfig(PPOConfig):
    """PPO's settings (``n_steps``: rows per update, from any versions) and V-trace's."""

    vtrace_rho_clip: Annotated[float, Field(gt=0)] = 1.0
    """rho-bar: the truncation of the importance weight on each TD error."""
    vtrace_c_clip: Annotated[float, Field(gt=0)] = 1.0
    """c-bar: the truncation of the trace that carries TD errors back (times ``gae_lambda``)."""
    max_policy_lag: Annotated[int, Field(ge=0)] = 16
    """Rows played by a version more than this many behind the learner's are dropped."""
    keep_pace: bool = True
    """Each update makes as many gradient steps as PPO's on ``n_steps`` rows, whatever came:
    more rows make bigger minibatches, so the learner keeps pace with faster actors (their rows
    reused less). False: minibatches of ``batch_size`` rows over everything that came, PPO's
    reuse of every row; a learner slower than its actors then makes them stop at the window."""
    rows_ahead: Annotated[int, Field(gt=0)] | None = None
    """Rows all actors together may play on one version before they stop for a newer one;
    None: ``n_steps * max(1, max_policy_lag // 2)``, so that the learner, taking ``n_steps``
    rows per version, gets them well within the lag limit (RLlib's APPO bounds its samplers'
    requests in flight the same way). Below it the actors never wait."""

    @property
    def window_rows(self) -> int:
        if self.rows_ahead is not None:
            return self.rows_ahead
        return self.n_steps * max(1, self.max_policy_lag // 2)


class APPO(PPO):
    """PPO's shell with V-trace targets and a rows window instead of a barrier: its actors
    stop only ``window_rows`` ahead of the learner's latest version."""

    name = "appo"
    config: APPOConfig

    @property
    def spec(self) -> LearnerSpec:
        # Paced by a window, not a barrier: the actors stop only ``window_rows`` ahead.
        return LearnerSpec(
            name=self.name,
            on_policy=False,
            pacing="rows",
            per_version=self.config.window_rows,
            extras=("logp",),
            max_policy_lag=self.config.max_policy_lag,
        )

    def _minibatches(self, rows: int) -> int:
        if not self.config.keep_pace:
            return super()._minibatches(rows)
        # As many gradient steps per update as PPO makes on n_steps rows: rows that came faster
        # make bigger minibatches, so the learner keeps pace with its actors.
        return max(1, min(rows, self.config.n_steps) // self.config.batch_size)

    def _targets(
        self,
        data: dict[str, np.ndarray],
        obs: torch.Tensor,
        values: np.ndarray,
        next_values: np.ndarray,
        chain_cut: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
        config = self.config
        with torch.no_grad():
            logp, _, _ = self.model.evaluate(obs, torch.as_tensor(data["action"]))
        log_rho = logp.numpy().astype(np.float64) - data["old_logp"].astype(np.float64)
        targets = vtrace(
            log_rho,
            data["reward"],
            values,
            next_values,
            data["terminated"],
            chain_cut,
            config.gamma,
            config.gae_lambda,
            config.vtrace_rho_clip,
            config.vtrace_c_clip,
        )
        # The surrogate's ratio is taken against this update's starting policy (the proximal
        # one), not the behaviour policy: V-trace's weights already correct the advantages for
        # the lag, and a ratio against a version or two back would sit outside the clip range
        # for most rows after one update (Hilton et al. 2021, "Batch size-invariance for
        # policy optimization"; RLlib's APPO clips against its target policy the same way).
        data["old_logp"] = logp.numpy().astype(np.float32)
        ratio = np.exp(log_rho)
        metrics = {
            "vtrace/mean_ratio": float(ratio.mean()),
            # above the clip by more than float32 log-probabilities differ when on-policy
            "vtrace/rho_clipped_fraction": float(np.mean(ratio > config.vtrace_rho_clip + 1e-4)),
        }
        return targets.advantages, targets.value_targets, metrics
