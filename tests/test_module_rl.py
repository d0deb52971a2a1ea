"""Module-level learners: value iteration against a closed form, ARTDP and RTQL steps, learning
a small stochastic MDP with admissible actions, save/restore, and the cost-minimising policy."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pydantic
import pytest

from shared.algorithms.module_rl import (
    TERMINAL,
    ADPConfig,
    ARTDPConfig,
    CostModel,
    ModuleLearner,
    RTQLConfig,
    bellman_backup,
    q_from_values,
    rtql_update,
    value_iteration,
)
from shared.bus.codec import DecodeError
from shared.bus.messages import TransitionBatch
from shared.policies.q_table import QTablePolicy, SparseQTable, boltzmann_action_probs
from tests.fakes import Fed, TransitionRows

GAMMA = 0.9
# The toy task's spaces: the state number as a one-entry observation, three modules.
OBS_SPACE = gym.spaces.Box(0.0, 3.0, (1,), np.float32)
ACTIONS = gym.spaces.Discrete(3)


def test_value_iteration_matches_the_closed_form_of_a_chain():
    # s0 -a0-> s1 -a0-> goal, cost 1 each; a1 loops in place at cost 1.
    model = CostModel.empty(2, 2)
    for _ in range(3):
        model.add(0, 0, 1.0, 1)
        model.add(1, 0, 1.0, TERMINAL)
        model.add(0, 1, 1.0, 0)
        model.add(1, 1, 1.0, 1)
    admissible = np.ones((2, 2), bool)
    values, sweeps = value_iteration(model, admissible, GAMMA, np.zeros(2))
    np.testing.assert_allclose(values, [1 + GAMMA, 1.0], atol=1e-6)
    q = q_from_values(model, values, GAMMA)
    assert q[0, 1] == pytest.approx(1 + GAMMA * values[0], abs=1e-6)
    assert sweeps < 100


def test_untried_pairs_look_free_and_inadmissible_ones_are_never_the_minimum():
    model = CostModel.empty(2, 2)
    model.add(0, 0, 1.0, TERMINAL)
    admissible = np.array([[True, False], [True, True]])
    values, _ = value_iteration(model, admissible, GAMMA, np.zeros(2))
    assert values[0] == pytest.approx(1.0)  # a1 (untried, Q = 0) is not admissible in s0
    assert values[1] == 0.0  # nothing tried in s1: optimistic


def test_bellman_backup_touches_one_state():
    model = CostModel.empty(3, 1)
    model.add(0, 0, 2.0, 1)
    model.add(1, 0, 1.0, TERMINAL)
    values = np.array([0.0, 5.0, 7.0])
    out = bellman_backup(model, np.ones((3, 1), bool), GAMMA, values, 0)
    assert out[0] == pytest.approx(2.0 + GAMMA * 5.0)
    assert out[1:].tolist() == [5.0, 7.0]


def test_rtql_update_and_terminal_target():
    q = np.array([[1.0, 4.0], [3.0, 2.0]])
    admissible = np.array([[True, True], [True, False]])  # in s1 only a0: min is 3, not 2
    error = rtql_update(q, admissible, 0, 1, 1.0, 1, alpha=0.5, gamma=GAMMA)
    assert error == pytest.approx(1.0 + GAMMA * 3.0 - 4.0)
    assert q[0, 1] == pytest.approx(4.0 + 0.5 * error)
    rtql_update(q, admissible, 0, 0, 0.0, TERMINAL, alpha=1.0, gamma=GAMMA)
    assert q[0, 0] == 0.0


def one_step(s: int, a: int, cost: float, s_next: int | None) -> TransitionRows:
    return TransitionRows(
        np.array([[s]], np.float32),
        np.array([a]),
        np.array([-cost], np.float32),
        np.array([[s_next if s_next is not None else s]], np.float32),
        np.array([s_next is None]),
        np.array([False]),
        np.zeros(1, np.int64),
        np.zeros(1, np.int64),
    )


def fed(learner: ModuleLearner) -> Fed:
    """The learner service's way into ``learner``: the batch check bound to the toy's spaces."""
    return Fed(learner, OBS_SPACE, ACTIONS)


def index(obs: np.ndarray) -> np.ndarray:
    return np.asarray(obs).reshape(len(obs), -1)[:, 0].astype(np.int64)


def mask(obs: np.ndarray) -> np.ndarray:
    # Action 2 ("unjam") is admissible only in state 2.
    return np.array([True, True, int(obs[0]) == 2])


def play(learner: ModuleLearner, trials: int, rng: np.random.Generator) -> list[int]:
    """A 4-state task: from s0 action 1 reaches s1 (p .8) or stays; s1 action 1 reaches the goal
    at cost 1; action 0 always leads to s2 (stuck) where only action 2 escapes to s0."""
    lengths, feed = [], fed(learner)
    for _ in range(trials):
        s, steps = 0, 0
        while steps < 30:
            allowed = np.flatnonzero(mask(np.array([s])))
            q = learner.q[s, allowed]
            probs = boltzmann_action_probs(-q, learner.temperature)
            a = int(allowed[rng.choice(len(allowed), p=probs)])
            if s == 2:
                s_next = 0 if a == 2 else 2
            elif a == 0:
                s_next = 2
            elif s == 0:
                s_next = 1 if rng.random() < 0.8 else 0
            else:
                s_next = None
            assert feed(one_step(s, a, 1.0, s_next)) == 1
            assert learner.ready()
            learner.update()
            steps += 1
            if s_next is None:
                break
            s = s_next
        lengths.append(steps)
    return lengths


@pytest.mark.parametrize(
    "config",
    [
        ADPConfig(temperature0=5.0, gamma=GAMMA),
        ARTDPConfig(temperature0=5.0, gamma=GAMMA),
        RTQLConfig(temperature0=5.0, gamma=GAMMA, schedule="constant", learning_rate=0.25),
        RTQLConfig(temperature0=5.0, gamma=GAMMA),
    ],
)
def test_each_learner_finds_the_short_way_and_respects_admissibility(config):
    learner = ModuleLearner(config, 4, 3, index, mask, "toy")
    lengths = play(learner, 300, np.random.default_rng(0))
    assert [learner.greedy_action(s) for s in (0, 1, 2)] == [1, 1, 2]
    assert not learner.admissible[0, 2] and learner.admissible[2, 2]
    assert np.mean(lengths[-50:]) < 4.0
    if not isinstance(config, RTQLConfig):
        np.testing.assert_allclose(learner.q[1, 1], 1.0, atol=1e-6)  # c = 1, then the goal


def test_adp_beats_constant_rate_q_learning_on_the_early_trials():
    adp = ModuleLearner(ADPConfig(temperature0=5.0, gamma=GAMMA), 4, 3, index, mask, "toy")
    rtql_config = RTQLConfig(temperature0=5.0, gamma=GAMMA, schedule="constant", learning_rate=0.1)
    rtql = ModuleLearner(rtql_config, 4, 3, index, mask, "toy")
    adp_steps = np.mean(play(adp, 40, np.random.default_rng(1)))
    rtql_steps = np.mean(play(rtql, 40, np.random.default_rng(1)))
    assert adp_steps < rtql_steps


def test_published_table_is_a_cost_policy_with_the_mask():
    learner = ModuleLearner(ADPConfig(temperature0=0.0, gamma=GAMMA), 4, 3, index, mask, "toy")
    play(learner, 50, np.random.default_rng(2))
    params, meta = learner.variables()
    assert meta["objective"] == "cost" and meta["rule"] == "boltzmann"
    table = SparseQTable(4, 3, 0, 0.0, 0.0)
    table.load(params)
    policy = QTablePolicy(
        table, index, 0.0, meta["temperature"], minimize=True, rule="boltzmann", action_mask=mask
    )
    rng = np.random.default_rng(0)
    for s in (0, 1, 2):
        greedy = policy.select_action(np.array([s], np.float32), rng, True)[0]
        assert greedy == learner.greedy_action(s)
    # Greedy and exploring alike never pick a masked action.
    picks = {policy.select_action(np.array([0], np.float32), rng)[0] for _ in range(50)}
    assert 2 not in picks


def test_save_restore_and_config_validation():
    a = ModuleLearner(ADPConfig(gamma=GAMMA), 4, 3, index, mask, "toy")
    play(a, 10, np.random.default_rng(3))
    b = ModuleLearner(ADPConfig(gamma=GAMMA), 4, 3, index, mask, "toy")
    b.restore(a.save())
    np.testing.assert_array_equal(a.q, b.q)
    assert b.temperature == a.temperature
    with pytest.raises(ValueError, match="state"):
        ModuleLearner(RTQLConfig(), 4, 3, index, mask, "toy").restore(a.save())
    with pytest.raises((pydantic.ValidationError, TypeError)):
        ADPConfig(learning_rate=0.1)  # type: ignore[call-arg]
    with pytest.raises(pydantic.ValidationError):
        RTQLConfig(schedule="fast")  # type: ignore[arg-type]


def test_the_spec_takes_transitions_as_they_come_unpaced():
    for config, name in ((ADPConfig(), "adp"), (ARTDPConfig(), "artdp"), (RTQLConfig(), "rtql")):
        spec = ModuleLearner(config, 4, 3, index, mask, "toy").spec
        assert (spec.name, spec.on_policy, spec.data_kind, spec.deltas) == (
            name,
            False,
            "transitions",
            False,
        )
        assert spec.pacing is None and spec.pacing_meta() == {}


@pytest.mark.parametrize(
    ("rows", "match"),
    [
        (one_step(0, 1, 1.0, 7), "do not map to states"),  # next_obs: state 7 of 4
        (one_step(-1, 1, 1.0, 0), "do not map to states"),
    ],
    ids=["next_obs", "obs"],
)
def test_obs_that_are_no_state_are_refused_by_the_learner_and_change_nothing(rows, match):
    learner = ModuleLearner(ADPConfig(gamma=GAMMA), 4, 3, index, mask, "toy")
    feed = fed(learner)
    assert feed(one_step(0, 1, 1.0, 1)) == 1
    before = learner.save()
    with pytest.raises(ValueError, match=match):
        feed(rows)
    assert len(learner._pending) == 1 and learner.ready()
    after = learner.save()
    for key, value in before["arrays"].items():
        np.testing.assert_array_equal(after["arrays"][key], value, err_msg=key)


def test_actions_outside_the_modules_are_refused_by_the_batch_check():
    learner = ModuleLearner(ADPConfig(gamma=GAMMA), 4, 3, index, mask, "toy")
    with pytest.raises(ValueError, match="out of range"):
        fed(learner)(one_step(0, 3, 1.0, 1))
    assert not learner.ready() and not learner.seen.any()


def test_a_nan_cost_is_refused_by_the_decoder():
    batch = one_step(0, 1, float("nan"), 1).as_batch()
    with pytest.raises(DecodeError) as refused:
        TransitionBatch.from_map(batch.to_map())
    assert refused.value.reason == "nonfinite" and "reward" in str(refused.value)
