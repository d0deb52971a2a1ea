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
from collections.abc import Sequence
from typing import Annotated, Any

import gymnasium
import numpy as np
import torch
import torch.nn.functional as F
from pydantic import ConfigDict, Field, model_validator
from pydantic.dataclasses import dataclass
from torch import nn

from shared.algorithms.ppo import orthogonal_mlp
from shared.lessons import Episode, record_lessons

STATE_FORMAT = "zenrl.neural_q/1"
MAX_PARTIAL_EPISODES = 1024  # unfinished episodes whose return is being summed (for metrics)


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


def td_target(
    reward: torch.Tensor, next_q_target: torch.Tensor, terminated: torch.Tensor, gamma: float,
    next_q_online: torch.Tensor | None = None,
) -> torch.Tensor:  # fmt: skip
    """``r + gamma Q_target(s', a*)``, just ``r`` where terminated (a truncated step bootstraps).

    ``a* = argmax Q_target(s', .)`` (DQN), or ``argmax Q_online(s', .)`` when ``next_q_online``
    is given (double DQN, van Hasselt et al. 2016, eq. 4).
    """
    if next_q_online is None:
        next_value = next_q_target.max(dim=-1).values
    else:
        best = next_q_online.argmax(dim=-1, keepdim=True)
        next_value = next_q_target.gather(-1, best).squeeze(-1)
    return reward + torch.where(terminated, torch.zeros_like(next_value), gamma * next_value)


@dataclasses.dataclass(frozen=True)
class Minibatch:
    """The tensors one gradient step sees: net inputs and *scaled* rewards."""

    obs: torch.Tensor  # float32 [b, d]
    action: torch.Tensor  # int64 [b]
    reward: torch.Tensor  # float32 [b]
    next_obs: torch.Tensor  # float32 [b, d]
    terminated: torch.Tensor  # bool [b]


def td_loss(
    q_net: nn.Module, target_net: nn.Module, mb: Minibatch, gamma: float, huber_delta: float,
    double_q: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """Mean Huber loss of ``Q(s, a)`` against :func:`td_target`; also the TD errors and Q(s, a)."""
    q = q_net(mb.obs).gather(1, mb.action[:, None]).squeeze(1)
    with torch.no_grad():
        next_online = q_net(mb.next_obs) if double_q else None
        target = td_target(mb.reward, target_net(mb.next_obs), mb.terminated, gamma, next_online)
    loss = F.huber_loss(q, target, delta=huber_delta)
    return loss, (target - q).detach(), q.detach()


def gradient_step(
    q_net: nn.Module, target_net: nn.Module, optimizer: torch.optim.Optimizer, mb: Minibatch,
    config: NeuralQConfig,
) -> tuple[float, float, float]:  # fmt: skip
    """One Adam step on :func:`td_loss`; ``(loss, mean |TD error|, mean Q)``, scaled units."""
    loss, td_error, q = td_loss(q_net, target_net, mb, config.gamma, config.huber_delta,
                                config.double_q)  # fmt: skip
    optimizer.zero_grad()
    loss.backward()
    if config.max_grad_norm is not None:
        nn.utils.clip_grad_norm_(q_net.parameters(), config.max_grad_norm)
    optimizer.step()
    return float(loss.detach()), float(td_error.abs().mean()), float(q.mean())


def epsilon_after(config: NeuralQConfig, episodes_trained: int) -> float:
    return max(config.epsilon_end, config.epsilon_start * config.epsilon_decay**episodes_trained)


# -- replay memory -----------------------------------------------------------------------------

_COLUMNS = ("obs", "action", "reward", "next_obs", "terminated")


@dataclasses.dataclass(frozen=True)
class Transitions:
    """Transitions as the net sees them: the observation slice (unscaled), unscaled rewards."""

    obs: np.ndarray  # float32 [n, d]
    action: np.ndarray  # int64 [n]
    reward: np.ndarray  # float32 [n]
    next_obs: np.ndarray  # float32 [n, d]
    terminated: np.ndarray  # bool [n]

    def __len__(self) -> int:
        return int(self.reward.shape[0])

    @classmethod
    def empty(cls, n: int, obs_dim: int) -> Transitions:
        return cls(np.zeros((n, obs_dim), np.float32), np.zeros(n, np.int64),
                   np.zeros(n, np.float32), np.zeros((n, obs_dim), np.float32),
                   np.zeros(n, bool))  # fmt: skip

    def take(self, idx: np.ndarray) -> Transitions:
        return Transitions(*(getattr(self, k)[idx] for k in _COLUMNS))

    @staticmethod
    def concat(parts: Sequence[Transitions]) -> Transitions:
        return Transitions(*(np.concatenate([getattr(p, k) for p in parts]) for k in _COLUMNS))


class ReplayBuffer:
    """A ring of ``capacity`` transitions, the oldest overwritten first; sampled uniformly."""

    def __init__(self, capacity: int, obs_dim: int) -> None:
        self.capacity = capacity
        self.data = Transitions.empty(capacity, obs_dim)
        self.size = self.pos = 0

    def __len__(self) -> int:
        return self.size

    def add(self, rows: Transitions) -> None:
        n = len(rows)
        if n > self.capacity:  # only the newest rows would survive anyway
            rows, n = rows.take(np.arange(n - self.capacity, n)), self.capacity
        idx = (self.pos + np.arange(n)) % self.capacity
        for k in _COLUMNS:
            getattr(self.data, k)[idx] = getattr(rows, k)
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)


def sample_indices(
    rng: np.random.Generator, n_own: int, n_lessons: int, batch_size: int,
    lesson_fraction: float | None,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Row numbers ``(own, lessons)`` for one minibatch (see the module docstring)."""
    if lesson_fraction is None or n_own == 0 or n_lessons == 0:
        idx = rng.integers(n_own + n_lessons, size=batch_size)
        return idx[idx < n_own], idx[idx >= n_own] - n_own
    n_from_lessons = int(round(lesson_fraction * batch_size))
    return (rng.integers(n_own, size=batch_size - n_from_lessons),
            rng.integers(n_lessons, size=n_from_lessons))  # fmt: skip


# -- the learner-facing shell ------------------------------------------------------------------

_STATE_FIELDS = ("hidden_sizes", "obs_start", "obs_stop", "buffer_capacity")


class NeuralQ:
    """Stores transitions, learns an MLP Q-function by replay, serves it as ``mlp_q`` weights."""

    name = "neural_q"
    data_kind = "transitions"
    on_policy = False

    def __init__(
        self, config: NeuralQConfig, obs_dim: int, n_actions: int, task_name: str,
        lessons: Sequence[Episode] = (),
    ) -> None:  # fmt: skip
        stop = obs_dim if config.obs_stop is None else config.obs_stop
        if not config.obs_start < stop <= obs_dim:
            raise ValueError(f"neural_q: obs slice [{config.obs_start}:{config.obs_stop}] is "
                             f"empty or outside an observation of {obs_dim}")  # fmt: skip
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
        self.optimizer = torch.optim.Adam(self.q_net.parameters(), lr=config.learning_rate,
                                          fused=True)  # fmt: skip
        self.buffer = ReplayBuffer(config.buffer_capacity, self.input_dim)
        parts = [self._rows(e.obs, e.action, e.reward, e.next_obs, e.terminated) for e in lessons]
        self.lessons = Transitions.concat(parts) if parts else Transitions.empty(0, self.input_dim)
        if np.any((self.lessons.action < 0) | (self.lessons.action >= n_actions)):
            raise ValueError(f"neural_q: a lesson's action is outside [0, {n_actions})")
        self.updates = self.episodes_trained = self.total_gradient_steps = 0
        self.pending_episodes = 0  # finished since the last update
        self._returns: dict[tuple[str, int], list[float]] = {}  # (run, episode) -> [return, len]
        self._finished: list[list[float]] = []
        self.pretrain_loss = self._train(config.lesson_pretrain_steps if len(self.lessons) else 0,
                                         lessons_only=True)[0]  # fmt: skip

    def _rows(self, obs: Any, action: Any, reward: Any, next_obs: Any,
              terminated: Any) -> Transitions:  # fmt: skip
        n = len(reward)

        def net_part(x: Any) -> np.ndarray:
            return np.asarray(x, np.float32).reshape(n, self.obs_dim)[:, self.obs_slice].copy()

        return Transitions(net_part(obs), np.asarray(action, np.int64),
                           np.asarray(reward, np.float32), net_part(next_obs),
                           np.asarray(terminated, bool))  # fmt: skip

    # -- ingesting --------------------------------------------------------------------------
    def observe(self, batch: Any) -> int:
        """Store one transition batch; ``ValueError`` (nothing kept) if it is malformed."""
        reward = np.asarray(batch.reward)
        if reward.ndim != 1:
            raise ValueError(f"batch reward has shape {reward.shape}, expected (n,)")
        n = reward.shape[0]
        if n == 0:
            return 0
        obs = self._obs_rows(batch.obs, n, "obs")
        next_obs = self._obs_rows(batch.next_obs, n, "next_obs")
        action = np.asarray(batch.action)
        if action.shape != (n,) or action.dtype.kind not in "iu":
            raise ValueError(f"batch action has {action.dtype}{action.shape}, expected int ({n},)")
        if np.any((action < 0) | (action >= self.n_actions)):
            raise ValueError(f"batch action out of range [0, {self.n_actions})")
        if reward.dtype.kind not in "iuf" or not np.all(np.isfinite(reward)):
            raise ValueError("batch reward has non-finite or non-numeric values")
        terminated = self._vector(batch.terminated, n, "terminated", "biu").astype(bool)
        truncated = self._vector(batch.truncated, n, "truncated", "biu").astype(bool)
        episode_id = self._vector(batch.episode_id, n, "episode_id", "iu")
        self._vector(batch.step_index, n, "step_index", "iu")

        self.buffer.add(self._rows(obs, action, reward, next_obs, terminated))
        end = terminated | truncated
        self.pending_episodes += int(end.sum())
        for eid in np.unique(episode_id):
            rows = episode_id == eid
            key = (str(batch.run_id), int(eid))
            tally = self._returns.setdefault(key, [0.0, 0.0])
            tally[0] += float(reward[rows].sum())
            tally[1] += float(rows.sum())
            if end[rows].any():
                self._finished.append(self._returns.pop(key))
        while len(self._returns) > MAX_PARTIAL_EPISODES:
            self._returns.pop(next(iter(self._returns)))  # the oldest: its actor has gone
        return n

    def _obs_rows(self, obs: Any, n: int, name: str) -> np.ndarray:
        arr = np.asarray(obs)
        if arr.ndim < 1 or arr.shape[0] != n or arr.size != n * self.obs_dim:
            raise ValueError(f"batch {name} has shape {arr.shape}, expected ({n}, {self.obs_dim})")
        if arr.dtype.kind not in "iuf" or not np.all(np.isfinite(arr)):
            raise ValueError(f"batch {name} has non-finite or non-numeric values")
        return arr.reshape(n, self.obs_dim)

    @staticmethod
    def _vector(values: Any, n: int, name: str, kinds: str) -> np.ndarray:
        arr = np.asarray(values)
        if arr.shape != (n,) or arr.dtype.kind not in kinds:
            raise ValueError(f"batch {name} has {arr.dtype}{arr.shape}, expected ({n},)")
        return arr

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
            own, lesson = sample_indices(self._np_rng, n_own, len(self.lessons),
                                         config.batch_size, config.lesson_fraction)  # fmt: skip
            totals += gradient_step(self.q_net, self.target_net, self.optimizer,
                                    self._minibatch(own, lesson), config)  # fmt: skip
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
    def get_variables(self) -> tuple[dict[str, np.ndarray], dict]:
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

    # -- checkpointing ----------------------------------------------------------------------
    def save(self) -> dict:
        """Nets, optimizer, rng states, replay memory and counters; tensors and plain values
        only, so it round-trips through ``torch.save`` / ``torch.load(weights_only=True)``."""
        size, data = self.buffer.size, self.buffer.data
        buffer = {k: torch.from_numpy(getattr(data, k)[:size].copy()) for k in _COLUMNS}
        return {
            "format": STATE_FORMAT,
            "config": _config_dict(self.config),
            "shape": {"obs_dim": self.obs_dim, "n_actions": self.n_actions},
            "q_net": copy.deepcopy(self.q_net.state_dict()),
            "target_net": copy.deepcopy(self.target_net.state_dict()),
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "buffer": buffer,
            "buffer_pos": self.buffer.pos,
            "lessons": {k: torch.from_numpy(getattr(self.lessons, k).copy()) for k in _COLUMNS},
            "updates": self.updates,
            "episodes_trained": self.episodes_trained,
            "total_gradient_steps": self.total_gradient_steps,
            "pending_episodes": self.pending_episodes,
            "torch_rng": self._generator.get_state(),
            "numpy_rng": copy.deepcopy(self._np_rng.bit_generator.state),
        }

    def restore(self, state: dict) -> None:
        """Load a :meth:`save` snapshot; running episode returns (metrics only) are dropped."""
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"not a neural Q state: format {state.get('format')!r}")
        saved, ours = state["config"], _config_dict(self.config)
        for name in _STATE_FIELDS:
            if saved.get(name) != ours[name]:
                raise ValueError(f"state has {name}={saved.get(name)!r}, this learner "
                                 f"{ours[name]!r}")  # fmt: skip
        if state["shape"] != {"obs_dim": self.obs_dim, "n_actions": self.n_actions}:
            raise ValueError(f"state is for {state['shape']}, this learner has obs_dim "
                             f"{self.obs_dim}, n_actions {self.n_actions}")  # fmt: skip
        self.q_net.load_state_dict(state["q_net"])
        self.target_net.load_state_dict(state["target_net"])
        self.optimizer.load_state_dict(state["optimizer"])
        size = int(state["buffer"]["reward"].shape[0])
        for k in _COLUMNS:
            getattr(self.buffer.data, k)[:size] = state["buffer"][k].numpy()
        self.buffer.size, self.buffer.pos = size, int(state["buffer_pos"])
        self.lessons = Transitions(*(state["lessons"][k].numpy().copy() for k in _COLUMNS))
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
        lessons = record_lessons(task, context.task_args, config.lessons, context.seed,
                                 config.teacher)  # fmt: skip
    return NeuralQ(config, int(np.prod(obs_space.shape)), int(action_space.n), task.name, lessons)
