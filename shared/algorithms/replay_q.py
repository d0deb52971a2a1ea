"""Tabular Q-learning with experience replay and a teacher's lessons (Lin 1992; Vikram's thesis).

Read top to bottom: the config; the update maths (:func:`q_update`, eq. 11 of the thesis, and
:func:`replay_backward`, Lin's backward replay); then :class:`ReplayQ`, the learner-facing shell.

Experience arrives as whole episodes, which the host assembles from the transition batches
(an actor may split one over several; :class:`shared.algorithms.feed.EpisodeAssembler`). After
each finished episode the learner updates along it backward in time (so a goal reward reaches
the start in one pass), keeps it in a replay memory of recent episodes, and replays that memory
- the teacher's lessons included - ``replay_passes`` times. Before any learning the lessons are
replayed ``lesson_replays`` times: the thesis's "replayed offline multiple times to update the
agent's Q estimate".

Terminated steps do not bootstrap; truncated ones (time limit) do. The table starts uniformly
random in [-1, 1] as in the thesis and is published as a snapshot plus per-version deltas
(:mod:`shared.policies.q_table`); exploration (a decaying random-move probability, then the
sigmoid rule) travels in the weights' meta so every actor explores alike.
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Mapping, Sequence
from typing import Annotated, Any

import gymnasium
import numpy as np
from pydantic import ConfigDict, Field
from pydantic.dataclasses import dataclass

from shared.algorithms.base import LearnerSpec, Params
from shared.bus.messages import TransitionBatch
from shared.lessons import Episode, record_lessons
from shared.policies.q_table import SparseQTable, StateIndex

STATE_FORMAT = "zenrl.replay_q/1"


@dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class ReplayQConfig:
    """Replay Q-learning settings; the ``[algorithm.config]`` TOML table."""

    learning_rate: Annotated[float, Field(gt=0, le=1)] = 0.5
    """mu of eq. 11: Q <- Q + mu (r + gamma max Q' - Q)."""
    gamma: Annotated[float, Field(ge=0, lt=1)] = 0.9
    """Discount factor (the thesis does not give its value)."""
    init_low: float = -1.0
    """Lower end of the uniform initial Q values (the thesis: -1)."""
    init_high: float = 1.0
    """Upper end of the uniform initial Q values (the thesis: +1)."""
    epsilon_start: Annotated[float, Field(ge=0, le=1)] = 0.3
    """Random-move probability at the first training episode."""
    epsilon_end: Annotated[float, Field(ge=0, le=1)] = 0.02
    """Floor of the random-move probability."""
    epsilon_decay: Annotated[float, Field(gt=0, le=1)] = 0.98
    """Per finished training episode: epsilon <- max(end, epsilon * decay)."""
    temperature: Annotated[float, Field(gt=0)] = 5.0
    """Scale of the sigmoid action rule (see shared.policies.q_table.sigmoid_action_probs)."""
    memory_episodes: Annotated[int, Field(ge=0)] = 20
    """Recent own episodes kept in the replay memory."""
    replay_passes: Annotated[int, Field(ge=0)] = 1
    """Backward passes over the whole memory (lessons included) after each finished episode."""
    lessons: Annotated[int, Field(ge=0)] = 0
    """Teacher runs recorded and replayed before learning; 0 is RL alone."""
    lesson_replays: Annotated[int, Field(ge=0)] = 10
    """Backward replays of the lessons before the first episode."""
    teacher: str | None = None
    """The controller that teaches; None takes the task's teacher."""
    episodes_per_update: Annotated[int, Field(gt=0)] = 1
    """Finished episodes per update (and so per published weights version)."""
    seed: int = 0
    """Seeds the initial table (and, through the job, the lessons)."""


# -- the maths ---------------------------------------------------------------------------------


def q_update(
    table: SparseQTable,
    state: int,
    action: int,
    reward: float,
    next_state: int,
    terminated: bool,
    learning_rate: float,
    gamma: float,
) -> float:
    """Eq. 11; returns the TD error. A terminated step has no successor value."""
    target = reward if terminated else reward + gamma * table.max_value(next_state)
    current = float(table.row(state)[action])
    td_error = target - current
    table.set(state, action, current + learning_rate * td_error)
    return td_error


@dataclasses.dataclass(frozen=True)
class StateEpisode:
    """An episode in table terms: state numbers instead of observations."""

    state: np.ndarray  # int64 [n]
    action: np.ndarray  # int64 [n]
    reward: np.ndarray  # float64 [n]
    next_state: np.ndarray  # int64 [n]
    terminated: np.ndarray  # bool [n]

    def __len__(self) -> int:
        return int(self.state.shape[0])


def replay_backward(
    table: SparseQTable, episode: StateEpisode, learning_rate: float, gamma: float
) -> float:
    """One pass over ``episode`` from its last step to its first; mean |TD error|."""
    total = 0.0
    for i in range(len(episode) - 1, -1, -1):
        total += abs(
            q_update(
                table,
                int(episode.state[i]),
                int(episode.action[i]),
                float(episode.reward[i]),
                int(episode.next_state[i]),
                bool(episode.terminated[i]),
                learning_rate,
                gamma,
            )
        )
    return total / max(len(episode), 1)


def epsilon_after(config: ReplayQConfig, episodes_trained: int) -> float:
    return max(config.epsilon_end, config.epsilon_start * config.epsilon_decay**episodes_trained)


# -- the learner-facing shell ------------------------------------------------------------------


class ReplayQ:
    """Regroups transitions into episodes, learns by replay, serves the table in deltas."""

    name = "replay_q"

    def __init__(
        self,
        config: ReplayQConfig,
        n_states: int,
        n_actions: int,
        state_index: StateIndex,
        task_name: str,
        lessons: Sequence[Episode] = (),
    ) -> None:
        self.config, self.task_name = config, task_name
        self.state_index = state_index
        self.n_actions = n_actions
        self.table = SparseQTable(
            n_states, n_actions, config.seed, config.init_low, config.init_high
        )
        self.lessons = [
            self._to_states(e.obs, e.action, e.reward, e.next_obs, e.terminated) for e in lessons
        ]
        self.memory: collections.deque[StateEpisode] = collections.deque(
            maxlen=config.memory_episodes
        )
        self.updates = self.episodes_trained = 0
        self._complete: list[StateEpisode] = []
        for _ in range(config.lesson_replays):
            for lesson in self.lessons:
                replay_backward(self.table, lesson, config.learning_rate, config.gamma)

    def _to_states(
        self, obs: Any, action: Any, reward: Any, next_obs: Any, terminated: Any
    ) -> StateEpisode:
        return StateEpisode(
            state=np.asarray(self.state_index(np.asarray(obs)), np.int64),
            action=np.asarray(action, np.int64),
            reward=np.asarray(reward, np.float64),
            next_state=np.asarray(self.state_index(np.asarray(next_obs)), np.int64),
            terminated=np.asarray(terminated, bool),
        )

    # -- ingesting --------------------------------------------------------------------------
    @property
    def spec(self) -> LearnerSpec:
        # Whole episodes (Lin's backward replay needs them); the table goes out in deltas.
        return LearnerSpec(name=self.name, on_policy=False, data_kind="episodes", deltas=True)

    def observe(self, batch: TransitionBatch) -> int:
        """Take one whole, checked episode (the host assembles it); ``ValueError`` (nothing
        kept) if its observations do not map to states of this table."""
        n = len(batch)
        if n == 0:
            return 0
        episode = self._to_states(
            batch.obs, batch.action, batch.reward, batch.next_obs, batch.terminated
        )
        n_states = self.table.n_states
        for name, states in (("obs", episode.state), ("next_obs", episode.next_state)):
            if states.shape != (n,) or np.any((states < 0) | (states >= n_states)):
                raise ValueError(f"batch {name} do not map to states of this table")
        self._complete.append(episode)
        return n

    def ready(self) -> bool:
        return len(self._complete) >= self.config.episodes_per_update

    # -- updating ---------------------------------------------------------------------------
    def update(self) -> dict[str, float]:
        config = self.config
        td_new, returns, lengths = [], [], []
        for episode in self._complete:
            td_new.append(replay_backward(self.table, episode, config.learning_rate, config.gamma))
            returns.append(float(episode.reward.sum()))
            lengths.append(len(episode))
            if config.memory_episodes:
                self.memory.append(episode)
            self.episodes_trained += 1
        self._complete.clear()
        td_replay = []
        for _ in range(config.replay_passes):
            for episode in (*self.memory, *self.lessons):
                td_replay.append(
                    replay_backward(self.table, episode, config.learning_rate, config.gamma)
                )
        self.updates += 1
        return {
            "losses/td_abs_new": float(np.mean(td_new)) if td_new else 0.0,
            "losses/td_abs_replay": float(np.mean(td_replay)) if td_replay else 0.0,
            "charts/train_return": float(np.mean(returns)) if returns else 0.0,
            "charts/train_length": float(np.mean(lengths)) if lengths else 0.0,
            "charts/epsilon": self.epsilon,
            "charts/memory_episodes": float(len(self.memory)),
            "charts/table_rows_written": float(len(self.table.written)),
            "charts/delta_rows": float(len(self.table.changed)),
        }

    @property
    def epsilon(self) -> float:
        return epsilon_after(self.config, self.episodes_trained)

    # -- serving ----------------------------------------------------------------------------
    def variables(self) -> tuple[Params, dict[str, Any]]:
        meta = {
            "family": "q_table",
            "algorithm": self.name,
            "task": self.task_name,
            "n_states": self.table.n_states,
            "n_actions": self.n_actions,
            "init_seed": self.table.init_seed,
            "init_low": self.table.init_low,
            "init_high": self.table.init_high,
            "epsilon": self.epsilon,
            "temperature": self.config.temperature,
            "episodes_trained": self.episodes_trained,
        }
        return self.table.snapshot(), meta

    def delta(self) -> Params | None:
        """The rows written since the last call: what the next pushed version changes."""
        delta = self.table.delta()
        self.table.mark_published()
        return delta

    def greedy_action(self, obs: np.ndarray) -> int:
        state = int(np.asarray(self.state_index(np.asarray(obs)[None]))[0])
        return int(np.argmax(self.table.row(state)))

    # -- checkpointing ----------------------------------------------------------------------
    def save(self) -> dict[str, Any]:
        return {
            "format": STATE_FORMAT,
            "config": dataclasses.asdict(self.config),
            "table": self.table.snapshot(),
            "memory": [dataclasses.asdict(e) for e in self.memory],
            "lessons": [dataclasses.asdict(e) for e in self.lessons],
            "updates": self.updates,
            "episodes_trained": self.episodes_trained,
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"not a replay Q state: format {state.get('format')!r}")
        if state["config"].get("seed") != self.config.seed:
            raise ValueError("state was made with another init seed")
        self.table.load(state["table"])
        self.memory.clear()
        self.memory.extend(StateEpisode(**e) for e in state["memory"])
        self.lessons = [StateEpisode(**e) for e in state["lessons"]]
        self.updates = int(state["updates"])
        self.episodes_trained = int(state["episodes_trained"])
        self._complete.clear()


def build_replay_q(
    config: ReplayQConfig, obs_space: gymnasium.Space, action_space: gymnasium.Space, context: Any
) -> ReplayQ:
    """The registry's factory: the task's discrete state, and its teacher's lessons if asked."""
    task = context.task
    if task.discrete_state is None:
        raise ValueError(f"replay_q needs a task with a discrete state; {task.name!r} has none")
    if not isinstance(action_space, gymnasium.spaces.Discrete):
        raise ValueError(f"replay_q needs Discrete actions, got {action_space}")
    lessons: list[Episode] = []
    if config.lessons:
        lessons = record_lessons(
            task, context.task_args, config.lessons, context.seed, config.teacher
        )
    return ReplayQ(
        config,
        task.discrete_state.n_states,
        int(action_space.n),
        task.discrete_state.index,
        task.name,
        lessons,
    )
