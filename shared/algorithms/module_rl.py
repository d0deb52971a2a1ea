"""Module-level learners (Kalmár, Szepesvári and Lőrincz, "Modular RL: a case study in a robot
domain", Sections 2.1 and 3.4): ADP, ARTDP and real-time Q-learning on a small MDP of costs.

The "state" is the feature vector, the "action" the module switched on; a decision lasts until
the feature vector changes. Costs are minimised (1 per decision, 0 at the goal, 1/(1 - gamma)
when the robot jams), and only the modules a state admits may be chosen.

Read top to bottom: the configs (one per algorithm); the maths - the model estimate
(:class:`CostModel`), :func:`value_iteration` over it, :func:`bellman_backup` at one state, the
RTQL step (:func:`rtql_update`) and its learning-rate schedules; then :class:`ModuleLearner`,
the shell that the learner service hosts for all three.

- **ADP**: count transitions and average costs; after each step solve the estimated MDP to
  convergence by value iteration (cheap: 128 states, 5 modules).
- **ARTDP**: the same model, but only one Bellman backup per step, at the state just left.
- **RTQL-1/2/3**: Q-learning with alpha = 50 / (100 + n(s, a)) (search-then-converge), 0.1 or
  0.25 (``learning_rate``).

State-action pairs never tried have Q = 0, the lowest possible cost: optimism that makes even a
greedy learner (T0 = 0) try every admissible module once. Exploration is the paper's Boltzmann
rule on -Q with T_t = T0 * 0.999^t (t counts decisions); it travels in the published weights
(the ``q_table`` family, ``objective = "cost"``, ``rule = "boltzmann"``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Annotated, Any, Literal

import gymnasium
import numpy as np
from pydantic import ConfigDict, Field
from pydantic.dataclasses import dataclass

from shared.algorithms.base import LearnerSpec, Params
from shared.bus.messages import TransitionBatch

STATE_FORMAT = "zenrl.module_rl/1"


@dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class ModuleRLConfig:
    """Settings shared by the three module-level learners."""

    gamma: Annotated[float, Field(ge=0, lt=1)] = 0.99
    """Discount factor (the paper: 0.99)."""
    temperature0: Annotated[float, Field(ge=0)] = 100.0
    """T0 of the Boltzmann rule; 0 is greedy from the start (the paper: 100, 50, 25, 0)."""
    temperature_decay: Annotated[float, Field(gt=0, le=1)] = 0.999
    """T(t + 1) = decay * T(t), per decision."""
    seed: int = 0
    """Unused by the maths (it is deterministic); kept so jobs can seed every learner alike."""


@dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class ADPConfig(ModuleRLConfig):
    """ADP: the estimated MDP solved to convergence after every step."""

    tolerance: Annotated[float, Field(gt=0)] = 1e-4
    """Value iteration stops when no value moves by more than this (costs are O(1..100))."""
    max_sweeps: Annotated[int, Field(gt=0)] = 10_000
    """A bound on value-iteration sweeps per step."""


@dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class ARTDPConfig(ModuleRLConfig):
    """ARTDP: one Bellman backup of the estimated MDP per step."""


@dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class RTQLConfig(ModuleRLConfig):
    """Real-time Q-learning; RTQL-1 is the default schedule, RTQL-2/3 set ``learning_rate``."""

    schedule: Literal["search_then_converge", "constant"] = "search_then_converge"
    """alpha = c / (n0 + n(s, a)) (RTQL-1) or a constant (RTQL-2: 0.1, RTQL-3: 0.25)."""
    learning_rate: Annotated[float, Field(gt=0, le=1)] = 0.25
    """The constant alpha, when ``schedule = "constant"``."""
    stc_c: Annotated[float, Field(gt=0)] = 50.0
    """c of the search-then-converge schedule (the paper: 50)."""
    stc_n0: Annotated[float, Field(gt=0)] = 100.0
    """n0 of the search-then-converge schedule (the paper: 100)."""


# -- the maths ---------------------------------------------------------------------------------

TERMINAL = -1  # next-state index of a transition that ended the trial (goal or jam)


@dataclasses.dataclass
class CostModel:
    """Counts n(s, a, s') and summed costs; s' = n_states stands for "the trial ended"."""

    counts: np.ndarray  # float64 [S, A, S + 1]
    cost_sum: np.ndarray  # float64 [S, A]

    @classmethod
    def empty(cls, n_states: int, n_actions: int) -> CostModel:
        return cls(np.zeros((n_states, n_actions, n_states + 1)), np.zeros((n_states, n_actions)))

    def add(self, s: int, a: int, cost: float, s_next: int) -> None:
        self.counts[s, a, s_next if s_next != TERMINAL else -1] += 1.0
        self.cost_sum[s, a] += cost

    def estimates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(P [S, A, S+1], mean cost [S, A], tried [S, A]); untried pairs have P = 0, cost 0."""
        n = self.counts.sum(axis=2)
        tried = n > 0
        safe = np.where(tried, n, 1.0)
        return self.counts / safe[..., None], self.cost_sum / safe, tried


Estimates = tuple[np.ndarray, np.ndarray, np.ndarray]


def q_from_values(model: CostModel | Estimates, values: np.ndarray, gamma: float) -> np.ndarray:
    """Q(s, a) = c(s, a) + gamma sum_s' p(s, a, s') V(s') (eq. 1); 0 where (s, a) is untried.

    ``model`` may be the model's :meth:`CostModel.estimates`, computed once for many sweeps."""
    p, cost, tried = model.estimates() if isinstance(model, CostModel) else model
    extended = np.append(values, 0.0)  # the terminal "state" costs nothing more
    return np.where(tried, cost + gamma * p @ extended, 0.0)


def state_values(q: np.ndarray, admissible: np.ndarray) -> np.ndarray:
    """V(s) = min over admissible a of Q(s, a); a state never seen admits all (V = min Q)."""
    masked = np.where(admissible, q, np.inf)
    values = masked.min(axis=1)
    return np.where(np.isfinite(values), values, q.min(axis=1))


def value_iteration(
    model: CostModel,
    admissible: np.ndarray,
    gamma: float,
    values: np.ndarray,
    tolerance: float = 1e-6,
    max_sweeps: int = 10_000,
) -> tuple[np.ndarray, int]:
    """Solve the estimated MDP from ``values``; the converged V and the sweeps it took."""
    estimates = model.estimates()
    for sweep in range(1, max_sweeps + 1):
        new = state_values(q_from_values(estimates, values, gamma), admissible)
        if np.max(np.abs(new - values)) <= tolerance:
            return new, sweep
        values = new
    return values, max_sweeps


def bellman_backup(
    model: CostModel, admissible: np.ndarray, gamma: float, values: np.ndarray, state: int
) -> np.ndarray:
    """ARTDP's step: V(state) <- min_a Q(state, a) under the model, every other V kept."""
    q = q_from_values(model, values, gamma)
    out = values.copy()
    out[state] = state_values(q[state : state + 1], admissible[state : state + 1])[0]
    return out


def rtql_update(
    q: np.ndarray,
    admissible: np.ndarray,
    s: int,
    a: int,
    cost: float,
    s_next: int,
    alpha: float,
    gamma: float,
) -> float:
    """Q(s, a) <- (1 - alpha) Q(s, a) + alpha (c + gamma min_a' Q(s', a')); the TD error."""
    target = cost
    if s_next != TERMINAL:
        target += gamma * float(
            state_values(q[s_next : s_next + 1], admissible[s_next : s_next + 1])[0]
        )
    error = target - float(q[s, a])
    q[s, a] += alpha * error
    return error


# -- the learner-facing shell ------------------------------------------------------------------


class ModuleLearner:
    """ADP, ARTDP or RTQL behind the learner interface; publishes Q as a ``q_table``."""

    def __init__(
        self,
        config: ADPConfig | ARTDPConfig | RTQLConfig,
        n_states: int,
        n_actions: int,
        state_index: Any,
        action_mask: Any,
        task_name: str,
    ) -> None:
        self.config, self.task_name = config, task_name
        self.name = {ADPConfig: "adp", ARTDPConfig: "artdp", RTQLConfig: "rtql"}[type(config)]
        self.n_states, self.n_actions = n_states, n_actions
        self.state_index, self.action_mask = state_index, action_mask
        self.model = CostModel.empty(n_states, n_actions)
        self.values = np.zeros(n_states)
        self.q = np.zeros((n_states, n_actions))
        self.visits = np.zeros((n_states, n_actions))
        self.admissible = np.ones((n_states, n_actions), bool)  # learnt as states are seen
        self.seen = np.zeros(n_states, bool)
        self.decisions = self.updates = 0
        self._pending: list[tuple[int, int, float, int]] = []

    # -- ingesting --------------------------------------------------------------------------
    @property
    def spec(self) -> LearnerSpec:
        return LearnerSpec(name=self.name, on_policy=False)

    def observe(self, batch: TransitionBatch) -> int:
        """Queue a checked batch of module-level transitions; ``ValueError`` (nothing kept) if
        its observations do not map to states of this table."""
        n = len(batch)
        action, reward = batch.action, batch.reward.astype(np.float64)
        obs, next_obs = batch.obs, batch.next_obs
        states = np.asarray(self.state_index(obs), np.int64)
        next_states = np.asarray(self.state_index(next_obs), np.int64)
        if np.any((states < 0) | (states >= self.n_states)) or np.any(
            (next_states < 0) | (next_states >= self.n_states)
        ):
            raise ValueError("batch obs do not map to states of this table")
        ended = batch.terminated
        for i in range(n):
            for state, row in ((states[i], obs[i]), (next_states[i], next_obs[i])):
                if not self.seen[state] and self.action_mask is not None:
                    self.admissible[state] = np.asarray(self.action_mask(row), bool)
                self.seen[state] = True
            s_next = TERMINAL if ended[i] else int(next_states[i])
            self._pending.append((int(states[i]), int(action[i]), -float(reward[i]), s_next))
        return n

    def ready(self) -> bool:
        return bool(self._pending)

    # -- updating ---------------------------------------------------------------------------
    def update(self) -> dict[str, float]:
        config, sweeps, errors = self.config, 0, []
        for s, a, cost, s_next in self._pending:
            self.visits[s, a] += 1
            self.decisions += 1
            if isinstance(config, RTQLConfig):
                alpha = (
                    config.learning_rate
                    if config.schedule == "constant"
                    else config.stc_c / (config.stc_n0 + self.visits[s, a])
                )
                errors.append(
                    abs(
                        rtql_update(
                            self.q, self.admissible, s, a, cost, s_next, alpha, config.gamma
                        )
                    )
                )
                continue
            self.model.add(s, a, cost, s_next)
            if isinstance(config, ADPConfig):
                self.values, used = value_iteration(
                    self.model,
                    self.admissible,
                    config.gamma,
                    self.values,
                    config.tolerance,
                    config.max_sweeps,
                )
                sweeps += used
            else:
                self.values = bellman_backup(
                    self.model, self.admissible, config.gamma, self.values, s
                )
        self._pending.clear()
        if not isinstance(config, RTQLConfig):
            self.q = q_from_values(self.model, self.values, config.gamma)
        self.updates += 1
        return {
            "charts/temperature": self.temperature,
            "charts/states_seen": float(self.seen.sum()),
            "charts/value_iteration_sweeps": float(sweeps),
            "losses/td_abs": float(np.mean(errors)) if errors else 0.0,
        }

    @property
    def temperature(self) -> float:
        return self.config.temperature0 * self.config.temperature_decay**self.decisions

    # -- serving ----------------------------------------------------------------------------
    def variables(self) -> tuple[Params, dict[str, Any]]:
        params: Params = {
            "rows": np.arange(self.n_states, dtype=np.int64),
            "values": self.q.astype(np.float32),
            "model/counts": self.model.counts.astype(np.float32),
            "model/cost_sum": self.model.cost_sum.astype(np.float32),
        }
        meta: dict[str, Any] = {
            "family": "q_table",
            "algorithm": self.name,
            "task": self.task_name,
            "n_states": self.n_states,
            "n_actions": self.n_actions,
            "init_seed": 0,
            "init_low": 0.0,
            "init_high": 0.0,
            "objective": "cost",
            "rule": "boltzmann",
            "temperature": self.temperature,
            "epsilon": 0.0,
            "decisions": self.decisions,
            "states_seen": int(self.seen.sum()),
        }
        return params, meta

    def greedy_action(self, state: int) -> int:
        allowed = np.flatnonzero(self.admissible[state])
        return int(allowed[np.argmin(self.q[state, allowed])])

    def delta(self) -> Params | None:
        return None  # the model-based table is re-solved whole each update

    # -- checkpointing ----------------------------------------------------------------------
    def save(self) -> dict[str, Any]:
        return {
            "format": STATE_FORMAT,
            "algorithm": self.name,
            "arrays": {
                k: getattr(self, k).copy() for k in ("values", "q", "visits", "admissible", "seen")
            },
            "counts": self.model.counts.copy(),
            "cost_sum": self.model.cost_sum.copy(),
            "decisions": self.decisions,
            "updates": self.updates,
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        if state.get("format") != STATE_FORMAT or state.get("algorithm") != self.name:
            raise ValueError(f"not a {self.name} state: {state.get('format')!r}")
        for key, value in state["arrays"].items():
            setattr(self, key, np.array(value))
        self.model = CostModel(np.array(state["counts"]), np.array(state["cost_sum"]))
        self.decisions, self.updates = int(state["decisions"]), int(state["updates"])
        self._pending.clear()


def build_module_learner(
    config: Any, obs_space: gymnasium.Space, action_space: gymnasium.Space, context: Any
) -> ModuleLearner:
    task = context.task
    if task.discrete_state is None or not isinstance(action_space, gymnasium.spaces.Discrete):
        raise ValueError(
            f"module learners need a discrete state and Discrete actions; "
            f"task {task.name!r} has neither"
        )
    return ModuleLearner(
        config,
        task.discrete_state.n_states,
        int(action_space.n),
        task.discrete_state.index,
        task.action_mask,
        task.name,
    )
