"""Replay Q-learning with an MLP Q-function (DQN, Mnih et al. 2015) and a teacher's lessons.

The neural sibling of :mod:`shared.algorithms.replay_q`. Read top to bottom: the
config; the maths (:func:`td_target`, :func:`td_loss`, :func:`gradient_step`); the replay
memory; then :class:`NeuralQ`, the learner-facing shell.

- **Input.** The net sees ``obs[obs_start:obs_stop] * obs_scale``: a *fixed* scaling, not running
  statistics, so that a transition replayed late means what it meant when stored, and actors
  need nothing but the published meta to compute the same input. (The sonar task's default
  slice, ranges and goal offset in metres, is already of order one.)
- **Rewards** are multiplied by ``reward_scale`` before learning (0.01: a +-200 outcome becomes
  +-2), so the net's outputs and the Huber threshold live near unit scale. The published policy
  divides back, so Q values and the sigmoid rule's ``temperature`` are in the env's units.
- **Replay.** Own transitions go into a uniform ring buffer of ``buffer_capacity``. The
  teacher's lessons live in a separate pool that is never evicted. With ``lesson_fraction``
  None a minibatch samples uniformly over both together (the lessons act as a protected region
  of the buffer); with a number, that share of every minibatch comes from the lessons.
- **Learning.** After each finished episode, ``gradient_steps`` Adam steps on the Huber TD loss;
  the target net is a copy of the online net taken every ``target_update_every`` steps, and by
  default (``double_q``) values the action the online net picks (double DQN).
  Terminated steps do not bootstrap; truncated ones (time limit) do.
- **Exploration** is ReplayQ's: a random move with probability epsilon (decaying per finished
  training episode), otherwise the sigmoid rule; it travels in the weights' meta.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping, Sequence
from typing import Annotated, Any

import gymnasium
import numpy as np
import torch
from pydantic import ConfigDict, Field, model_validator
from pydantic.dataclasses import dataclass
from torch import nn

from shared.algorithms.base import LearnerSpec, Params
from shared.algorithms.dqn_math import Minibatch, td_loss
from shared.algorithms.feed import EpisodeReturns
from shared.algorithms.nets import orthogonal_mlp
from shared.algorithms.replay_buffer import COLUMNS, ReplayBuffer, Transitions, sample_indices
from shared.bus.messages import TransitionBatch
from shared.lessons import Episode, record_lessons

STATE_FORMAT = "zenrl.neural_q/1"


@dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class NeuralQConfig:
    """Neural replay Q-learning settings; the ``[algorithm.config]`` TOML table."""

    learning_rate: Annotated[float, Field(gt=0)] = 1e-3
    """Adam step size."""
    gamma: Annotated[float, Field(ge=0, lt=1)] = 0.9
    """Discount factor (as replay_q)."""
    hidden_sizes: tuple[Annotated[int, Field(gt=0)], ...] = (64, 64)
    """Hidden layer widths of the Q MLP (ReLU)."""
    obs_start: Annotated[int, Field(ge=0)] = 9
    """First observation index the net sees (sonar: 9 skips the 9 discrete bins)."""
    obs_stop: Annotated[int, Field(gt=0)] | None = None
    """One past the last observation index the net sees; None: to the end."""
    obs_scale: Annotated[float, Field(gt=0)] = 1.0
    """Fixed input scaling: the net sees obs[obs_start:obs_stop] * obs_scale."""
    reward_scale: Annotated[float, Field(gt=0)] = 0.01
    """Rewards are learned times this (0.01: +-200 becomes +-2); published Q is divided back."""
    huber_delta: Annotated[float, Field(gt=0)] = 1.0
    """Huber loss threshold, in scaled reward units."""
    double_q: bool = True
    """Double DQN: the online net picks the next action, the target net values it."""
    max_grad_norm: Annotated[float, Field(gt=0)] | None = 10.0
    """Clip the gradient's global norm to this; None: no clipping."""
    buffer_capacity: Annotated[int, Field(gt=0)] = 50_000
    """Own transitions kept (oldest evicted first); lessons are kept apart and never evicted."""
    batch_size: Annotated[int, Field(gt=0)] = 64
    """Transitions per gradient step."""
    learning_starts: Annotated[int, Field(ge=1)] = 200
    """No gradient steps until own transitions plus lessons number at least this."""
    gradient_steps: Annotated[int, Field(ge=0)] = 20
    """Gradient steps per finished episode."""
    target_update_every: Annotated[int, Field(gt=0)] = 200
    """Gradient steps between copies of the online net into the target net."""
    lesson_fraction: Annotated[float, Field(ge=0, le=1)] | None = None
    """Share of each minibatch drawn from the lessons; None: uniform over lessons and own data."""
    epsilon_start: Annotated[float, Field(ge=0, le=1)] = 0.3
    """Random-move probability at the first training episode."""
    epsilon_end: Annotated[float, Field(ge=0, le=1)] = 0.02
    """Floor of the random-move probability."""
    epsilon_decay: Annotated[float, Field(gt=0, le=1)] = 0.98
    """Per finished training episode: epsilon <- max(end, epsilon * decay)."""
    temperature: Annotated[float, Field(gt=0)] = 5.0
    """Scale of the sigmoid action rule, in unscaled reward units (as replay_q)."""
    lessons: Annotated[int, Field(ge=0)] = 0
    """Teacher runs recorded into the lesson pool; 0 is RL alone."""
    lesson_pretrain_steps: Annotated[int, Field(ge=0)] = 500
    """Gradient steps on the lessons alone before the first episode (only with lessons)."""
    teacher: str | None = None
    """The controller that teaches; None takes the task's teacher."""
    episodes_per_update: Annotated[int, Field(gt=0)] = 1
    """Finished episodes per update (and so per published weights version)."""
    seed: Annotated[int, Field(ge=0)] = 0
    """Seeds the network initialisation (torch) and minibatch sampling (numpy)."""

    @model_validator(mode="after")
    def _check(self) -> NeuralQConfig:
        if self.obs_stop is not None and self.obs_stop <= self.obs_start:
            raise ValueError(f"obs_stop ({self.obs_stop}) must exceed obs_start ({self.obs_start})")
        return self


# -- the maths ---------------------------------------------------------------------------------


def gradient_step(
    q_net: nn.Module,
    target_net: nn.Module,
    optimizer: torch.optim.Optimizer,
    mb: Minibatch,
    config: NeuralQConfig,
) -> tuple[float, float, float]:
    """One Adam step on :func:`td_loss`; ``(loss, mean |TD error|, mean Q)``, scaled units."""
    loss, td_error, q = td_loss(
        q_net, target_net, mb, config.gamma, config.huber_delta, config.double_q
    )
    optimizer.zero_grad()
    loss.backward()
    if config.max_grad_norm is not None:
        nn.utils.clip_grad_norm_(q_net.parameters(), config.max_grad_norm)
    optimizer.step()
    return float(loss.detach()), float(td_error.abs().mean()), float(q.mean())


def epsilon_after(config: NeuralQConfig, episodes_trained: int) -> float:
    return max(config.epsilon_end, config.epsilon_start * config.epsilon_decay**episodes_trained)


# -- the learner-facing shell ------------------------------------------------------------------

_STATE_FIELDS = ("hidden_sizes", "obs_start", "obs_stop", "buffer_capacity")


class NeuralQ:
    """Stores transitions, learns an MLP Q-function by replay, serves it as ``mlp_q`` weights."""

    name = "neural_q"

    def __init__(
        self,
        config: NeuralQConfig,
        obs_dim: int,
        n_actions: int,
        task_name: str,
        lessons: Sequence[Episode] = (),
    ) -> None:
        stop = obs_dim if config.obs_stop is None else config.obs_stop
        if not config.obs_start < stop <= obs_dim:
            raise ValueError(
                f"neural_q: obs slice [{config.obs_start}:{config.obs_stop}] is "
                f"empty or outside an observation of {obs_dim}"
            )
        self.config, self.task_name = config, task_name
        self.obs_dim, self.n_actions = obs_dim, n_actions
        self.obs_slice = slice(config.obs_start, stop)
        self.input_dim = stop - config.obs_start
        self._generator = torch.Generator().manual_seed(config.seed)
        self._np_rng = np.random.default_rng(config.seed)
        sizes = [self.input_dim, *config.hidden_sizes, n_actions]
        self.q_net = orthogonal_mlp(sizes, "relu", 1.0, self._generator)
        self.target_net = copy.deepcopy(self.q_net).requires_grad_(False)
        # The fused kernel: a third of a small net's step time goes to Adam's per-tensor loop.
        self.optimizer = torch.optim.Adam(
            self.q_net.parameters(), lr=config.learning_rate, fused=True
        )
        self.buffer = ReplayBuffer(config.buffer_capacity, self.input_dim)
        parts = [self._rows(e.obs, e.action, e.reward, e.next_obs, e.terminated) for e in lessons]
        self.lessons = Transitions.concat(parts) if parts else Transitions.empty(0, self.input_dim)
        if np.any((self.lessons.action < 0) | (self.lessons.action >= n_actions)):
            raise ValueError(f"neural_q: a lesson's action is outside [0, {n_actions})")
        self.updates = self.episodes_trained = self.total_gradient_steps = 0
        self.pending_episodes = 0  # finished since the last update
        self._returns = EpisodeReturns()  # the training episodes' returns, for the metrics
        self._finished: list[list[float]] = []
        self.pretrain_loss = self._train(
            config.lesson_pretrain_steps if len(self.lessons) else 0, lessons_only=True
        )[0]

    def _rows(
        self, obs: Any, action: Any, reward: Any, next_obs: Any, terminated: Any
    ) -> Transitions:
        n = len(reward)

        def net_part(x: Any) -> np.ndarray:
            return np.asarray(x, np.float32).reshape(n, self.obs_dim)[:, self.obs_slice].copy()

        return Transitions(
            net_part(obs),
            np.asarray(action, np.int64),
            np.asarray(reward, np.float32),
            net_part(next_obs),
            np.asarray(terminated, bool),
        )

    # -- ingesting --------------------------------------------------------------------------
    @property
    def spec(self) -> LearnerSpec:
        # Transitions as they come (into the replay buffer at once); learning happens per
        # finished episode, whose return is a metric.
        return LearnerSpec(name=self.name, on_policy=False)

    def observe(self, batch: TransitionBatch) -> int:
        """Store one checked batch (:class:`~shared.algorithms.feed.BatchCheck`); its rows."""
        n = len(batch)
        if n == 0:
            return 0
        self.buffer.add(
            self._rows(batch.obs, batch.action, batch.reward, batch.next_obs, batch.terminated)
        )
        self.pending_episodes += int(np.count_nonzero(batch.terminated | batch.truncated))
        self._finished.extend([ret, float(length)] for ret, length in self._returns.add(batch))
        return n

    def ready(self) -> bool:
        return self.pending_episodes >= self.config.episodes_per_update

    # -- updating ---------------------------------------------------------------------------
    def _minibatch(self, own: np.ndarray, lesson: np.ndarray) -> Minibatch:
        rows = Transitions.concat([self.buffer.data.take(own), self.lessons.take(lesson)])
        scale = np.float32(self.config.obs_scale)
        return Minibatch(
            obs=torch.from_numpy(rows.obs * scale),
            action=torch.from_numpy(rows.action),
            reward=torch.from_numpy(rows.reward * np.float32(self.config.reward_scale)),
            next_obs=torch.from_numpy(rows.next_obs * scale),
            terminated=torch.from_numpy(rows.terminated),
        )

    def _train(self, steps: int, lessons_only: bool = False) -> tuple[float, float, float]:
        """``steps`` gradient steps; mean (loss, |TD error|, Q) in scaled units, 0 if none."""
        config = self.config
        n_own = 0 if lessons_only else len(self.buffer)
        if n_own + len(self.lessons) < (1 if lessons_only else config.learning_starts):
            return 0.0, 0.0, 0.0
        totals = np.zeros(3)
        for _ in range(steps):
            own, lesson = sample_indices(
                self._np_rng, n_own, len(self.lessons), config.batch_size, config.lesson_fraction
            )
            totals += gradient_step(
                self.q_net, self.target_net, self.optimizer, self._minibatch(own, lesson), config
            )
            self.total_gradient_steps += 1
            if self.total_gradient_steps % config.target_update_every == 0:
                self.target_net.load_state_dict(self.q_net.state_dict())
        loss, td_abs, q_mean = totals / max(steps, 1)
        return float(loss), float(td_abs), float(q_mean)

    def update(self) -> dict[str, float]:
        """``gradient_steps`` per episode finished since the last update; epsilon decays."""
        episodes, self.pending_episodes = self.pending_episodes, 0
        steps_before = self.total_gradient_steps
        loss, td_abs, q_mean = self._train(self.config.gradient_steps * episodes)
        self.episodes_trained += episodes
        self.updates += 1
        finished, self._finished = self._finished, []
        unscale = 1.0 / self.config.reward_scale
        return {
            "losses/td": loss,
            "losses/td_abs": td_abs * unscale,
            "charts/q_mean": q_mean * unscale,
            "charts/train_return": float(np.mean([f[0] for f in finished])) if finished else 0.0,
            "charts/train_length": float(np.mean([f[1] for f in finished])) if finished else 0.0,
            "charts/epsilon": self.epsilon,
            "charts/gradient_steps": float(self.total_gradient_steps - steps_before),
            "charts/gradient_steps_total": float(self.total_gradient_steps),
            "charts/buffer_size": float(len(self.buffer)),
            "charts/lesson_transitions": float(len(self.lessons)),
        }

    @property
    def epsilon(self) -> float:
        return epsilon_after(self.config, self.episodes_trained)

    # -- serving ----------------------------------------------------------------------------
    def variables(self) -> tuple[Params, dict[str, Any]]:
        """The online net as ``(params, meta)`` for :class:`shared.policies.mlp_q.MlpQPolicy`."""
        params: dict[str, np.ndarray] = {}
        linears = [m for m in self.q_net if isinstance(m, nn.Linear)]
        for i, linear in enumerate(linears):
            params[f"q/w{i}"] = linear.weight.detach().numpy().T.astype(np.float32)
            params[f"q/b{i}"] = linear.bias.detach().numpy().astype(np.float32)
        meta = {
            "family": "mlp_q",
            "algorithm": self.name,
            "task": self.task_name,
            "obs_dim": self.obs_dim,
            "obs_start": self.obs_slice.start,
            "obs_stop": self.obs_slice.stop,
            "hidden_sizes": list(self.config.hidden_sizes),
            "activation": "relu",
            "n_actions": self.n_actions,
            "obs_scale": float(self.config.obs_scale),
            "reward_scale": float(self.config.reward_scale),
            "epsilon": self.epsilon,
            "temperature": float(self.config.temperature),
            "episodes_trained": self.episodes_trained,
            "updates": self.updates,
        }
        return params, meta

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """Torch forward pass, in reward units: [batch, n_actions] for obs [batch, obs_dim]."""
        x = np.asarray(obs, np.float32).reshape(-1, self.obs_dim)[:, self.obs_slice]
        with torch.no_grad():
            q = self.q_net(torch.from_numpy(x * np.float32(self.config.obs_scale)))
        return q.numpy().astype(np.float64) / self.config.reward_scale

    def greedy_action(self, obs: np.ndarray) -> int:
        return int(np.argmax(self.q_values(obs)[0]))

    def delta(self) -> Params | None:
        return None  # the net goes out whole

    # -- checkpointing ----------------------------------------------------------------------
    def save(self) -> dict[str, Any]:
        """Nets, optimizer, rng states, replay memory and counters; tensors and plain values
        only, so it round-trips through ``torch.save`` / ``torch.load(weights_only=True)``."""
        size, data = self.buffer.size, self.buffer.data
        buffer = {k: torch.from_numpy(getattr(data, k)[:size].copy()) for k in COLUMNS}
        return {
            "format": STATE_FORMAT,
            "config": _config_dict(self.config),
            "shape": {"obs_dim": self.obs_dim, "n_actions": self.n_actions},
            "q_net": copy.deepcopy(self.q_net.state_dict()),
            "target_net": copy.deepcopy(self.target_net.state_dict()),
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "buffer": buffer,
            "buffer_pos": self.buffer.pos,
            "lessons": {k: torch.from_numpy(getattr(self.lessons, k).copy()) for k in COLUMNS},
            "updates": self.updates,
            "episodes_trained": self.episodes_trained,
            "total_gradient_steps": self.total_gradient_steps,
            "pending_episodes": self.pending_episodes,
            "torch_rng": self._generator.get_state(),
            "numpy_rng": copy.deepcopy(self._np_rng.bit_generator.state),
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        """Load a :meth:`save` snapshot; running episode returns (metrics only) are dropped."""
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"not a neural Q state: format {state.get('format')!r}")
        saved, ours = state["config"], _config_dict(self.config)
        for name in _STATE_FIELDS:
            if saved.get(name) != ours[name]:
                raise ValueError(
                    f"state has {name}={saved.get(name)!r}, this learner {ours[name]!r}"
                )
        if state["shape"] != {"obs_dim": self.obs_dim, "n_actions": self.n_actions}:
            raise ValueError(
                f"state is for {state['shape']}, this learner has obs_dim "
                f"{self.obs_dim}, n_actions {self.n_actions}"
            )
        self.q_net.load_state_dict(state["q_net"])
        self.target_net.load_state_dict(state["target_net"])
        self.optimizer.load_state_dict(state["optimizer"])
        size = int(state["buffer"]["reward"].shape[0])
        for k in COLUMNS:
            getattr(self.buffer.data, k)[:size] = state["buffer"][k].numpy()
        self.buffer.size, self.buffer.pos = size, int(state["buffer_pos"])
        self.lessons = Transitions(*(state["lessons"][k].numpy().copy() for k in COLUMNS))
        self.updates = int(state["updates"])
        self.episodes_trained = int(state["episodes_trained"])
        self.total_gradient_steps = int(state["total_gradient_steps"])
        self.pending_episodes = int(state["pending_episodes"])
        self._generator.set_state(state["torch_rng"])
        self._np_rng.bit_generator.state = copy.deepcopy(state["numpy_rng"])
        self._returns.clear()
        self._finished.clear()


def _config_dict(config: NeuralQConfig) -> dict[str, Any]:
    out = dataclasses.asdict(config)
    out["hidden_sizes"] = list(config.hidden_sizes)
    return out


def build_neural_q(
    config: NeuralQConfig, obs_space: gymnasium.Space, action_space: gymnasium.Space, context: Any
) -> NeuralQ:
    """The registry's factory: a Box observation, Discrete actions, the teacher's lessons."""
    if not isinstance(obs_space, gymnasium.spaces.Box):
        raise ValueError(f"neural_q needs a Box observation space, got {obs_space}")
    if not isinstance(action_space, gymnasium.spaces.Discrete) or int(action_space.start) != 0:
        raise ValueError(f"neural_q needs Discrete actions starting at 0, got {action_space}")
    task = context.task
    lessons: list[Episode] = []
    if config.lessons:
        lessons = record_lessons(
            task, context.task_args, config.lessons, context.seed, config.teacher
        )
    return NeuralQ(config, int(np.prod(obs_space.shape)), int(action_space.n), task.name, lessons)
