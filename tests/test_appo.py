"""Asynchronous PPO (shared/algorithms/appo.py): the host keeps rows within ``max_policy_lag``
versions and counts the rest, the lag histogram goes out in the status, the actors' window is
in the weights, and the learner learns CartPole in process."""

from __future__ import annotations

import numpy as np
import pytest

from shared.algorithms.appo import APPO, APPOConfig
from shared.algorithms.policy_lag import LagHistogram, bucket_labels, split_by_lag
from tests.test_protocol_doc import PpoLearnerOnBus

APPO_TINY = {
    "name": "appo",
    "config": {"n_steps": 256, "batch_size": 64, "n_epochs": 2, "max_policy_lag": 2},
}


def test_split_by_lag_keeps_rows_within_the_limit_and_no_future_ones() -> None:
    lags, keep, future = split_by_lag(np.array([5, 4, 3, 2, 6]), current_version=5, max_lag=2)
    assert lags.tolist() == [0, 1, 2, 3, 0] and keep.tolist() == [True, True, True, False, False]
    assert future.tolist() == [False, False, False, False, True]


def test_the_histogram_buckets_by_powers_of_two() -> None:
    assert bucket_labels() == ["0", "1", "2", "3-4", "5-8", "9-16", "17-32", "33-64", "65+"]
    hist = LagHistogram()
    assert hist.metrics() == {}
    hist.add(np.array([0, 0, 1, 4, 5, 70]), dropped=1)
    m = hist.metrics()
    assert m["lag/share/0"] == pytest.approx(2 / 6) and m["lag/share/3-4"] == pytest.approx(1 / 6)
    assert m["lag/share/5-8"] == m["lag/share/65+"] == pytest.approx(1 / 6)
    assert m["lag/max"] == 70 and m["lag/dropped_share"] == pytest.approx(1 / 6)
    assert sum(v for k, v in m.items() if k.startswith("lag/share/")) == pytest.approx(1.0)


def test_the_learner_keeps_lagged_rows_within_the_limit_and_counts_the_rest(tmp_path) -> None:
    learner = PpoLearnerOnBus(tmp_path, algorithm=APPO_TINY)
    try:
        for _ in range(4):
            learner.send([0] * 64)
        learner.wait_for(lambda s: s.weights_version == 1, "version 1")
        for _ in range(4):  # version 0's rows, one behind: used (V-trace corrects them)
            learner.send([0] * 64)
        status = learner.wait_for(lambda s: s.weights_version == 2, "version 2 from lag-1 rows")
        assert "lagged" not in status.dropped and "stale" not in status.dropped
        learner.send([0] * 32 + [1] * 32)  # lag 2 (kept) and 1
        learner.send([0] * 16)  # still lag 2
        status = learner.wait_for(lambda s: s.env_steps == 512 + 80, "the lag-2 rows")
        assert "lagged" not in status.dropped
        for _ in range(3):
            learner.send([2] * 64)
        status = learner.wait_for(lambda s: s.weights_version == 3, "version 3")
        learner.send([0] * 8 + [3] * 8)  # 3 behind: dropped; then current
        learner.send([9] * 4)  # a version never published
        status = learner.wait_for(lambda s: s.env_steps == 592 + 192 + 20, "the last rows")
        assert status.dropped == {"lagged": 8, "stale": 4}
        m = status.metrics
        # 256 rows at lag 0, 256 at 1, then 32 at 2 and 32 at 1, 16 at 2, 192 at 0 (and the 8
        # late rows at 3, dropped but in the histogram); the 4 from the future are not.
        seen = 256 + 256 + 64 + 16 + 192 + 16
        assert m["lag/share/0"] == pytest.approx((256 + 192 + 8) / seen)
        assert m["lag/share/2"] == pytest.approx(48 / seen)
        assert m["lag/share/3-4"] == pytest.approx(8 / seen) and m["lag/max"] == 3
        assert m["lag/dropped_share"] == pytest.approx(8 / seen)
        assert m["time/update_s"] > 0 and m["time/ingest_s"] > 0
    finally:
        learner.close()


def test_the_weights_carry_the_actors_window_not_a_barrier() -> None:
    import gymnasium as gym

    env = gym.make("CartPole-v1")
    config = APPOConfig(n_steps=1024, max_policy_lag=16)
    assert config.window_rows == 1024 * 8
    learner = APPO(config, env.observation_space, env.action_space)
    assert not learner.spec.on_policy and learner.spec.max_policy_lag == 16
    assert learner.spec.pacing_meta() == {"rows_per_version": 8192}
    assert APPO(APPOConfig(n_steps=256, rows_ahead=300), env.observation_space,
                env.action_space).spec.pacing_meta() == {"rows_per_version": 300}  # fmt: skip
