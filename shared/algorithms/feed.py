"""How batches reach a learner: one check bound to the job's spaces, one episode assembler.

``decode_message`` has already checked what a message can say on its own (dtypes, equal rows,
finite floats), in either form of a batch (map or frame). What only the job knows - the
observation shape, the action space, the extras its learner needs - is checked here, once per
batch, by a :class:`BatchCheck` built once per job (for a frame, the half that needs only the
columns' dtypes and shapes runs once per layout instead). A learner that takes whole episodes gets
them from the one :class:`EpisodeAssembler`. :class:`LearnerFeed` does both, for the learner
service and for the in-process loop alike, so each algorithm's ``observe`` keeps only its own
logic.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import gymnasium as gym
import numpy as np

from shared.algorithms.base import Learner
from shared.bus.codec import DecodeError
from shared.bus.messages import TransitionBatch
from shared.bus.schema import first_nonfinite

# Episodes still open at once (one per actor run, a few when batches cross); past this the
# oldest is given up: its actor has gone, and would otherwise hold its rows for ever.
MAX_PARTIAL_EPISODES = 1024


class BatchCheck:
    """The job's batch schema: observation shape, action space and required extras.

    ``__call__`` returns the batch unchanged or raises ``ValueError`` naming the column (the
    service counts it as ``shape``), or ``DecodeError("schema")`` for a missing extra. It is two
    halves: :meth:`check_columns`, which needs only the columns' dtypes and shapes (for a
    frame, once per layout: the learner keeps the layouts that passed), and
    :meth:`check_values`, which reads the data (every batch).
    """

    def __init__(
        self, obs_space: gym.Space, action_space: gym.Space, extras: Sequence[str] = ()
    ) -> None:
        self.obs_shape = tuple(obs_space.shape or ())
        self.extras = tuple(extras)
        if isinstance(action_space, gym.spaces.Discrete):
            self.n_actions: int | None = int(action_space.n)
            self.action_start = int(action_space.start)
            self.action_shape: tuple[int, ...] = ()
        elif isinstance(action_space, gym.spaces.Box):
            self.n_actions, self.action_start = None, 0
            self.action_shape = tuple(action_space.shape)
        else:
            raise ValueError(f"batches of {action_space} cannot be checked: Discrete or Box only")

    def __call__(self, batch: TransitionBatch) -> TransitionBatch:
        self.check_columns({name: (arr.dtype, arr.shape) for name, arr in batch.columns()})
        self.check_values(batch)
        return batch

    def check_columns(self, columns: dict[str, tuple[np.dtype[Any], tuple[int, ...]]]) -> None:
        """The rules on dtypes and shapes, ``columns`` being each column's (rows first), the
        extras by their own names; the batch's own rules (:func:`check_transition_columns`)
        already hold."""
        n = columns["reward"][1][0]
        for name in ("obs", "next_obs"):
            shape = columns[name][1]
            if shape != (n, *self.obs_shape):
                raise ValueError(f"batch {name} has shape {shape}, expected {(n, *self.obs_shape)}")
        dtype, shape = columns["action"]
        if self.n_actions is None:
            expected = (n, *self.action_shape)
            if shape != expected or dtype.kind != "f":
                raise ValueError(f"batch action has {dtype}{shape}, expected float {expected}")
        elif shape != (n,) or dtype.kind not in "iu":
            raise ValueError(f"batch action has {dtype}{shape}, expected int ({n},)")
        for name in self.extras:
            if name in TransitionBatch.ARRAYS or name not in columns:
                raise DecodeError("schema", f"the learner needs extras[{name!r}]")
            dtype, shape = columns[name]
            if shape != (n,) or dtype.kind not in "fiu":
                found = f"{dtype}{shape}"
                raise ValueError(f"batch extras[{name!r}] is {found}, expected numbers ({n},)")

    def check_values(self, batch: TransitionBatch, floats_checked: bool = False) -> None:
        """The rules on the data of a batch whose columns passed :meth:`check_columns`: the
        action in range, no float64 past float32's range, a float action and the extras
        finite (``floats_checked``: a frame's decode tested every float column already)."""
        action = batch.action
        if self.n_actions is not None:
            low, high = self.action_start, self.action_start + self.n_actions
            if len(action) and (int(action.min()) < low or int(action.max()) >= high):
                raise ValueError(f"batch action out of range [{low}, {high})")
        elif not floats_checked and first_nonfinite([("action", action)]) is not None:
            raise ValueError("batch action has non-finite values")
        for name in ("obs", "next_obs", "reward", "action"):
            _fits_float32(name, getattr(batch, name))
        extras = [(name, batch.extras[name]) for name in self.extras]
        for name, column in extras:
            _fits_float32(f"extras[{name!r}]", column)
        if not floats_checked:
            bad = first_nonfinite(extras)
            if bad is not None:
                raise ValueError(f"batch extras[{bad!r}] has non-finite values")


FLOAT32_MAX = float(np.finfo(np.float32).max)


def _fits_float32(name: str, column: np.ndarray) -> None:
    """A finite float64 column may still overflow the float32 the learners compute in (1e39
    would become inf there, and poison every later update): ``nonfinite`` too."""
    if column.dtype == np.float64 and column.size and float(np.abs(column).max()) > FLOAT32_MAX:
        raise DecodeError("nonfinite", f"{name} overflows float32")


def _rows(batch: TransitionBatch, rows: np.ndarray) -> dict[str, np.ndarray]:
    columns = {name: getattr(batch, name)[rows] for name in TransitionBatch.ARRAYS}
    columns.update({f"extras.{k}": v[rows] for k, v in batch.extras.items()})
    return columns


Key = tuple[str, int]  # (run id, episode id): an episode of one actor's run
T = TypeVar("T")


def episode_pieces(batch: TransitionBatch) -> Iterator[tuple[Key, np.ndarray, bool]]:
    """Each episode a batch carries rows of: its key, those rows, and whether they end it."""
    ends = batch.terminated | batch.truncated
    for episode_id in np.unique(batch.episode_id):
        rows = batch.episode_id == episode_id
        yield (str(batch.run_id), int(episode_id)), rows, bool(ends[rows].any())


class OpenEpisodes(Generic[T]):
    """What is kept of each episode under way. At most ``max_open`` are open; past that the one
    silent longest is given up (its actor has gone, and would otherwise hold it for ever)."""

    def __init__(self, max_open: int) -> None:
        self.max_open = max_open
        self._open: dict[Key, T] = {}
        self.abandoned = 0  # episodes given up, unfinished

    def __len__(self) -> int:
        return len(self._open)

    def get(self, key: Key) -> T | None:
        return self._open.get(key)

    def touch(self, key: Key, new: Callable[[], T]) -> T:
        """The episode's value (``new()`` for a new one), moved to the end: the newest piece."""
        value = self._open.pop(key) if key in self._open else new()
        self._open[key] = value
        return value

    def close(self, key: Key) -> T:
        return self._open.pop(key)

    def trim(self) -> None:
        while len(self._open) > self.max_open:
            self._open.pop(next(iter(self._open)))
            self.abandoned += 1

    def clear(self) -> None:
        self._open.clear()


@dataclass
class _Partial:
    sender: tuple[str, str, str]  # job, actor and run of the latest piece
    pieces: list[dict[str, np.ndarray]] = field(default_factory=list)


class EpisodeAssembler:
    """Joins the pieces of each episode, keyed by (run, episode id), from batches that may cut
    episodes anywhere; hands out each episode, in step order, once its last row has come."""

    def __init__(self, max_partial: int = MAX_PARTIAL_EPISODES) -> None:
        self._partial: OpenEpisodes[_Partial] = OpenEpisodes(max_partial)

    def __len__(self) -> int:
        return len(self._partial)

    @property
    def max_partial(self) -> int:
        return self._partial.max_open

    @property
    def abandoned(self) -> int:
        return self._partial.abandoned

    def add(self, batch: TransitionBatch) -> list[TransitionBatch]:
        """The episodes this batch completes, each one batch of one whole episode."""
        if not len(batch):
            return []
        pieces = list(episode_pieces(batch))
        extras = {f"extras.{k}" for k in batch.extras}
        for key, _, _ in pieces:  # refuse before keeping anything: pieces join column for column
            held = self._partial.get(key)
            if held and {k for k in held.pieces[0] if k.startswith("extras.")} != extras:
                raise ValueError(f"episode {key[1]} of run {key[0]}: a piece with other extras")
        sender = (batch.job_id, batch.actor_id, batch.run_id)
        done: list[TransitionBatch] = []
        for key, rows, ends in pieces:
            partial = self._partial.touch(key, lambda: _Partial(sender))
            partial.sender = sender
            partial.pieces.append(_rows(batch, rows))
            if ends:
                done.append(_assemble(self._partial.close(key), batch.seq))
        self._partial.trim()
        return done


def _assemble(partial: _Partial, seq: int) -> TransitionBatch:
    pieces = partial.pieces
    job_id, actor_id, run_id = partial.sender
    joined = {k: np.concatenate([p[k] for p in pieces]) for k in pieces[0]}
    order = np.argsort(joined["step_index"], kind="stable")
    ordered = {k: v[order] for k, v in joined.items()}
    extras = {k[len("extras.") :]: v for k, v in ordered.items() if k.startswith("extras.")}
    arrays = {name: ordered[name] for name in TransitionBatch.ARRAYS}
    return TransitionBatch(
        job_id=job_id, actor_id=actor_id, run_id=run_id, seq=seq, extras=extras, **arrays
    )


class EpisodeReturns:
    """Each episode's return and length, summed over the batches that carry its rows, for a
    transitions learner that reports them (it learns from the rows as they come)."""

    def __init__(self, max_partial: int = MAX_PARTIAL_EPISODES) -> None:
        self._open: OpenEpisodes[list[float]] = OpenEpisodes(max_partial)  # [return, length]

    def add(self, batch: TransitionBatch) -> list[tuple[float, int]]:
        """(return, length) of each episode this batch ends."""
        finished: list[tuple[float, int]] = []
        for key, rows, ends in episode_pieces(batch):
            tally = self._open.touch(key, lambda: [0.0, 0.0])
            tally[0] += float(batch.reward[rows].sum())
            tally[1] += float(rows.sum())
            if ends:
                self._open.close(key)
                finished.append((tally[0], int(tally[1])))
        self._open.trim()
        return finished

    def clear(self) -> None:
        self._open.clear()


class LearnerFeed:
    """Checks each batch once, assembles episodes for a learner that takes them, observes."""

    def __init__(self, learner: Learner, obs_space: gym.Space, action_space: gym.Space) -> None:
        self.learner = learner
        self.spec = learner.spec
        self.check = BatchCheck(obs_space, action_space, self.spec.extras)
        self.episodes = EpisodeAssembler() if self.spec.data_kind == "episodes" else None

    def check_batch(self, batch: TransitionBatch, layout_checked: bool = False) -> None:
        """The job's check of ``batch`` (:class:`BatchCheck`); ``ValueError`` if refused.
        ``layout_checked``: the batch came in a frame whose layout passed the check's columns
        half (:meth:`BatchCheck.check_columns`), and whose float columns its decode found
        finite: only the values half is left."""
        if layout_checked:
            self.check.check_values(batch, floats_checked=True)
        else:
            self.check(batch)

    def __call__(self, batch: TransitionBatch, checked: bool = False) -> int:
        """The rows the learner used; ``ValueError`` if the batch is refused (nothing kept).
        ``checked``: :meth:`check_batch` has passed it already.

        An episodes learner takes each episode the batch completes on its own: one it refuses
        is lost, the others are kept, and the batch then counts as refused once."""
        if not checked:
            self.check(batch)
        if self.episodes is None:
            return self.learner.observe(batch)
        used, refused = 0, []
        for episode in self.episodes.add(batch):
            try:
                used += self.learner.observe(episode)
            except ValueError as exc:
                refused.append(exc)
        if refused:
            raise ValueError(f"{len(refused)} episode(s) refused: {refused[0]}") from refused[0]
        return used
