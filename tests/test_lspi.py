"""LSPI: LSTD-Q against the exact Q of a policy on Lagoudakis & Parr's chain walk, policy
iteration to the optimum, the accumulating variant, the learner end to end through its
interface and the linear_q policy, bad batches, save/restore and warm starts."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pydantic
import pytest

from shared.algorithms.lspi import LSPIConfig, LSPILearner, build_lspi
from shared.algorithms.lstd import Samples, embed_lstd, greedy_actions, lspi, lstdq, solve_lstd
from shared.algorithms.registry import ALGORITHMS, TaskContext, validate_algorithm
from shared.bus.codec import DecodeError
from shared.bus.messages import TransitionBatch, Weights, encode_message
from shared.policies.linear_q import LinearQPolicy
from shared.policies.loading import policy_from_weights
from shared.tasks.base import LinearFeatures, TaskSpec
from tests.fakes import Fed, TransitionRows

# -- the chain walk (L&P 2003, section 5.1): 4 states, L/R, the move fails (goes the other way)
# with probability 0.1; reward 1 on arriving in either middle state.
N_STATES, N_ACTIONS, SLIP, GAMMA = 4, 2, 0.1, 0.9
REWARD = np.array([0.0, 1.0, 1.0, 0.0])  # by the state arrived in
OPTIMAL = np.array([1, 1, 0, 0])  # R R L L


def transition_matrix() -> np.ndarray:
    """P[s, a, s']: a = 0 moves left, 1 right; the walls keep the walker in place."""
    P = np.zeros((N_STATES, N_ACTIONS, N_STATES))
    for s in range(N_STATES):
        left, right = max(s - 1, 0), min(s + 1, N_STATES - 1)
        P[s, 0, left] += 1 - SLIP
        P[s, 0, right] += SLIP
        P[s, 1, right] += 1 - SLIP
        P[s, 1, left] += SLIP
    return P


P = transition_matrix()


def exact_q(policy: np.ndarray) -> np.ndarray:
    """Q^pi [S, A] from the linear Bellman system Q = R + gamma P Q(., pi(.))."""
    R = P @ REWARD  # expected reward of (s, a)
    P_pi = np.zeros((N_STATES * N_ACTIONS, N_STATES * N_ACTIONS))
    for s in range(N_STATES):
        for a in range(N_ACTIONS):
            for s2 in range(N_STATES):
                P_pi[s * N_ACTIONS + a, s2 * N_ACTIONS + policy[s2]] = P[s, a, s2]
    q = np.linalg.solve(np.eye(len(P_pi)) - GAMMA * P_pi, R.ravel())
    return q.reshape(N_STATES, N_ACTIONS)


def optimal_policy() -> np.ndarray:
    q = np.zeros((N_STATES, N_ACTIONS))
    for _ in range(1000):
        q = P @ (REWARD + GAMMA * q.max(axis=1))
    return q.argmax(axis=1)


def tabular_phi(obs: np.ndarray) -> np.ndarray:
    """One-hot features [n, A, A * S] in one block per action: entry (a, s) is a * S + s."""
    states = np.asarray(obs).reshape(len(obs), -1)[:, 0].astype(np.int64)
    phi = np.zeros((len(states), N_ACTIONS, N_ACTIONS * N_STATES))
    for a in range(N_ACTIONS):
        phi[np.arange(len(states)), a, a * N_STATES + states] = 1.0
    return phi


def rich_phi(obs: np.ndarray) -> np.ndarray:
    """The tabular blocks with one entry appended to each: 1 at the right wall."""
    states = np.asarray(obs).reshape(len(obs), -1)[:, 0].astype(np.int64)
    base = tabular_phi(obs).reshape(len(states), N_ACTIONS, N_ACTIONS, N_STATES)
    extra = np.zeros((len(states), N_ACTIONS, N_ACTIONS, 1))
    for a in range(N_ACTIONS):
        extra[:, a, a, 0] = states == N_STATES - 1
    return np.concatenate([base, extra], axis=3).reshape(len(states), N_ACTIONS, -1)


def w_as_q(w: np.ndarray) -> np.ndarray:
    return w.reshape(N_ACTIONS, N_STATES).T


def uniform_samples(per_pair: int, seed: int) -> Samples:
    """Every (s, a) ``per_pair`` times, s' drawn from P."""
    rng = np.random.default_rng(seed)
    s = np.repeat(np.arange(N_STATES), N_ACTIONS * per_pair)
    a = np.tile(np.repeat(np.arange(N_ACTIONS), per_pair), N_STATES)
    cum = P[s, a].cumsum(axis=1)
    s2 = (rng.random(len(s))[:, None] > cum).sum(axis=1)
    obs = s[:, None].astype(np.float32)
    none = np.zeros(len(s), bool)
    return Samples(obs, a, REWARD[s2], s2[:, None].astype(np.float32), none, none.copy())


class ChainWalk(gym.Env):
    """The chain walk as an env: starts in a uniformly random state; never ends by itself."""

    observation_space = gym.spaces.Box(0.0, N_STATES - 1.0, (1,), np.float32)
    action_space = gym.spaces.Discrete(N_ACTIONS)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = int(self.np_random.integers(N_STATES))
        return np.array([self.state], np.float32), {}

    def step(self, action):
        self.state = int(self.np_random.choice(N_STATES, p=P[self.state, int(action)]))
        return np.array([self.state], np.float32), float(REWARD[self.state]), False, False, {}


CHAIN = TaskSpec(
    name="chain_walk",
    make_env=ChainWalk,
    linear_features={
        "eq6": LinearFeatures(N_ACTIONS, N_ACTIONS, N_STATES, tabular_phi),
        "rich": LinearFeatures(N_ACTIONS, N_ACTIONS, N_STATES + 1, rich_phi),
    },
)


@pytest.fixture
def chain_task(monkeypatch):
    import shared.tasks

    monkeypatch.setitem(shared.tasks.TASKS, CHAIN.name, CHAIN)
    return CHAIN


def fed(learner: LSPILearner) -> Fed:
    """The learner service's way into ``learner``: the batch check bound to the chain's spaces."""
    return Fed(learner, ChainWalk.observation_space, ChainWalk.action_space)


def make_learner(**changes) -> LSPILearner:
    """A learner for the chain through the registry's factory: small batches, much exploring."""
    config = LSPIConfig(**{"batch_episodes": 10, "ridge": 1e-6, "epsilon": 0.3, **changes})
    env = ChainWalk()
    return build_lspi(config, env.observation_space, env.action_space, TaskContext(CHAIN, {}, 0))


def rollout(policy, episodes: int, seed: int, steps: int = 20) -> list[TransitionRows]:
    """Episodes of ``steps`` steps, each ending truncated (a time limit: it bootstraps)."""
    env, rng, batches = ChainWalk(), np.random.default_rng(seed), []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed * 1000 + episode)
        rows: dict[str, list] = {k: [] for k in ("obs", "action", "reward", "next_obs")}
        for _ in range(steps):
            action, _ = policy.select_action(obs, rng)
            next_obs, reward, *_ = env.step(action)
            for key, value in zip(rows, (obs, action, reward, next_obs), strict=True):
                rows[key].append(value)
            obs = next_obs
        truncated = np.zeros(steps, bool)
        truncated[-1] = True
        batches.append(
            TransitionRows(
                obs=np.array(rows["obs"]),
                action=np.array(rows["action"], np.int64),
                reward=np.array(rows["reward"], np.float32),
                next_obs=np.array(rows["next_obs"]),
                terminated=np.zeros(steps, bool),
                truncated=truncated,
                episode_id=np.full(steps, episode, np.int64),
                step_index=np.arange(steps),
            )
        )
    return batches


def train(learner: LSPILearner, updates: int, seed: int = 0) -> list[dict[str, float]]:
    stats, feed = [], fed(learner)
    for round_ in range(updates):
        policy = policy_from_weights(*learner.variables())
        for batch in rollout(policy, learner.config.batch_episodes, seed * 100 + round_):
            feed(batch)
        assert learner.ready()
        stats.append(learner.update())
        assert not learner.ready()
    return stats


# -- the maths ---------------------------------------------------------------------------------


def lstdq_of(samples: Samples, policy: np.ndarray) -> np.ndarray:
    phi_sa = tabular_phi(samples.obs)[np.arange(len(samples)), samples.action]
    next_states = samples.next_obs[:, 0].astype(np.int64)
    phi_next = tabular_phi(samples.next_obs)[np.arange(len(samples)), policy[next_states]]
    w, _, _ = lstdq(phi_sa, phi_next, samples.reward, samples.terminated, GAMMA, 1e-9, chunk=100)
    return w


def test_lstdq_matches_the_exact_q_of_a_policy_closer_with_more_samples():
    policy = np.array([1, 1, 1, 1])  # always right
    q = exact_q(policy)
    sizes = (100, 1000, 10_000)
    errors = [np.abs(w_as_q(lstdq_of(uniform_samples(m, seed=1), policy)) - q).max() for m in sizes]
    assert errors[0] > errors[1] > errors[2]
    for m, error in zip(sizes, errors, strict=True):
        assert error < 3 / np.sqrt(m)  # the sampling error: Q is 1-3 here


def test_terminated_rows_do_not_bootstrap_but_truncated_ones_do():
    phi = np.ones((10, 1))
    reward = np.ones(10)
    w_term, _, _ = lstdq(phi, phi, reward, np.ones(10, bool), GAMMA, 0.0)
    w_trunc, _, _ = lstdq(phi, phi, reward, np.zeros(10, bool), GAMMA, 0.0)
    assert w_term[0] == pytest.approx(1.0)
    assert w_trunc[0] == pytest.approx(1 / (1 - GAMMA))


def test_solve_falls_back_to_least_squares_when_singular():
    w = solve_lstd(np.zeros((2, 2)), np.array([1.0, 0.0]), ridge=0.0)
    assert np.all(np.isfinite(w))


def test_greedy_ties_go_to_the_lowest_action():
    assert greedy_actions(tabular_phi(np.zeros((3, 1))), np.zeros(8)).tolist() == [0, 0, 0]


def test_lspi_reaches_the_optimal_policy_of_the_chain_in_a_few_iterations():
    assert optimal_policy().tolist() == OPTIMAL.tolist()
    result = lspi(uniform_samples(500, seed=2), tabular_phi, np.zeros(8), GAMMA, 1e-6, 1e-6, 20)
    assert result.converged and result.iterations <= 6
    q = w_as_q(result.w)
    assert q.argmax(axis=1).tolist() == OPTIMAL.tolist()
    np.testing.assert_allclose(q, exact_q(OPTIMAL), atol=0.1)


def test_accumulate_mode_reaches_it_over_several_batches():
    learner = make_learner(mode="accumulate", stop_on_convergence=False)
    feed = fed(learner)
    for seed in range(6):
        samples = uniform_samples(100, seed=10 + seed)
        truncated = np.zeros(len(samples), bool)
        truncated[:: len(samples) // 10] = True  # ten "episodes" per batch
        rows = TransitionRows(
            samples.obs,
            samples.action,
            samples.reward,
            samples.next_obs,
            samples.terminated,
            truncated,
            np.zeros(len(samples), np.int64),
            np.arange(len(samples)),
        )
        assert feed(rows) == len(samples)  # a transitions learner: every row, as it comes
        stats = learner.update()
    assert stats["charts/samples"] == 6 * 800
    q = w_as_q(learner.w)
    assert q.argmax(axis=1).tolist() == OPTIMAL.tolist()


def test_embed_lstd_keeps_the_old_q_where_the_new_features_are_zero():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(8, 8)) + 8 * np.eye(8)
    b = rng.normal(size=8)
    A_new, b_new = embed_lstd(A, b, n_blocks=2, old_block=4, new_block=5)
    w_old, w_new = solve_lstd(A, b, 1e-3), solve_lstd(A_new, b_new, 1e-3)
    np.testing.assert_allclose(w_new.reshape(2, 5)[:, :4].ravel(), w_old, rtol=1e-10)
    assert np.all(w_new.reshape(2, 5)[:, 4] == 0)
    obs = np.array([[0.0], [1.0], [2.0]])  # not the right wall: the new feature is 0
    np.testing.assert_allclose(rich_phi(obs) @ w_new, tabular_phi(obs) @ w_old, rtol=1e-10)
    with pytest.raises(ValueError):
        embed_lstd(A, b, n_blocks=2, old_block=4, new_block=3)


# -- the learner ---------------------------------------------------------------------------------


def test_the_learner_learns_the_chain_and_its_weights_act_as_linear_q(chain_task):
    learner = make_learner()
    params, meta = learner.variables()
    assert not params["w"].any() and meta["family"] == "linear_q" and meta["n_features"] == 8
    stats = train(learner, updates=4)
    assert set(stats[-1]) >= {
        "charts/weight_change",
        "charts/converged",
        "charts/samples",
        "charts/episodes",
        "charts/lspi_iterations",
        "losses/td_abs",
    }
    assert stats[-1]["charts/episodes"] == 40 and stats[-1]["charts/samples"] == 800
    assert [learner.greedy_action(np.array([s], np.float32)) for s in range(N_STATES)] == list(
        OPTIMAL
    )
    params, meta = learner.variables()
    assert params["w"].dtype == np.float32 and params["lstd/A"].shape == (8, 8)
    policy = policy_from_weights(params, meta)
    assert isinstance(policy, LinearQPolicy) and policy.epsilon == 0.3
    rng = np.random.default_rng(0)
    greedy = [
        policy.select_action(np.array([s], np.float32), rng, deterministic=True)[0]
        for s in range(N_STATES)
    ]
    assert greedy == list(OPTIMAL)
    with pytest.raises(ValueError, match="features"):
        LinearQPolicy.from_weights({"w": np.zeros(5, np.float32)}, meta)


def test_the_spec_paces_the_actors_by_batches_of_episodes():
    learner = make_learner(batch_episodes=7)
    spec = learner.spec
    assert (spec.name, spec.on_policy, spec.data_kind) == ("lspi", False, "transitions")
    assert (spec.pacing, spec.per_version, spec.deltas, spec.extras) == ("episodes", 7, False, ())
    assert spec.pacing_meta() == {"episodes_per_version": 7}
    assert "episodes_per_version" not in learner.variables()[1]  # the spec's, not the meta's


def test_stop_on_convergence_freezes_w_but_counts_the_data(chain_task):
    learner = make_learner(mode="accumulate", tolerance=10.0)  # converges at the second batch
    stats = train(learner, updates=3)
    assert [s["charts/converged"] for s in stats] == [0.0, 1.0, 1.0]
    assert stats[2]["charts/weight_change"] == 0.0 and stats[2]["charts/ignored_samples"] == 200
    assert stats[2]["charts/episodes"] == 30 and learner.variables()[1]["converged"] is True


def good_rows() -> dict[str, np.ndarray]:
    return dict(
        obs=np.zeros((2, 1), np.float32),
        action=np.array([0, 1]),
        reward=np.zeros(2),
        next_obs=np.ones((2, 1), np.float32),
        terminated=np.zeros(2, bool),
        truncated=np.ones(2, bool),
        episode_id=np.arange(2),
        step_index=np.zeros(2, np.int64),
    )


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"action": np.array([0, 2])}, "out of range"),
        ({"action": np.array([0.0, 1.0], np.float32)}, "expected int"),
        ({"obs": np.zeros((2, 2), np.float32)}, "batch obs has shape"),
        ({"obs": np.zeros((2, 2), np.float32), "next_obs": np.ones((2, 2), np.float32)}, "obs"),
    ],
)
def test_batches_that_do_not_fit_the_spaces_are_refused_and_change_nothing(change, match):
    """The batch check (shared.algorithms.feed.BatchCheck) refuses them before the learner."""
    learner = make_learner()
    feed = fed(learner)
    before = learner.save()
    with pytest.raises(ValueError, match=match):
        feed(TransitionRows(**{**good_rows(), **change}))
    after = learner.save()
    assert after["pending_episodes"] == 0 and len(after["pending"]["reward"]) == 0
    assert before.keys() == after.keys()
    assert feed(TransitionRows(**good_rows())) == 2 and learner.pending_episodes == 2


@pytest.mark.parametrize(
    "change",
    [
        {"reward": np.array([0.0, np.nan])},
        {"next_obs": np.array([[0.0], [np.inf]], np.float32)},
        {"obs": np.array([[np.nan], [0.0]], np.float32)},
    ],
)
def test_non_finite_batches_are_refused_by_the_decoder(change):
    """NaN and inf never reach the learner: a message holding them does not decode."""
    TransitionBatch.from_map(TransitionRows(**good_rows()).as_batch().to_map())
    with pytest.raises(DecodeError) as refused:
        TransitionBatch.from_map(TransitionRows(**{**good_rows(), **change}).as_batch().to_map())
    assert refused.value.reason == "nonfinite"


def test_save_restore_round_trip_gives_identical_weights(chain_task):
    learner = make_learner()
    train(learner, updates=2)
    fed(learner)(rollout(policy_from_weights(*learner.variables()), 3, seed=7)[0])
    state = learner.save()
    twin = make_learner()
    twin.restore(state)
    np.testing.assert_array_equal(twin.w, learner.w)
    for each in (learner, twin):
        feed = fed(each)
        for batch in rollout(policy_from_weights(*each.variables()), 10, seed=8):
            feed(batch)
        each.update()
    np.testing.assert_array_equal(twin.w, learner.w)
    with pytest.raises(ValueError, match="format"):
        twin.restore({**state, "format": "zenrl.replay_q/1"})


def write_policy(learner: LSPILearner, path) -> str:
    params, meta = learner.variables()
    weights = Weights(job_id="job", learner_id="l0", seq=0, version=3, params=params, meta=meta)
    path.write_bytes(encode_message(weights))
    return str(path)


def test_warm_start_from_a_policy_file_starts_at_the_old_solution(chain_task, tmp_path):
    old = make_learner()
    train(old, updates=3)
    path = write_policy(old, tmp_path / "policy.msgpack")
    new = make_learner(warm_start=path)
    np.testing.assert_allclose(new.w, old.w, rtol=1e-4, atol=1e-4)  # A, b went out as float32
    richer = make_learner(warm_start=path, features="rich")
    w = richer.w.reshape(N_ACTIONS, N_STATES + 1)
    np.testing.assert_allclose(w[:, :N_STATES].ravel(), old.w, rtol=1e-4, atol=1e-4)
    assert np.all(w[:, N_STATES] == 0)
    train(richer, updates=1)  # and it goes on learning from there
    with pytest.raises(ValueError, match="embed"):
        bad = CHAIN.linear_features["rich"]
        task = TaskSpec(
            CHAIN.name,
            ChainWalk,
            linear_features={
                "eq6": CHAIN.linear_features["eq6"],
                "big": LinearFeatures(N_ACTIONS, 1, bad.n_features, rich_phi),
            },
        )
        config = LSPIConfig(features="big", warm_start=path)
        env = ChainWalk()
        build_lspi(config, env.observation_space, env.action_space, TaskContext(task, {}, 0))


def test_factory_and_config_refuse_what_does_not_fit():
    assert "lspi" in ALGORITHMS
    assert validate_algorithm("lspi", {"mode": "accumulate"}).mode == "accumulate"
    with pytest.raises(ValueError, match="algorithm.config"):
        validate_algorithm("lspi", {"nonsense": 1})
    with pytest.raises(pydantic.ValidationError):
        LSPIConfig(mode="other")
    env = ChainWalk()
    context = TaskContext(CHAIN, {}, 0)
    with pytest.raises(ValueError, match="no linear feature set"):
        build_lspi(LSPIConfig(features="nope"), env.observation_space, env.action_space, context)
    with pytest.raises(ValueError, match="Discrete"):
        build_lspi(LSPIConfig(), env.observation_space, gym.spaces.Discrete(3), context)
